# Commands and the `shape-transformer` executable (a thin CLI over commands.cpp).
add_library(st_pipeline commands.cpp app_commands.cpp applications.cpp displacement.cpp surface_eval.cpp model_input.cpp model_codes.cpp plot.cpp synth.cpp prepare.cpp surface_samples.cpp train.cpp evaluate.cpp baselines.cpp baseline_implicit.cpp distributed.cpp)
target_link_libraries(st_pipeline PUBLIC st_io st_embree st_model TBB::tbb PRIVATE nlohmann_json::nlohmann_json st_openvdb st_warnings)
target_compile_definitions(st_pipeline PRIVATE ST_VERSION="${PROJECT_VERSION}" ST_DATA_DIR="${PROJECT_SOURCE_DIR}/data")
# MPI (docs/CLUSTER.md): the same binary runs alone or under mpirun/srun.
if(MPI_CXX_FOUND)
  target_link_libraries(st_pipeline PRIVATE MPI::MPI_CXX)
  target_compile_definitions(st_pipeline PRIVATE ST_HAVE_MPI)
endif()

add_executable(shape-transformer main.cpp)
target_link_libraries(shape-transformer PRIVATE st_pipeline st_warnings)
set_target_properties(shape-transformer PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})
install(TARGETS shape-transformer RUNTIME DESTINATION bin)
