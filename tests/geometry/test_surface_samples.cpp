// geometry/surface_samples.h: Poisson-disk samples (count, spacing, area weighting, determinism).
#include <gtest/gtest.h>

#include <tbb/global_control.h>

#include <cmath>
#include <vector>

#include "geometry/surface_samples.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::geometry {
namespace {

using st::test::expectThrowContaining;

/// A side x side grid on the unit square; the left half's cells are split into
/// 4 x 4 finer cells, so that area weighting matters.
io::Mesh gridMesh(int side) {
  io::Mesh m;
  std::vector<float> v;
  std::vector<int32_t> f;
  auto add = [&](double x, double y) {
    v.insert(v.end(), {float(x), float(y), 0.0f});
    return int32_t(v.size() / 3 - 1);
  };
  for (int j = 0; j < side; ++j)
    for (int i = 0; i < side; ++i) {
      const int sub = i < side / 2 ? 4 : 1;
      const double h = 1.0 / side / sub;
      for (int b = 0; b < sub; ++b)
        for (int a = 0; a < sub; ++a) {
          const double x = double(i) / side + a * h, y = double(j) / side + b * h;
          const int32_t p = add(x, y), q = add(x + h, y), r = add(x + h, y + h), s = add(x, y + h);
          f.insert(f.end(), {p, q, r, p, r, s});
        }
    }
  m.vertices = Eigen::Map<const Mat<float>>(v.data(), Index(v.size() / 3), 3);
  m.faces = Eigen::Map<const io::Faces>(f.data(), Index(f.size() / 3), 3);
  return m;
}

TEST(SurfaceSamples, ExactCountMinimumDistanceAndAreaWeighting) {
  const io::Mesh m = gridMesh(8);
  const Index count = 600;
  const SurfaceSamples s = poissonDiskSamples(m.vertices, m.faces, count, 11);
  ASSERT_EQ(Index(s.face.size()), count);
  ASSERT_EQ(s.barycentric.rows(), count);
  EXPECT_NEAR(s.area, 1.0, 1e-9);
  for (Index i = 0; i < count; ++i) {
    EXPECT_GE(s.barycentric.row(i).minCoeff(), 0.0f);
    EXPECT_NEAR(s.barycentric.row(i).sum(), 1.0f, 1e-6f);
  }
  const Mat<float> p = samplePositions(m.vertices, m.faces, s);
  double closest = 1e9;
  for (Index i = 0; i < count; ++i)
    for (Index j = i + 1; j < count; ++j) closest = std::min(closest, double((p.row(i) - p.row(j)).norm()));
  EXPECT_GE(closest, s.radius * (1 - 1e-5));
  // a dart-thrown set is dense: the radius is not far below the hexagonal packing's
  EXPECT_GT(s.radius, 0.6 * std::sqrt(1.0 / (0.866 * double(count))));
  // the finely triangulated left half gets half the samples, not 16x more
  Index left = 0;
  for (Index i = 0; i < count; ++i) left += p(i, 0) < 0.5f ? 1 : 0;
  EXPECT_NEAR(double(left) / double(count), 0.5, 0.05);
}

TEST(SurfaceSamples, DeterministicAndSeeded) {
  const io::Mesh m = gridMesh(4);
  const SurfaceSamples a = poissonDiskSamples(m.vertices, m.faces, 200, 3);
  const SurfaceSamples b = poissonDiskSamples(m.vertices, m.faces, 200, 3);
  const SurfaceSamples c = poissonDiskSamples(m.vertices, m.faces, 200, 4);
  EXPECT_EQ(a.face, b.face);
  EXPECT_EQ(a.barycentric, b.barycentric);
  EXPECT_NE(a.barycentric, c.barycentric);
  // one thread gives the same set
  tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
  const SurfaceSamples d = poissonDiskSamples(m.vertices, m.faces, 200, 3);
  EXPECT_EQ(a.face, d.face);
  EXPECT_EQ(a.barycentric, d.barycentric);
}

TEST(SurfaceSamples, RejectsDegenerateInput) {
  io::Mesh m = gridMesh(2);
  expectThrowContaining<ValueError>([&] { poissonDiskSamples(m.vertices, m.faces, 0, 1); }, "at least 1");
  m.vertices.col(1).setZero();  // every triangle flat
  expectThrowContaining<ValueError>([&] { poissonDiskSamples(m.vertices, m.faces, 10, 1); }, "no area");
}

}  // namespace
}  // namespace st::geometry
