// encode, decode and the losses for double (model/network_impl.h).
#include "model/network_impl.h"

namespace st {
ST_INSTANTIATE(double)
}  // namespace st
