// Displacement maps from a model, over a UV layout of its canonical surface.
//
// Direct offset export ("decoded offsets as displacement EXRs", no rays): every
// texel whose centre lies in a UV triangle becomes a canonical surface point
// (the barycentric blend of the triangle's canonical vertices); all of them are
// decoded together (the texels are the decoding context, exact full-context)
// and written per UDIM tile as PREFIX.<udim>.exr with channels
//   R, G, B  the offset in object space (model units),
//   disp     the offset along the canonical's interpolated unit normal
//            (area-weighted vertex normals; positive along the normal of
//            counter-clockwise triangles),
//   mask     1 where a triangle covers the texel, 0 in the gutter and outside,
// gutter-padded (R, G, B, disp) by --gutter rings. Rows are flipped from v
// (row 0 at the top, v = 1), as io/exr.h describes.
#pragma once
#include <map>
#include <string>
#include <vector>

#include "io/exr.h"
#include "io/mesh.h"
#include "model/network.h"

namespace st::pipeline {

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

/// Unit area-weighted vertex normals of a triangle mesh (zero for unused vertices).
Mat<float> vertexNormals(const Mat<float>& vertices, const io::Faces& faces);

struct OffsetMapOptions {
  int resolution = 1024;
  int gutter = 4;
  ChunkOptions chunk;
};

/// The offset maps of `codes` (global) over `uvMesh`'s layout, whose faces
/// index `canonical`'s vertices: one image per UDIM tile touched.
std::map<int, io::ExrImage> offsetMaps(const Parameters<float>& params, const DecoderCodes<float>& codes,
                                       const Mat<float>& canonical, const io::Mesh& uvMesh,
                                       const OffsetMapOptions& options);

}  // namespace st::pipeline
