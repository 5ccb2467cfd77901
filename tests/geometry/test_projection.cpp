// geometry/projection.h: closest points on a surface, their distances, and the search limit.
#include <gtest/gtest.h>

#include "geometry/projection.h"
#include "io/embree/scene.h"

namespace st::geometry {
namespace {

/// The unit square in z = 0 as two triangles.
io::Mesh square() {
  io::Mesh m;
  m.vertices.resize(4, 3);
  m.vertices << 0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0;
  m.faces.resize(2, 3);
  m.faces << 0, 1, 2, 0, 2, 3;
  return m;
}

TEST(Projection, ClosestPointsDistancesAndTheFarthest) {
  const io::Mesh m = square();
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, m.vertices, m.faces);
  Mat<float> p(3, 3);
  p << 0.25f, 0.5f, 0.1f,  // above the square: straight down
      0.5f, 0.5f, -0.3f,   // below it
      1.5f, 0.5f, 0.0f;    // beside it: the nearest edge point (1, 0.5, 0)
  const SurfaceProjection r = projectOntoSurface(scene, p);
  ASSERT_EQ(r.hits.size(), 3u);
  EXPECT_EQ(r.missed, -1);
  EXPECT_NEAR(r.hits[0].distance, 0.1f, 1e-6f);
  EXPECT_NEAR(r.hits[1].distance, 0.3f, 1e-6f);
  EXPECT_NEAR(r.hits[2].distance, 0.5f, 1e-6f);
  EXPECT_EQ(r.farthest, 2);
  EXPECT_NEAR(r.max, 0.5, 1e-6);
  EXPECT_NEAR(r.mean, 0.3, 1e-6);
  const Mat<float> q = r.positions(p);
  EXPECT_NEAR(q(0, 0), 0.25f, 1e-6f);
  EXPECT_NEAR(q(0, 2), 0.0f, 1e-6f);
  EXPECT_NEAR(q(2, 0), 1.0f, 1e-6f);
  EXPECT_NEAR(q(2, 1), 0.5f, 1e-6f);
  // the barycentric weights give the projected point back
  for (size_t i = 0; i < r.hits.size(); ++i) {
    const auto f = m.faces.row(r.hits[i].face);
    Eigen::RowVector3f b = Eigen::RowVector3f::Zero();
    for (int k = 0; k < 3; ++k) b += r.hits[i].bary[k] * m.vertices.row(f[k]);
    EXPECT_NEAR((b - q.row(Index(i))).norm(), 0.0f, 1e-6f);
  }
}

TEST(Projection, PointsBeyondTheSearchDistanceAreMissedAndKeepTheirPosition) {
  const io::Mesh m = square();
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, m.vertices, m.faces);
  Mat<float> p(3, 3);
  p << 0.5f, 0.5f, 0.05f, 0.5f, 0.5f, 2.0f, 0.2f, 0.2f, 3.0f;
  const SurfaceProjection r = projectOntoSurface(scene, p, 1.0f);
  EXPECT_EQ(r.missed, 1);  // the first one beyond the limit
  EXPECT_EQ(r.hits[1].face, -1);
  EXPECT_EQ(r.hits[2].face, -1);
  EXPECT_EQ(r.farthest, 0);
  EXPECT_NEAR(r.mean, 0.05, 1e-6);  // over the points found only
  const Mat<float> q = r.positions(p);
  EXPECT_EQ(q.row(1), p.row(1));
  EXPECT_NEAR(q(0, 2), 0.0f, 1e-6f);
  // no points: nothing found, nothing missed
  const SurfaceProjection none = projectOntoSurface(scene, Mat<float>(0, 3));
  EXPECT_EQ(none.farthest, -1);
  EXPECT_EQ(none.missed, -1);
  EXPECT_EQ(none.mean, 0.0);
}

}  // namespace
}  // namespace st::geometry
