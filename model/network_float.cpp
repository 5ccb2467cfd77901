// encode, decode and the losses for float (model/network_impl.h).
#include "model/network_impl.h"

namespace st {
ST_INSTANTIATE(float)
}  // namespace st
