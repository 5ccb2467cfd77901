# The Python module (docs/PYTHON.md): shape_transformer/_core, a pybind11
# extension over the same libraries as the command line, and the pure-Python
# package around it. In the build tree the package is build/python/shape_transformer
# (PYTHONPATH=build/python); `cmake --install` puts it in ST_PYTHON_INSTALL_DIR.
pybind11_add_module(_core MODULE module.cpp)
target_link_libraries(_core PRIVATE st_pipeline st_warnings)
target_include_directories(_core PRIVATE ${PROJECT_SOURCE_DIR})
set(st_python_package ${PROJECT_BINARY_DIR}/python/shape_transformer)
set_target_properties(_core PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${st_python_package})
set(st_python_sources __init__.py torch_network.py)
foreach(f ${st_python_sources})
  configure_file(shape_transformer/${f} ${st_python_package}/${f} COPYONLY)
endforeach()

# Debian's interpreters look in PREFIX/lib/python3.X/dist-packages (/usr/local
# by default) and /usr/lib/python3/dist-packages.
set(ST_PYTHON_INSTALL_DIR "lib/python${Python_VERSION_MAJOR}.${Python_VERSION_MINOR}/dist-packages"
    CACHE STRING "Where `cmake --install` puts the shape_transformer package, relative to the prefix")
install(TARGETS _core LIBRARY DESTINATION ${ST_PYTHON_INSTALL_DIR}/shape_transformer)
list(TRANSFORM st_python_sources PREPEND shape_transformer/)
install(FILES ${st_python_sources} DESTINATION ${ST_PYTHON_INSTALL_DIR}/shape_transformer)
