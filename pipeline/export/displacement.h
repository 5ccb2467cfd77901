// Displacement maps from a model, over a UV layout of its canonical surface.
//
// Direct offset export ("decoded offsets as displacement EXRs", no rays): every
// texel whose centre lies in a UV triangle becomes a canonical surface point
// (the barycentric blend of the triangle's canonical vertices), decoded against
// a context point set (MODEL-SPEC "Decoding against a context"; export-offsets
// gives the canonical's vertices, so the map holds what decode of the mesh
// gives at its vertices) or, without one, as their own set; one image per UDIM
// tile with channels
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

#include "geometry/uv_raster.h"
#include "io/embree/scene.h"
#include "io/exr.h"
#include "io/mesh.h"
#include "model/linear_basis.h"
#include "model/network.h"

namespace st::pipeline {

/// What can make a bake or an export surprising, for warnings: UV triangles of
/// zero area (they cover no texel) and edges shared by more than two triangles.
struct MeshDiagnostics {
  size_t degenerateUvTriangles = 0, nonManifoldEdges = 0;
};
MeshDiagnostics diagnose(const io::Mesh& uvMesh);

struct OffsetMapOptions {
  int resolution = 1024;
  int gutter = 4;
  ChunkOptions chunk;
  /// A format-2 model's linear basis (on the canonical's vertices, which the UV mesh's
  /// faces index): its part is added at every texel, as decode adds it.
  const LinearBasis<float>* linear = nullptr;
  /// Canonical points to decode the texels against (N x 3, decoded with the same
  /// codes); null: the texels are their own context.
  const Mat<float>* context = nullptr;
};

/// The offset maps of `codes` (global) over `uvMesh`'s layout, whose faces
/// index `canonical`'s vertices: one image per UDIM tile touched.
std::map<int, io::ExrImage> offsetMaps(const Parameters<float>& params, const DecoderCodes<float>& codes,
                                       const Mat<float>& canonical, const io::Mesh& uvMesh,
                                       const OffsetMapOptions& options);

// ---------------------------------------------------------------- baking

/// Baking a dense surface onto a base mesh's UV layout by ray casting: from
/// each covered texel's point p on the base, along the interpolated unit
/// normal n, both ways within the search distance, the nearest hit h on the
/// dense surface among the triangles that face the base's way (the dense
/// mesh's winding relative to the base is taken from the majority of rays from
/// the base's vertices). Hits on sheets facing away, the other side of a fold
/// (lips, eyelids, ears), are stepped over; a texel whose rays meet only such
/// sheets keeps the nearest of them (counted in backFacing). Channels:
///   disp     the signed distance t (h = p + t n; positive along n),
///   R, G, B  the vector h - p, in object space or in the base triangle's
///            tangent frame (T along dP/du made orthogonal to n, B = n x T,
///            N = n: R = T component, G = B component, B = N component),
///   mask     1 where a ray hit (0: a miss or outside the layout),
/// gutter-padded like the offset maps.
/// The vector h - p lies along n (the rays are cast along it), so in tangent space
/// its T and B components are zero whatever tangent frame is chosen (MikkTSpace's
/// or the per-triangle one here): only the channel order and the host's normal
/// decide where a host puts it. TBN: R, G, B = T, B, N (Mudbox-style); TNB: R, G, B
/// = T, N, B (Blender's Vector Displacement node in tangent space).
enum class BakeSpace { Tangent, Object };
enum class TangentOrder { TBN, TNB };

struct BakeOptions {
  int resolution = 1024;
  int gutter = 4;
  double searchDistance = -1;  ///< < 0: 5 % of the base's bounding-box diagonal
  BakeSpace space = BakeSpace::Tangent;
  TangentOrder tangentOrder = TangentOrder::TBN;
};

struct BakeResult {
  std::map<int, io::ExrImage> tiles;
  size_t texels = 0, misses = 0;
  size_t backFacing = 0;  ///< hits kept although their sheet faces away (no facing sheet in reach)
  double searchDistance = 0;
  double minDisp = 0, maxDisp = 0;  ///< over the hits
  std::vector<std::pair<std::string, double>> phases;  ///< wall seconds per stage, in order
};

/// ValueError for a base without UVs or faces, a dense mesh without faces.
BakeResult bakeDisplacement(const io::Mesh& base, const io::Mesh& dense, const BakeOptions& options);

/// Bilinear lookup of a channel at texture coordinate (u, v) in its tile
/// (texel centres, clamped at the borders, the V flip as everywhere).
float sampleMap(const io::ExrImage& tile, const std::vector<float>& channel, double u, double v);

/// The mesh moved along its (area-weighted) vertex normals by the `disp`
/// channel of the tiles (udim -> image) at each vertex's UV (the first corner's
/// at a seam): what a renderer does with a scalar displacement map. ValueError
/// for a mesh without UVs or a UV in a tile that is missing.
Mat<float> displaceAlongNormals(const io::Mesh& mesh, const std::map<int, io::ExrImage>& tiles);
/// The same along given unit normals (one per vertex).
Mat<float> displaceAlongNormals(const io::Mesh& mesh, const std::map<int, io::ExrImage>& tiles,
                                const Mat<float>& normals);

/// The mesh moved by the object-space vector in R, G, B at each vertex's UV (the
/// first corner's at a seam): export-offsets' map or an object-space bake applied
/// as a DCC tool's vector displacement does. ValueError as above.
Mat<float> displaceByVectors(const io::Mesh& mesh, const std::map<int, io::ExrImage>& tiles);

}  // namespace st::pipeline
