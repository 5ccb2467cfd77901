#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>

#include <ImfFrameBuffer.h>
#include <ImfTiledInputFile.h>

#include "io/atomic_file.h"
#include "io/exr.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;
using test::writeBytes;

ExrImage sampleImage(int w, int h) {
  ExrImage im;
  im.width = w;
  im.height = h;
  im.channelNames = {"R", "G", "B", "mask"};
  im.channels.assign(4, std::vector<float>(size_t(w) * size_t(h)));
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      const size_t i = size_t(y) * size_t(w) + size_t(x);
      im.channels[0][i] = std::sin(0.37f * float(x)) * 1e-3f + 1e-7f * float(y);  // fine detail, tiny values
      im.channels[1][i] = -123.456f + float(x * y);
      im.channels[2][i] = std::nextafter(float(x), 1e9f);  // needs every mantissa bit
      im.channels[3][i] = (x + y) % 3 == 0 ? 1.0f : 0.0f;
    }
  im.attributes = {{"space", "tangent"}, {"units", "mm"}, {"sign", "outward positive"}, {"source", "test"}};
  return im;
}

TEST(Exr, RoundTripIsLosslessForZipPizScanlineAndTiled) {
  TempDir d;
  const ExrImage im = sampleImage(67, 45);  // not a multiple of the tile size
  int k = 0;
  for (ExrCompression c : {ExrCompression::Zip, ExrCompression::Piz, ExrCompression::None})
    for (bool tiled : {false, true}) {
      ExrWriteOptions o;
      o.compression = c;
      o.tiled = tiled;
      o.tileSize = 16;
      std::string name = "t";  // not "t" + std::string: GCC 12 misreads that insert as an overflow when inlined
      name += std::to_string(k++) + ".exr";
      const std::string path = d.file(name);
      writeExr(path, im, o);
      const ExrImage back = readExr(path);
      ASSERT_EQ(back.width, im.width);
      ASSERT_EQ(back.height, im.height);
      for (size_t ch = 0; ch < im.channelNames.size(); ++ch)
        EXPECT_EQ(back.channel(im.channelNames[ch], path), im.channels[ch]) << im.channelNames[ch] << " " << path;
      EXPECT_EQ(back.attributes.at("space"), "tangent");
      EXPECT_EQ(back.attributes.at("units"), "mm");
      EXPECT_EQ(back.attributes.at("sign"), "outward positive");
    }
}

TEST(Exr, TiledFilesCarryMipLevelsOfBoxMeans) {
  TempDir d;
  const ExrImage im = sampleImage(67, 45);
  ExrWriteOptions o;
  o.tiled = true;
  o.tileSize = 16;
  writeExr(d.file("m.exr"), im, o);
  Imf::TiledInputFile f(d.file("m.exr").c_str());
  ASSERT_EQ(f.levelMode(), Imf::MIPMAP_LEVELS);
  ASSERT_EQ(f.numLevels(), 7);  // 67 x 45 -> 33 x 22 -> ... -> 1 x 1 (rounded down)
  ASSERT_EQ(f.levelWidth(1), 33);
  ASSERT_EQ(f.levelHeight(1), 22);
  std::vector<float> g(33 * 22);
  Imf::FrameBuffer fb;
  fb.insert("G", Imf::Slice(Imf::FLOAT, reinterpret_cast<char*>(g.data()), sizeof(float), sizeof(float) * 33));
  f.setFrameBuffer(fb);
  f.readTiles(0, f.numXTiles(1) - 1, 0, f.numYTiles(1) - 1, 1);
  const std::vector<float>& g0 = im.channel("G", "t");
  for (int y = 0; y < 22; ++y)
    for (int x = 0; x < 33; ++x) {
      const size_t a = size_t(2 * y) * 67 + size_t(2 * x);
      EXPECT_EQ(g[size_t(y) * 33 + size_t(x)], 0.25f * (g0[a] + g0[a + 1] + g0[a + 67] + g0[a + 68]));
    }
  // every level of a constant image holds the constant, down to the 2 x 1 and 1 x 1 levels
  ExrImage flat = im;
  for (float& x : flat.channels[1]) x = 3.5f;
  writeExr(d.file("flat.exr"), flat, o);
  Imf::TiledInputFile ff(d.file("flat.exr").c_str());
  for (int l = 0; l < ff.numLevels(); ++l) {
    const int w = ff.levelWidth(l), h = ff.levelHeight(l);
    std::vector<float> g2(size_t(w) * size_t(h), 0.0f);
    Imf::FrameBuffer fl;
    fl.insert("G", Imf::Slice(Imf::FLOAT, reinterpret_cast<char*>(g2.data()), sizeof(float), sizeof(float) * size_t(w)));
    ff.setFrameBuffer(fl);
    ff.readTiles(0, ff.numXTiles(l) - 1, 0, ff.numYTiles(l) - 1, l);
    for (float x : g2) ASSERT_EQ(x, 3.5f) << "level " << l << " (" << w << " x " << h << ")";
  }
  o.mipmaps = false;
  writeExr(d.file("one.exr"), im, o);
  EXPECT_EQ(Imf::TiledInputFile(d.file("one.exr").c_str()).numLevels(), 1);
}

TEST(Exr, BadImagesAndFilesNameTheProblem) {
  TempDir d;
  ExrImage im = sampleImage(4, 3);
  im.channels[1].pop_back();
  expectThrowContaining<ValueError>([&] { writeExr(d.file("a.exr"), im); }, "channel 'G' has 11 values for 4 x 3");
  EXPECT_FALSE(std::filesystem::exists(d.file("a.exr")));
  ExrImage dup = sampleImage(4, 3);
  dup.channelNames[1] = "R";
  expectThrowContaining<ValueError>([&] { writeExr(d.file("b.exr"), dup); }, "distinct");
  ExrImage empty;
  expectThrowContaining<ValueError>([&] { writeExr(d.file("c.exr"), empty); }, "at least 1 x 1");
  writeBytes(d.file("junk.exr"), "not an exr at all");
  expectThrowContaining<FormatError>([&] { readExr(d.file("junk.exr")); }, "junk.exr: not a readable OpenEXR file");
  expectThrowContaining<IoError>([&] { readExr(d.file("missing.exr")); }, "missing.exr: cannot open");
  // a truncated file
  writeExr(d.file("full.exr"), sampleImage(64, 64));
  const std::string bytes = readWholeFile(d.file("full.exr"));
  writeBytes(d.file("cut.exr"), bytes.substr(0, bytes.size() / 2));
  expectThrowContaining<FormatError>([&] { readExr(d.file("cut.exr")); }, "cut.exr");
  expectThrowContaining<FormatError>([&] { sampleImage(2, 2).channel("Z", "x.exr"); }, "x.exr: no channel 'Z'");
}

TEST(Exr, UdimNamingAndTheVFlip) {
  EXPECT_EQ(udimOf(0.5, 0.5), 1001);
  EXPECT_EQ(udimOf(1.2, 0.1), 1002);
  EXPECT_EQ(udimOf(9.99, 0.0), 1010);
  EXPECT_EQ(udimOf(0.0, 1.0), 1011);
  EXPECT_EQ(udimOf(3.5, 2.5), 1024);
  EXPECT_EQ(udimPath("out/disp", 1012), "out/disp.1012.exr");
  expectThrowContaining<ValueError>([] { udimOf(-0.1, 0.5); }, "outside");
  expectThrowContaining<ValueError>([] { udimOf(10.0, 0.5); }, "outside");
  // v = 1 - epsilon is the top row, v = 0 the bottom one
  EXPECT_EQ(texelOf(0.0, 0.999, 8, 4).y, 0);
  EXPECT_EQ(texelOf(0.0, 0.0, 8, 4).y, 3);
  EXPECT_EQ(texelOf(0.999, 0.5, 8, 4).x, 7);
  const Texel t = texelOf(1.33, 1.77, 10, 10);  // texel edges are avoided: floor() of a rounded edge may go either way
  EXPECT_EQ(t.udim, 1012);
  EXPECT_EQ(t.x, 3);
  EXPECT_EQ(t.y, 2);
  double u, v;
  texelCentre(t, 10, 10, u, v);
  EXPECT_NEAR(u, 1.35, 1e-12);
  EXPECT_NEAR(v, 1.75, 1e-12);
  for (int y = 0; y < 5; ++y)
    for (int x = 0; x < 7; ++x) {
      texelCentre({1003, x, y}, 7, 5, u, v);
      const Texel back = texelOf(u, v, 7, 5);
      EXPECT_EQ(back.udim, 1003);
      EXPECT_EQ(back.x, x);
      EXPECT_EQ(back.y, y);
    }
}

TEST(Exr, GutterPaddingFillsRingsFromCoveredNeighbours) {
  ExrImage im;
  im.width = 5;
  im.height = 1;
  im.channelNames = {"d"};
  im.channels = {{0, 0, 4, 0, 0}};
  std::vector<float> mask = {0, 0, 1, 0, 0};
  padGutter(im, mask, 1);
  EXPECT_EQ(im.channels[0], (std::vector<float>{0, 4, 4, 4, 0}));
  padGutter(im, mask, 2);
  EXPECT_EQ(im.channels[0], (std::vector<float>{4, 4, 4, 4, 4}));
  ExrImage two;
  two.width = 3;
  two.height = 1;
  two.channelNames = {"d"};
  two.channels = {{2, 0, 6}};
  padGutter(two, {1, 0, 1}, 1);
  EXPECT_EQ(two.channels[0][1], 4.0f);  // the mean of both neighbours
  expectThrowContaining<ValueError>([&] { padGutter(two, {1, 0}, 1); }, "does not match");
}

}  // namespace
}  // namespace st::io
