#include "geometry/projection.h"

namespace st::geometry {

SurfaceProjection projectOntoSurface(const io::embree::TriangleScene& scene, const Mat<float>& points,
                                     float searchDistance) {
  SurfaceProjection p;
  p.hits = scene.closest(points, searchDistance);
  double sum = 0;
  Index found = 0;
  for (size_t i = 0; i < p.hits.size(); ++i) {
    const io::embree::ClosestPoint& h = p.hits[i];
    if (h.face < 0) {
      if (p.missed < 0) p.missed = Index(i);
      continue;
    }
    sum += h.distance;
    ++found;
    if (p.farthest < 0 || h.distance > p.max) {
      p.max = h.distance;
      p.farthest = Index(i);
    }
  }
  p.mean = found ? sum / double(found) : 0.0;
  return p;
}

Mat<float> SurfaceProjection::positions(const Mat<float>& points) const {
  Mat<float> out = points;
  for (size_t i = 0; i < hits.size(); ++i)
    if (hits[i].face >= 0) out.row(Index(i)) << hits[i].point[0], hits[i].point[1], hits[i].point[2];
  return out;
}

}  // namespace st::geometry
