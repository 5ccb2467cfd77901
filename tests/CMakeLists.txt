find_package(GTest REQUIRED)
include(GoogleTest)

add_executable(st_tests
  model/test_ops.cpp
  model/test_gemm.cpp
  model/test_network.cpp
  model/test_parameters.cpp
  model/test_config.cpp
  model/test_adamw.cpp
  model/test_implicit.cpp
  model/test_linear_basis.cpp
  model/test_errors.cpp
  model/test_init.cpp
  io/test_safetensors.cpp
  io/test_ply.cpp
  io/test_obj.cpp
  io/test_manifest.cpp
  io/embree/test_scene.cpp
  io/test_mesh_io.cpp
  io/test_model_file.cpp
  io/test_code_json.cpp
  io/test_exr.cpp
  io/test_atomic_file.cpp
  io/test_png.cpp
  io/test_dataset_store.cpp
  io/test_linear_model.cpp
  geometry/test_normals.cpp
  geometry/test_subdivision.cpp
  geometry/test_submesh.cpp
  geometry/test_uv_raster.cpp
  geometry/test_surface_samples.cpp
  geometry/test_projection.cpp
  pipeline/data/test_bundled.cpp
  pipeline/data/test_synth.cpp
  pipeline/data/test_prepare.cpp
  pipeline/train/test_train.cpp
  pipeline/train/test_losses.cpp
  pipeline/train/test_step_graph.cpp
  pipeline/train/test_distributed.cpp
  pipeline/export/test_displacement.cpp
  pipeline/baselines/test_baselines.cpp
  pipeline/eval/test_statistics.cpp
  pipeline/eval/test_surface_eval.cpp
  pipeline/eval/test_plot.cpp
  pipeline/test_option_names.cpp
  pipeline/test_report.cpp
  pipeline/cli/test_flags.cpp
  pipeline/cli/test_command_values.cpp
)
target_link_libraries(st_tests PRIVATE st_cli st_pipeline st_embree st_io st_model nlohmann_json::nlohmann_json GTest::gtest_main
                      OpenEXR::OpenEXR ZLIB::ZLIB st_warnings)  # OpenEXR: test_exr reads mip levels; zlib: test_png inflates
target_include_directories(st_tests PRIVATE ${PROJECT_SOURCE_DIR})
st_precompile_headers(st_tests <gtest/gtest.h> <nlohmann/json.hpp> <filesystem> <fstream>)
target_compile_definitions(st_tests PRIVATE ST_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
gtest_discover_tests(st_tests DISCOVERY_TIMEOUT 60)

# The applications share one small trained model (trained once in the suite's
# set-up), so they run as one process instead of one per test.
add_executable(st_app_tests pipeline/apps/test_applications.cpp)
target_link_libraries(st_app_tests PRIVATE st_pipeline st_embree st_io st_model nlohmann_json::nlohmann_json
                      GTest::gtest_main st_warnings)
target_include_directories(st_app_tests PRIVATE ${PROJECT_SOURCE_DIR})
target_compile_definitions(st_app_tests PRIVATE ST_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_test(NAME applications COMMAND st_app_tests)
set_tests_properties(applications PROPERTIES COST 900)  # the longest tests start first (ctest -j)

# Command-line behaviour: exit codes, one-line errors, no half-written outputs.
add_test(NAME cli.contract
  COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/pipeline/cli/test_cli.sh $<TARGET_FILE:shape-transformer> ${PROJECT_SOURCE_DIR})
set_tests_properties(cli.contract PROPERTIES COST 800)

# train, decode-batch and sample across 1-4 MPI ranks on this machine (docs/CLUSTER.md).
if(MPI_CXX_FOUND AND MPIEXEC_EXECUTABLE)
  add_test(NAME cli.mpi
    COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/pipeline/cli/test_mpi.sh $<TARGET_FILE:shape-transformer> ${MPIEXEC_EXECUTABLE})
  # one of the longest tests: started first, so that it does not run alone at the end
  set_tests_properties(cli.mpi PROPERTIES COST 1000)
endif()

# The installed CMake package used from a separate project, and the installed
# executable finding its data (docs/LIBRARY.md). Not under the sanitizers: the
# instrumented libraries would need the consumer built with them as well.
if(NOT ST_SANITIZE)
  add_test(NAME package.install
    COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/package/test_package.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR})
  set_tests_properties(package.install PROPERTIES COST 700)
endif()

# An independent implementation of MODEL-SPEC (PyTorch) loads our weight file
# and must produce the same codes and offsets.
add_executable(st_reference_case model/make_reference_case.cpp)
target_link_libraries(st_reference_case PRIVATE st_io st_model st_warnings)
add_test(NAME spec.pytorch_reference
  COMMAND bash -c "d=$(mktemp -d) && $<TARGET_FILE:st_reference_case> $d && /usr/bin/python3 ${PROJECT_SOURCE_DIR}/scripts/torch_reference.py compare $d; rc=$?; rm -rf $d; exit $rc")

# The Python module (python/) against the command line on the same inputs.
if(TARGET _core)
  add_test(NAME python.module
    COMMAND ${Python_EXECUTABLE} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/python)
  set_tests_properties(python.module PROPERTIES ENVIRONMENT
    "PYTHONPATH=${PROJECT_BINARY_DIR}/python;ST_CLI=$<TARGET_FILE:shape-transformer>;ST_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
endif()
# ... and installed by `cmake --install` into a fresh prefix, imported from there.
if(TARGET _core)
  add_test(NAME python.install
    COMMAND bash -c "d=$(mktemp -d) && ${CMAKE_COMMAND} --install ${PROJECT_BINARY_DIR} --prefix $d >/dev/null && PYTHONPATH=$d/${ST_PYTHON_INSTALL_DIR} ${Python_EXECUTABLE} -c \"import shape_transformer as st, sys; f = st.__file__; sys.exit(0 if f.startswith('$d') else 'imported ' + f)\"; rc=$?; rm -rf $d; exit $rc")
endif()
