# The pipeline library, one folder per stage (docs/DESIGN.md "Source layout"),
# and the `shape-transformer` executable: a thin command line over it (cli/).
add_library(st_pipeline
  version.cpp report.cpp option_names.cpp
  data/bundled.cpp data/synth.cpp data/prepare.cpp
  train/train.cpp train/losses.cpp train/distributed.cpp
  apps/applications.cpp apps/model_input.cpp apps/model_codes.cpp
  eval/evaluate.cpp eval/surface_eval.cpp eval/plot.cpp
  export/displacement.cpp
  baselines/pca.cpp baselines/implicit.cpp
)
target_link_libraries(st_pipeline PUBLIC st_geometry st_io st_embree st_model TBB::tbb
                      PRIVATE nlohmann_json::nlohmann_json st_warnings)
st_precompile_headers(st_pipeline <nlohmann/json.hpp> <tbb/parallel_for.h>)
target_compile_definitions(st_pipeline PRIVATE ST_VERSION="${PROJECT_VERSION}"
                           ST_INSTALL_DATADIR="${CMAKE_INSTALL_FULL_DATADIR}/shape-transformer")
# MPI (docs/CLUSTER.md): the same binary runs alone or under mpirun/srun.
if(MPI_CXX_FOUND)
  target_link_libraries(st_pipeline PRIVATE MPI::MPI_CXX)
  target_compile_definitions(st_pipeline PRIVATE ST_HAVE_MPI)
endif()

# The command line: its flag table and commands (st_cli, which the tests link too) and main().
add_library(st_cli STATIC cli/flags.cpp cli/group_model.cpp cli/group_apps.cpp cli/group_export.cpp
            cli/group_data.cpp cli/group_train.cpp cli/group_eval.cpp cli/commands.cpp cli/app_commands.cpp)
target_link_libraries(st_cli PUBLIC st_pipeline PRIVATE nlohmann_json::nlohmann_json st_warnings)
add_executable(shape-transformer cli/main.cpp)
target_link_libraries(shape-transformer PRIVATE st_cli st_pipeline nlohmann_json::nlohmann_json st_warnings)
set_target_properties(shape-transformer PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})
