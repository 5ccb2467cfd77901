# A program outside the project that uses the installed package, as a studio's
# tool would: find_package(ShapeTransformer), one target to link.
cmake_minimum_required(VERSION 3.20)
project(shape-transformer-consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
find_package(ShapeTransformer 0.1 REQUIRED)
add_executable(consumer consumer.cpp)
target_link_libraries(consumer PRIVATE ShapeTransformer::pipeline)
target_compile_definitions(consumer PRIVATE "ST_PACKAGE_DATA_DIR=\"${ShapeTransformer_DATA_DIR}\"")
