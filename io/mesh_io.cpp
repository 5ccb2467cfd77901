#include "io/mesh_io.h"

#include <algorithm>
#include <cctype>

#include "io/obj.h"
#include "io/ply.h"
#include "model/errors.h"

namespace st::io {

namespace {
std::string extensionOf(const std::string& path) {
  const auto slash = path.find_last_of('/');
  const auto dot = path.find_last_of('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return "";
  std::string e = path.substr(dot);
  std::transform(e.begin(), e.end(), e.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  return e;
}
}  // namespace

Mesh readMesh(const std::string& path) {
  const std::string e = extensionOf(path);
  if (e == ".ply") return readPly(path);
  if (e == ".obj") return readObj(path);
  throw IoError(path + ": unsupported mesh format '" + e + "' (expected .ply or .obj)");
}

void writeMesh(const std::string& path, const Mesh& mesh) {
  const std::string e = extensionOf(path);
  if (e == ".ply") return writePly(path, mesh);
  if (e == ".obj") return writeObj(path, mesh);
  throw IoError(path + ": unsupported mesh format '" + e + "' (expected .ply or .obj)");
}

}  // namespace st::io
