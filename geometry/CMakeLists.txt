# Mesh helpers shared by the pipeline's stages: normals, subdivision, sub-meshes,
# UV rasterisation, Poisson-disk surface samples, projection onto a surface.
add_library(st_geometry normals.cpp subdivision.cpp submesh.cpp uv_raster.cpp surface_samples.cpp projection.cpp)
target_link_libraries(st_geometry PUBLIC st_io st_embree st_model PRIVATE TBB::tbb st_openvdb st_warnings)
