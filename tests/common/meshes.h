// Small meshes built in code for the tests.
#pragma once
#include <algorithm>
#include <array>
#include <functional>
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

/// An n x n grid over [x0, x1] x [0, 1] in the xy plane (counter-clockwise), UV = (x, y), z = height(x, y).
inline io::Mesh grid(int n, double x0, double x1, const std::function<double(double, double)>& height) {
  io::Mesh m;
  m.vertices.resize(Index((n + 1) * (n + 1)), 3);
  m.uv.resize(m.vertices.rows(), 2);
  for (int j = 0; j <= n; ++j)
    for (int i = 0; i <= n; ++i) {
      const double x = x0 + (x1 - x0) * i / n, y = double(j) / n;
      const Index v = Index(j * (n + 1) + i);
      m.vertices.row(v) << float(x), float(y), float(height(x, y));
      m.uv.row(v) << float(std::min(x, 0.999999)), float(std::min(y, 0.999999));
    }
  m.faces.resize(Index(2 * n * n), 3);
  Index f = 0;
  for (int j = 0; j < n; ++j)
    for (int i = 0; i < n; ++i) {
      const int32_t a = j * (n + 1) + i, b = a + 1, c = a + n + 2, d = a + n + 1;
      m.faces.row(f++) << a, b, c;
      m.faces.row(f++) << a, c, d;
    }
  return m;
}

}  // namespace st::test
