# The network: tensors, ops with forward + backward, XCiT blocks, encoder and
# decoder, losses, optimiser, exact chunked evaluation. Eigen + TBB loops, and the
# float matrix product (gemm.cpp: an AVX-512 kernel, Eigen where it does not apply).
add_library(st_model
  gemm.cpp
  parameters.cpp
  network.cpp
  network_float.cpp
  network_double.cpp
  init.cpp
  implicit.cpp
  linear_basis.cpp
)
# gemm.cpp silences a GCC 12 false positive inside its AVX-512 shuffle intrinsics with a
# pragma that must come before the first include of those headers: never batched
# behind another source in a unity build.
set_source_files_properties(gemm.cpp PROPERTIES SKIP_UNITY_BUILD_INCLUSION ON)
target_include_directories(st_model PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
                           $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/shape-transformer>)
# Code that includes these headers must see the same vector ISA and Eigen
# settings: Eigen's heap alignment (EIGEN_MAX_ALIGN_BYTES) follows -march, and
# a matrix allocated on one side of the library boundary is freed on the other.
target_compile_definitions(st_model PUBLIC EIGEN_DONT_PARALLELIZE)
if(ST_NATIVE)
  target_compile_options(st_model PUBLIC -march=native)
endif()
target_link_libraries(st_model PUBLIC Eigen3::Eigen TBB::tbb PRIVATE st_warnings)
