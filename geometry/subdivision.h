// Linear (midpoint) subdivision of a triangle mesh's connectivity: every
// triangle (a, b, c) becomes (a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)
// per level, one new vertex per edge, numbered after the old ones in the order
// the edges are first met. The same face list over another index set (per-corner
// texture coordinates) subdivides into the same pattern, so the two stay paired.
#pragma once
#include <algorithm>
#include <cstdint>
#include <unordered_map>
#include <utility>
#include <vector>

#include "io/mesh.h"

namespace st::geometry {

/// Linear subdivision as a recipe: per level, the new vertices' parent pairs.
struct Subdivision {
  std::vector<std::vector<std::pair<int32_t, int32_t>>> levels;
  io::Faces faces;
  Index vertices = 0;

  /// Levels are added until the fine mesh has at least minVertices vertices.
  Subdivision(const io::Faces& coarse, Index coarseVertices, Index minVertices)
      : faces(coarse), vertices(coarseVertices) {
    while (vertices < minVertices) addLevel();
  }
  /// Exactly `count` levels.
  static Subdivision ofLevels(const io::Faces& coarse, Index coarseVertices, int count) {
    Subdivision s(coarse, coarseVertices, 0);
    for (int i = 0; i < count; ++i) s.addLevel();
    return s;
  }

  void addLevel() {
    std::unordered_map<uint64_t, int32_t> edge;
    edge.reserve(size_t(faces.rows()) * 2);
    std::vector<std::pair<int32_t, int32_t>> parents;
    io::Faces next(faces.rows() * 4, 3);
    auto mid = [&](int32_t a, int32_t b) {
      const uint64_t key = uint64_t(uint32_t(std::min(a, b))) << 32 | uint32_t(std::max(a, b));
      auto [it, fresh] = edge.emplace(key, int32_t(vertices + Index(parents.size())));
      if (fresh) parents.emplace_back(a, b);
      return it->second;
    };
    for (Index f = 0; f < faces.rows(); ++f) {
      const int32_t a = faces(f, 0), b = faces(f, 1), c = faces(f, 2);
      const int32_t ab = mid(a, b), bc = mid(b, c), ca = mid(c, a);
      next.row(4 * f) << a, ab, ca;
      next.row(4 * f + 1) << ab, b, bc;
      next.row(4 * f + 2) << ca, bc, c;
      next.row(4 * f + 3) << ab, bc, ca;
    }
    vertices += Index(parents.size());
    levels.push_back(std::move(parents));
    faces = std::move(next);
  }

  /// Per-vertex rows (any number of columns) of the coarse mesh, at every vertex of the fine one.
  Mat<float> apply(const Mat<float>& coarse) const {
    Mat<float> v(vertices, coarse.cols());
    Index n = coarse.rows();
    v.topRows(n) = coarse;
    for (const auto& level : levels)
      for (const auto& [a, b] : level) v.row(n++) = 0.5f * (v.row(a) + v.row(b));
    return v;
  }
};

/// A base mesh subdivided linearly (every triangle into four at its edge
/// midpoints, `levels` times): the points stay on the base's flat triangles,
/// UVs (per corner, seams kept, or per vertex) are interpolated the same way,
/// and `normals` are the base's area-weighted vertex normals interpolated
/// barycentrically and normalised: exactly the normal that `bake` casts its
/// rays along at that point. So displacing it by a baked map reproduces the
/// dense surface up to the texel and triangle resolution.
struct Subdivided {
  io::Mesh mesh;
  Mat<float> normals;
};
/// ValueError for levels outside 0..8 or a mesh without faces.
Subdivided subdivideLinear(const io::Mesh& base, int levels);

/// Linear (edge-midpoint) subdivision of V (n x 3) on triangles F, repeated
/// until at least minVertices vertices: the coarse vertices come first, every
/// new vertex is the mean of its edge's two ends. Returns the dense positions
/// and sets denseFaces.
Mat<float> subdivideLinear(const Mat<float>& V, const io::Faces& F, Index minVertices, io::Faces* denseFaces);

}  // namespace st::geometry
