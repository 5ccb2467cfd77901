add_executable(shape-transformer-bench bench_model.cpp bench_io.cpp)
target_link_libraries(shape-transformer-bench PRIVATE st_pipeline st_io st_model benchmark::benchmark st_warnings)
set_target_properties(shape-transformer-bench PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})
