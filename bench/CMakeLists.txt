add_executable(shape-transformer-bench bench_model.cpp bench_io.cpp)
target_link_libraries(shape-transformer-bench PRIVATE st_pipeline st_io st_model benchmark::benchmark st_warnings)
set_target_properties(shape-transformer-bench PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})
# Training steps and the gradient exchange across MPI ranks (docs/CLUSTER.md); run under mpirun.
if(MPI_CXX_FOUND)
  add_executable(shape-transformer-bench-mpi bench_mpi.cpp)
  target_link_libraries(shape-transformer-bench-mpi PRIVATE st_pipeline st_model benchmark::benchmark MPI::MPI_CXX
                        st_warnings)
  set_target_properties(shape-transformer-bench-mpi PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})
endif()
