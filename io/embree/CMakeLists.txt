# Embree: ray casting and closest-point queries (its own target: only the code
# that casts rays links Embree).
add_library(st_embree scene.cpp)
target_link_libraries(st_embree PUBLIC st_model embree PRIVATE TBB::tbb st_warnings)
