// The data that ships with shape-transformer (data/ in the source tree): the
// ICT-FaceKit linear face model, its neutral meshes and the 68 landmarks
// (data/ict-face/README.md).
//
// Installed, it lies in PREFIX/share/shape-transformer; in a build tree, CMake
// copies it to BUILD/share/shape-transformer. It is found at run time, in this order:
//   1. $ST_DATA_DIR, when set (it must hold ict-face/);
//   2. share/shape-transformer in the folder of the binary that holds this
//      library (the executable, the Python extension) or in one of the five
//      folders above it (PREFIX/bin, PREFIX/lib/python3.X/dist-packages/...);
//   3. in a program built against the installed CMake package (find_package),
//      the package's own data folder (ShapeTransformer_DATA_DIR);
//   4. the data folder of the install prefix the build was configured with.
#pragma once
#include <string>
#include <vector>

namespace st::pipeline {

/// The folder that holds ict-face/. IoError listing the places looked in when none does.
std::string bundledDataDir();

/// Where bundledDataDir() looks, in order (for messages and tests).
std::vector<std::string> bundledDataCandidates();

/// The bundled ICT-FaceKit model file (DATA/ict-face/ict-face-model.safetensors).
std::string bundledFaceModel();

}  // namespace st::pipeline
