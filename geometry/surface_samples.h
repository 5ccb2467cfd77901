// Poisson-disk samples on a triangulated surface, by dart throwing: the fixed
// encoder sample set of a model (`encoder.samples.*`, MODEL-SPEC.md).
//
//  1. candidates: oversample x count points, area-weighted over the triangles
//     (a triangle by the cumulative area, a point uniformly inside it);
//  2. dart throwing: the candidates in their (random) order, each accepted
//     unless an accepted one lies within the radius; radius queries go to an
//     OpenVDB PointIndexGrid over all candidates (the only OpenVDB user in the
//     project, so its headers are compiled once);
//  3. the radius: bisection for the largest radius that still accepts at
//     least `count` samples;
//  4. elimination to the exact count: the sample with the closest accepted
//     neighbour goes first (Yuksel 2015's weighting, greedy), so the
//     minimum distance never drops below the radius.
// Deterministic for a seed; independent of the thread count.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "io/mesh.h"
#include "model/init.h"

namespace st::geometry {

/// Uniform random points on a triangulated surface: a triangle by its share of
/// the area (the cumulative areas, bisected), a point uniformly inside it.
class AreaSampler {
 public:
  /// Throws ValueError "<what>: the surface has no triangles" / "... no area".
  AreaSampler(const Mat<float>& vertices, const io::Faces& faces, const std::string& what);
  double area() const { return cdf_.back(); }
  /// One point: its triangle and barycentric weights (w[0] + w[1] + w[2] = 1).
  /// Three draws of rng: the triangle, then two for the point.
  void sample(Rng& rng, int32_t& face, double w[3]) const;

 private:
  std::vector<double> cdf_;
};

struct SurfaceSamples {
  std::vector<int32_t> face;  ///< S triangle indices
  Mat<float> barycentric;     ///< S x 3
  double radius = 0;          ///< every pair of samples is at least this far apart
  double area = 0;            ///< the surface's area
};

/// count >= 1 samples; throws ValueError for a surface without area or too few candidates.
SurfaceSamples poissonDiskSamples(const Mat<float>& vertices, const io::Faces& faces, Index count, uint64_t seed,
                                  int oversample = 6);

/// The samples' positions: sum_k barycentric[k] * vertices[face[k]].
Mat<float> samplePositions(const Mat<float>& vertices, const io::Faces& faces, const SurfaceSamples& samples);

}  // namespace st::geometry
