// Projecting points onto a triangle surface: the closest surface point of each,
// as map-topology, prepare (a second topology onto the main canonical) and the
// decoder's canonical locations do.
//
//   scene   the surface (io/embree/scene.h: V x 3 float, F x 3 int32)
//   points  n x 3 float
//   returns per point the closest surface point (face, barycentric weights,
//           distance, position), and the distances' mean and maximum
#pragma once
#include <limits>
#include <vector>

#include "io/embree/scene.h"
#include "io/mesh.h"

namespace st::geometry {

/// How far a point may lie from the canonical surface before its projection is
/// refused, as a fraction of the model's position scale (MODEL-SPEC: the
/// canonical fits in a box of half-width position_scale).
constexpr double kProjectionLimit = 0.1;

struct SurfaceProjection {
  std::vector<io::embree::ClosestPoint> hits;  ///< per point; face -1: nothing within the search distance
  double mean = 0, max = 0;                    ///< of the distances found (0 for no points)
  Index farthest = -1;                         ///< the point at distance max (-1: no point found)
  Index missed = -1;                           ///< the first point with nothing within the search distance

  /// The projected positions (n x 3); rows of missed points keep `points`.
  Mat<float> positions(const Mat<float>& points) const;
};

/// In parallel; searchDistance bounds the search (Embree prunes beyond it).
SurfaceProjection projectOntoSurface(const io::embree::TriangleScene& scene, const Mat<float>& points,
                                     float searchDistance = std::numeric_limits<float>::infinity());

}  // namespace st::geometry
