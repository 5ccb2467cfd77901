// Mesh files by extension: .ply (io/ply.h) and .obj (io/obj.h).
#pragma once
#include <string>

#include "io/mesh.h"

namespace st::io {

/// Reads a .ply or .obj mesh; IoError for other extensions.
Mesh readMesh(const std::string& path);
/// Writes a .ply (binary) or .obj mesh, atomically.
void writeMesh(const std::string& path, const Mesh& mesh);

}  // namespace st::io
