// Small meshes built in code for the tests.
#pragma once
#include <array>
#include <vector>

#include "io/mesh.h"

namespace st::test {

/// Triangles with per-vertex UVs; positions are the UVs lifted to z = 0.1 u v.
inline io::Mesh uvMesh(const std::vector<std::array<float, 2>>& uv, const std::vector<std::array<int32_t, 3>>& tris) {
  io::Mesh m;
  m.vertices.resize(Index(uv.size()), 3);
  m.uv.resize(Index(uv.size()), 2);
  for (size_t i = 0; i < uv.size(); ++i) {
    m.uv.row(Index(i)) << uv[i][0], uv[i][1];
    m.vertices.row(Index(i)) << uv[i][0], uv[i][1], 0.1f * uv[i][0] * uv[i][1];
  }
  m.faces.resize(Index(tris.size()), 3);
  for (size_t f = 0; f < tris.size(); ++f) m.faces.row(Index(f)) << tris[f][0], tris[f][1], tris[f][2];
  return m;
}

}  // namespace st::test
