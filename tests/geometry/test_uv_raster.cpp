// geometry/uv_raster.h: coverage of texel centres, UDIM tiles, the V flip.
#include <gtest/gtest.h>

#include <vector>

#include "geometry/uv_raster.h"
#include "io/exr.h"
#include "model/errors.h"
#include "tests/common/meshes.h"
#include "tests/common/temp_dir.h"

namespace st::geometry {
namespace {

using st::test::expectThrowContaining;
using st::test::uvMesh;

TEST(UvRaster, CoversTexelCentresInsideTrianglesWithTheVFlip) {
  // the lower-left half of tile 1001: texel (x, y) is inside when x <= y (row 0 at v = 1)
  const io::Mesh m = uvMesh({{0, 0}, {1, 0}, {0, 1}}, {{0, 1, 2}});
  const std::vector<TexelSample> s = rasterizeUv(m, 64);
  EXPECT_EQ(s.size(), size_t(64 * 65 / 2));
  for (const TexelSample& t : s) {
    EXPECT_EQ(t.udim, 1001);
    EXPECT_LE(t.x, t.y);
    // the blend of the corners' UVs is the texel centre
    double u, v;
    io::texelCentre({t.udim, t.x, t.y}, 64, 64, u, v);
    const double bu = t.bary[1] * 1.0, bv = t.bary[2] * 1.0;
    EXPECT_NEAR(bu, u, 1e-6);
    EXPECT_NEAR(bv, v, 1e-6);
    EXPECT_NEAR(t.bary[0] + t.bary[1] + t.bary[2], 1.0f, 1e-6f);
  }
  // a sliver at the top of tile 1002 lands in its first rows; a degenerate triangle covers nothing
  const io::Mesh two = uvMesh({{1.1f, 0.95f}, {1.9f, 0.95f}, {1.5f, 0.999f}, {0.2f, 0.2f}, {0.4f, 0.4f}, {0.6f, 0.6f}},
                              {{0, 1, 2}, {3, 4, 5}});
  const std::vector<TexelSample> top = rasterizeUv(two, 100);
  ASSERT_FALSE(top.empty());
  for (const TexelSample& t : top) {
    EXPECT_EQ(t.udim, 1002);
    EXPECT_LT(t.y, 5);
    EXPECT_EQ(t.face, 0);
  }
  io::Mesh none = m;
  none.uv.resize(0, 2);
  expectThrowContaining<ValueError>([&] { rasterizeUv(none, 8); }, "no texture coordinates");
  io::Mesh outside = uvMesh({{-1, 0}, {-0.5f, 0}, {-1, 0.5f}}, {{0, 1, 2}});
  expectThrowContaining<ValueError>([&] { rasterizeUv(outside, 8); }, "outside");
}

TEST(UvRaster, SharedEdgesAreCoveredOnce) {
  // two triangles tiling the unit square: every texel exactly once
  const io::Mesh quad = uvMesh({{0, 0}, {1, 0}, {1, 1}, {0, 1}}, {{0, 1, 2}, {0, 2, 3}});
  const std::vector<TexelSample> s = rasterizeUv(quad, 37);
  EXPECT_EQ(s.size(), size_t(37 * 37));
}

}  // namespace
}  // namespace st::geometry
