# File formats: safetensors model files, code JSON, PLY meshes.
add_library(st_io
  atomic_file.cpp
  safetensors.cpp
  model_file.cpp
  code_json.cpp
  ply.cpp
  obj.cpp
  mesh_io.cpp
  linear_model.cpp
  manifest.cpp
  dataset_store.cpp
  exr.cpp
  png.cpp
)
target_link_libraries(st_io PUBLIC st_model PRIVATE nlohmann_json::nlohmann_json OpenEXR::OpenEXR ZLIB::ZLIB TBB::tbb st_warnings)
