# The network: tensors, ops with forward + backward, XCiT blocks, encoder and
# decoder, losses, optimiser, exact chunked evaluation. Eigen + TBB loops only.
add_library(st_model
  parameters.cpp
  network.cpp
  network_float.cpp
  network_double.cpp
  init.cpp
  implicit.cpp
  linear_basis.cpp
)
target_include_directories(st_model PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(st_model PUBLIC Eigen3::Eigen TBB::tbb PRIVATE st_warnings)
