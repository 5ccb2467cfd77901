#include "pipeline/version.h"

namespace st::pipeline {

const char* version() { return ST_VERSION; }

}  // namespace st::pipeline
