// pipeline/eval/surface_eval.h: ray-tested distances between surfaces, error colours, the rendered map.
#include <gtest/gtest.h>

#include <cmath>
#include <string>
#include <vector>

#include "io/atomic_file.h"
#include "io/ply.h"
#include "io/png.h"
#include "model/errors.h"
#include "pipeline/eval/surface_eval.h"
#include "tests/common/meshes.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::expectThrowContaining;
using st::test::grid;

TEST(SurfaceEval, DistancesBetweenOffsetPlanesBothWaysAndMisses) {
  const io::Mesh a = grid(10, 0, 1, [](double, double) { return 0.0; });
  const io::Mesh b = grid(7, 0.5, 1.5, [](double, double) { return 0.03; });  // another topology, overlapping half
  const std::vector<float> d = surfaceDistances(a, b, 0.1);
  size_t hits = 0;
  for (Index i = 0; i < a.vertices.rows(); ++i) {
    const bool inside = a.vertices(i, 1) > 0.01f && a.vertices(i, 1) < 0.99f;  // b's border edges are ties
    if (a.vertices(i, 0) > 0.51f && inside) {
      EXPECT_NEAR(d[size_t(i)], 0.03f, 1e-5f);
      ++hits;
    } else if (a.vertices(i, 0) < 0.49f) {
      EXPECT_TRUE(std::isnan(d[size_t(i)]));
    }
  }
  EXPECT_GT(hits, 25u);
  const DistanceStats s = distanceStats(d);
  EXPECT_EQ(s.count, size_t(a.vertices.rows()));
  EXPECT_NEAR(s.mean, 0.03, 1e-5);
  EXPECT_NEAR(s.missFraction(), double(s.misses) / double(s.count), 1e-12);
  EXPECT_GT(s.misses, 40u);
  // beyond the search distance: all misses
  EXPECT_EQ(distanceStats(surfaceDistances(a, b, 0.01)).misses, size_t(a.vertices.rows()));
  expectThrowContaining<ValueError>([&] { surfaceDistances(a, io::Mesh{}, 0.1); }, "no faces");
}

TEST(SurfaceEval, ColoursRenderAndFiles) {
  uint8_t lo[3], hi[3];
  rampColour(0, lo);
  rampColour(1, hi);
  EXPECT_GT(lo[2], lo[0]);  // blue at 0
  EXPECT_GT(hi[0], hi[2]);  // red at the top
  const std::vector<uint8_t> c = errorColours({0.0f, 1.0f, NAN}, 1.0);
  EXPECT_EQ(c[6], 230);  // a miss is magenta
  EXPECT_EQ(c[7], 0);
  const io::Mesh a = grid(4, 0, 1, [](double, double) { return 0.0; });
  std::vector<uint8_t> rgb(size_t(a.vertices.rows()) * 3, 200);
  ColourBar plain;
  plain.labels = false;
  const Image im = renderErrorMap(a, rgb, 64, 48, plain);
  ASSERT_EQ(im.rgb.size(), size_t(64 * 48 * 3));
  EXPECT_EQ(im.rgb[(size_t(24) * 64 + 20) * 3], 200);  // the plane faces the camera: full shading
  EXPECT_EQ(im.rgb[0], 40);                            // background
  // with labels: light text appears between the view and the bar, and only there
  ColourBar labelled;
  labelled.max = 2.5;
  const Image withLabels = renderErrorMap(a, rgb, 512, 384, labelled);
  const int bar = 512 / 24, barX = 512 - bar - bar / 4;
  size_t ink = 0, inkElsewhere = 0;
  for (int y = 0; y < 384; ++y)
    for (int x = 0; x < 512; ++x) {
      const uint8_t* p = &withLabels.rgb[(size_t(y) * 512 + size_t(x)) * 3];
      const bool text = p[0] == 230 && p[1] == 230 && p[2] == 230;
      (x > barX - textWidth("2.5 mm", 1) - 4 && x < barX ? ink : inkElsewhere) += text;
    }
  EXPECT_GT(ink, 40u);
  EXPECT_EQ(inkElsewhere, 0u);
  // the font: different digits differ, a glyph is 5 pixels wide plus a gap
  EXPECT_EQ(textWidth("0.5", 2), 2 * 17);
  Image zero{8, 8, std::vector<uint8_t>(8 * 8 * 3, 0)}, one = zero;
  const uint8_t white[3] = {255, 255, 255};
  drawText(zero, 0, 0, "0", 1, white);
  drawText(one, 0, 0, "1", 1, white);
  EXPECT_NE(zero.rgb, one.rgb);
  drawText(one, 6, 6, "88", 1, white);  // clipped at the border, no write outside
  // no room for the labels: the bar alone, as without them
  EXPECT_EQ(renderErrorMap(a, rgb, 64, 48, labelled).rgb, im.rgb);
  st::test::TempDir d;
  io::writePng(d.file("e.png"), im.width, im.height, im.rgb, {{"Comment", "scale"}});
  const std::string png = io::readWholeFile(d.file("e.png"));
  EXPECT_EQ(png.substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  EXPECT_NE(png.find("IHDR"), std::string::npos);
  EXPECT_NE(png.find("IEND"), std::string::npos);
  expectThrowContaining<ValueError>([&] { io::writePng(d.file("x.png"), 3, 3, {1, 2}); }, "width x height x 3");
  // coloured PLY: the vertices read back unchanged
  io::writePly(d.file("c.ply"), a, &rgb);
  EXPECT_EQ(io::readPly(d.file("c.ply")).vertices, a.vertices);
  std::vector<uint8_t> shortRgb(3);
  expectThrowContaining<ShapeError>([&] { io::writePly(d.file("s.ply"), a, &shortRgb); }, "colour bytes");
}

}  // namespace
}  // namespace st::pipeline
