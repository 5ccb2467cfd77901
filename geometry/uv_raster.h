// Rasterising a mesh's UV layout: which texel of which UDIM tile each UV
// triangle covers, and where in the triangle the texel's centre lies.
//
//   uvMesh      per-corner texcoords (texcoords + faceTexcoords) or per-vertex uv
//   resolution  texels per tile side (1..65536)
//   returns     the covered texels, tile by tile, row by row (row 0 at v = 1)
#pragma once
#include <Eigen/Core>
#include <cstdint>
#include <vector>

#include "io/mesh.h"

namespace st::geometry {

/// A texel covered by a UV triangle.
struct TexelSample {
  int udim = 1001, x = 0, y = 0;
  int32_t face = 0;
  float bary[3] = {1, 0, 0};
};

/// The UV triangles of `uvMesh` (per-corner texcoords, or per-vertex uv)
/// rasterised at resolution x resolution texels per UDIM tile: every texel
/// whose centre lies inside a triangle (ties to the first), in tile, row,
/// column order. ValueError for a mesh without UVs or UVs outside [0, 10) x [0, inf).
std::vector<TexelSample> rasterizeUv(const io::Mesh& uvMesh, int resolution);

// The layout band by band, for a caller that uses each band's texels at once
// (bake casts their rays while they are in cache): rasterizeUv is layoutOf,
// then rasterBand over the bands in parallel, concatenated.

/// A UV triangle in its tile's pixel space (x right, y down: row 0 at v = 1).
struct UvTri {
  Eigen::Vector2d p[3];
  double area = 0;
  int udim = 0, x0 = 0, x1 = -1, y0 = 0, y1 = -1;  // the texel box; empty for degenerate faces
};

/// A band of rows of one tile and the faces that reach into it, in face order.
struct UvBand {
  int udim = 0, y0 = 0, y1 = 0;
  std::vector<int32_t> faces;
};

struct UvLayout {
  int resolution = 0;
  std::vector<UvTri> tris;
  std::vector<UvBand> bands;  // tile by tile, top to bottom
  std::vector<int> udims;     // the tiles that some non-degenerate triangle touches
};

/// ValueError as rasterizeUv.
UvLayout layoutOf(const io::Mesh& uvMesh, int resolution);

/// The covered texels of one band, in row, column order (ties to the first
/// triangle); `own` and `weights` are scratch, reused across calls.
void rasterBand(const UvLayout& layout, const UvBand& band, std::vector<TexelSample>& out, std::vector<int32_t>& own,
                std::vector<float>& weights);

/// The UV of corner c (0..2) of face f: the corner's texcoord, or its vertex's uv.
Eigen::Vector2d cornerUv(const io::Mesh& m, Index f, int c);

}  // namespace st::geometry
