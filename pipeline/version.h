// The project's version (CMakeLists.txt's project(VERSION)).
#pragma once

namespace st::pipeline {

const char* version();

}  // namespace st::pipeline
