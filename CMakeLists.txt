cmake_minimum_required(VERSION 3.20)
project(shape-transformer VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(ST_WERROR "Treat warnings as errors" OFF)
option(ST_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(ST_NATIVE "Optimise for the building machine's CPU (-march=native)" ON)
option(ST_BUILD_TESTS "Build the GoogleTest suite" ON)
option(ST_BUILD_BENCH "Build the Google Benchmark binaries" ON)
# The Python module (python/, docs/PYTHON.md), when pybind11 and Python's headers
# are found. Not with the sanitizers: an instrumented extension needs the
# interpreter started with the ASan runtime preloaded.
option(ST_BUILD_PYTHON "Build the Python module (pybind11)" ON)
# Training and batch decoding across processes (docs/CLUSTER.md), when an MPI
# library is found (Debian: libopenmpi-dev).
option(ST_WITH_MPI "Build with MPI when it is found" ON)

include(GNUInstallDirs)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(TBB REQUIRED)
find_package(nlohmann_json 3.9 REQUIRED)
find_package(embree 3 REQUIRED)
find_package(OpenEXR 3 CONFIG REQUIRED)
find_package(ZLIB REQUIRED)
if(ST_WITH_MPI)
  find_package(MPI COMPONENTS CXX QUIET)
  if(NOT MPI_CXX_FOUND)
    message(STATUS "MPI not found: train and decode-batch run in one process only")
  endif()
endif()
# OpenVDB (Debian's libopenvdb-dev ships no CMake config of its own): only
# geometry/surface_samples.cpp includes it.
find_path(OPENVDB_INCLUDE_DIR openvdb/openvdb.h REQUIRED)
find_library(OPENVDB_LIBRARY openvdb REQUIRED)
add_library(st_openvdb INTERFACE)
target_include_directories(st_openvdb SYSTEM INTERFACE ${OPENVDB_INCLUDE_DIR})
target_link_libraries(st_openvdb INTERFACE ${OPENVDB_LIBRARY} TBB::tbb)

add_library(st_warnings INTERFACE)
target_compile_options(st_warnings INTERFACE -Wall -Wextra -Wpedantic
  # GCC 12 reports a false positive inside its own AVX-512 intrinsics
  # (avx512fintrin.h, `__Y` "may be used uninitialized") as Eigen inlines them.
  -Wno-maybe-uninitialized)
if(ST_WERROR)
  target_compile_options(st_warnings INTERFACE -Werror)
endif()
if(ST_NATIVE)
  add_compile_options(-march=native)
endif()
# Eigen runs single-threaded inside each tile; TBB distributes the tiles.
add_compile_definitions(EIGEN_DONT_PARALLELIZE)
# Nothing reads errno after a math call; without the flag a loop with std::sqrt
# (AdamW's) stays scalar for sqrt's errno path. Values are unchanged (IEEE sqrt).
add_compile_options(-fno-math-errno)
if(ST_SANITIZE)
  # The sanitizers turn GCC 12's AVX-512 intrinsics false positive (see above)
  # into -Wuninitialized as well.
  target_compile_options(st_warnings INTERFACE -Wno-uninitialized)
  # -O1 keeps the instrumented build quick; -UNDEBUG turns Eigen's index checks on.
  # UBSan's vptr check is off: oneTBB's flow graph downcasts its own task
  # objects in a way the check misreads ("invalid vptr" inside
  # _flow_graph_impl.h); the project itself has no polymorphic downcasts.
  # Its null, alignment and object-size checks are off as well: ASan already
  # reports a null dereference and an access outside an object, a misaligned
  # access on x86-64 is only fatal for aligned vector loads (which fault), and
  # on Eigen-heavy code these three checks double the compile time (CPU time
  # of tests/pipeline/train/test_train.cpp: 37 s with them, 20 s without, 17 s for
  # ASan alone).
  add_compile_options(-O1 -UNDEBUG -fsanitize=address,undefined -fno-sanitize=vptr,null,alignment,object-size
                      -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

if(ST_BUILD_PYTHON AND NOT ST_SANITIZE)
  # Debian's interpreter (with numpy, pybind11 and torch from apt), not another
  # python3 that comes first on PATH.
  if(NOT DEFINED Python_EXECUTABLE AND EXISTS /usr/bin/python3)
    set(Python_EXECUTABLE /usr/bin/python3)
  endif()
  set(PYBIND11_FINDPYTHON ON)
  find_package(pybind11 2.6 CONFIG QUIET)
  if(pybind11_FOUND)
    # the libraries are linked into the extension module as well as the executable
    set(CMAKE_POSITION_INDEPENDENT_CODE ON)
  else()
    message(STATUS "pybind11 not found: the Python module is skipped")
  endif()
endif()

# Precompiled headers for the targets of many files that each include Eigen,
# nlohmann::json (and GoogleTest): parsing them takes about 3 s per file, half of
# a small file's compile time. Measured on the 2-core VM (CPU seconds to compile
# the target): st_tests 189 -> 168, st_pipeline 129 -> 117; the other targets'
# few, heavy files gained less than the 5-9 s their own header costs.
option(ST_PCH "Precompile the common third-party and standard headers (st_tests, st_pipeline)" ON)
function(st_precompile_headers target)
  if(ST_PCH)
    target_precompile_headers(${target} PRIVATE <algorithm> <cmath> <cstdint> <functional> <memory> <string>
                              <vector> <Eigen/Dense> ${ARGN})
  endif()
endfunction()

add_subdirectory(model)
add_subdirectory(io)
add_subdirectory(io/embree)
add_subdirectory(geometry)
add_subdirectory(pipeline)
# The bundled data (data/), where the binaries find it at run time
# (pipeline/data/bundled.h): BUILD/share/shape-transformer in a build tree,
# PREFIX/share/shape-transformer once installed.
file(GLOB_RECURSE st_data_files RELATIVE ${PROJECT_SOURCE_DIR}/data CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/data/*)
foreach(f ${st_data_files})
  configure_file(data/${f} ${PROJECT_BINARY_DIR}/share/shape-transformer/${f} COPYONLY)
endforeach()
install(DIRECTORY data/ DESTINATION ${CMAKE_INSTALL_DATADIR}/shape-transformer)

# The CMake package (docs/LIBRARY.md): `cmake --install` puts the executable in
# PREFIX/bin, the static libraries in PREFIX/lib, their headers in
# PREFIX/include/shape-transformer (included as "model/...", "pipeline/train/...")
# and ShapeTransformerConfig.cmake in PREFIX/lib/cmake/ShapeTransformer.
install(TARGETS shape-transformer RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
set(ST_INCLUDE_INSTALL_DIR ${CMAKE_INSTALL_INCLUDEDIR}/shape-transformer)
set(ST_DATA_INSTALL_DIR ${CMAKE_INSTALL_DATADIR}/shape-transformer)
foreach(t model io embree geometry pipeline)
  set_target_properties(st_${t} PROPERTIES EXPORT_NAME ${t})
endforeach()
# st_warnings and st_openvdb are link-only dependencies of the static libraries.
set_target_properties(st_warnings PROPERTIES EXPORT_NAME detail_warnings)
set_target_properties(st_openvdb PROPERTIES EXPORT_NAME detail_openvdb)
install(TARGETS st_model st_io st_embree st_geometry st_pipeline st_warnings st_openvdb
        EXPORT ShapeTransformerTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(DIRECTORY model io geometry pipeline DESTINATION ${ST_INCLUDE_INSTALL_DIR}
        FILES_MATCHING PATTERN "*.h" PATTERN "cli" EXCLUDE)
install(EXPORT ShapeTransformerTargets NAMESPACE ShapeTransformer::
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/ShapeTransformer)
include(CMakePackageConfigHelpers)
configure_package_config_file(cmake/ShapeTransformerConfig.cmake.in
  ${PROJECT_BINARY_DIR}/ShapeTransformerConfig.cmake
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/ShapeTransformer PATH_VARS ST_DATA_INSTALL_DIR)
write_basic_package_version_file(${PROJECT_BINARY_DIR}/ShapeTransformerConfigVersion.cmake
  COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/ShapeTransformerConfig.cmake ${PROJECT_BINARY_DIR}/ShapeTransformerConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/ShapeTransformer)

if(ST_BUILD_PYTHON AND NOT ST_SANITIZE AND pybind11_FOUND)
  add_subdirectory(python)
endif()

if(ST_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(ST_BUILD_BENCH)
  find_package(benchmark QUIET)
  if(benchmark_FOUND)
    add_subdirectory(bench)
  else()
    message(STATUS "Google Benchmark not found: bench/ is skipped")
  endif()
endif()
