// The PNG writer: a file any decoder reads (signature, IHDR, tEXt, IDAT, IEND
// with valid CRCs), whose pixels are the given ones, written atomically.
#include <gtest/gtest.h>
#include <zlib.h>

#include <cstdint>
#include <string>
#include <vector>

#include "io/atomic_file.h"
#include "io/png.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

uint32_t get32(const std::string& s, size_t at) {
  uint32_t v = 0;
  for (size_t k = 0; k < 4; ++k) v = (v << 8) | uint8_t(s[at + k]);
  return v;
}

struct Chunk {
  std::string type, data;
};

/// The file's chunks, each CRC checked.
std::vector<Chunk> chunks(const std::string& png) {
  std::vector<Chunk> out;
  EXPECT_EQ(png.substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  for (size_t at = 8; at < png.size();) {
    const uint32_t len = get32(png, at);
    const std::string body = png.substr(at + 4, 4 + len);
    const uint32_t crc = get32(png, at + 8 + len);
    EXPECT_EQ(crc, uint32_t(crc32(0L, reinterpret_cast<const Bytef*>(body.data()), uInt(body.size()))))
        << body.substr(0, 4);
    out.push_back({body.substr(0, 4), body.substr(4)});
    at += 12 + len;
  }
  return out;
}

TEST(Png, PixelsHeaderAndTextRoundTripThroughZlib) {
  test::TempDir dir;
  const std::string path = dir.file("img.png");
  const int w = 5, h = 3;
  std::vector<uint8_t> rgb(size_t(w * h * 3));
  for (size_t i = 0; i < rgb.size(); ++i) rgb[i] = uint8_t(i * 37 + 11);
  writePng(path, w, h, rgb, {{"scale", "0 to 2.5 mm"}});
  const std::vector<Chunk> c = chunks(readWholeFile(path));
  ASSERT_EQ(c.size(), 4u);
  EXPECT_EQ(c[0].type, "IHDR");
  EXPECT_EQ(get32(c[0].data, 0), uint32_t(w));
  EXPECT_EQ(get32(c[0].data, 4), uint32_t(h));
  EXPECT_EQ(c[0].data.substr(8), std::string("\x08\x02\x00\x00\x00", 5));  // 8-bit RGB, no interlace
  EXPECT_EQ(c[1].type, "tEXt");
  EXPECT_EQ(c[1].data, std::string("scale\0" "0 to 2.5 mm", 17));
  EXPECT_EQ(c[2].type, "IDAT");
  EXPECT_EQ(c[3].type, "IEND");
  EXPECT_TRUE(c[3].data.empty());
  std::string raw(size_t(h * (w * 3 + 1)), '\0');
  uLongf size = uLongf(raw.size());
  ASSERT_EQ(uncompress(reinterpret_cast<Bytef*>(raw.data()), &size, reinterpret_cast<const Bytef*>(c[2].data.data()),
                       uLong(c[2].data.size())),
            Z_OK);
  ASSERT_EQ(size, raw.size());
  for (int y = 0; y < h; ++y) {
    EXPECT_EQ(raw[size_t(y * (w * 3 + 1))], '\0') << "row " << y << ": filter type None";
    for (int x = 0; x < w * 3; ++x)
      ASSERT_EQ(uint8_t(raw[size_t(y * (w * 3 + 1) + 1 + x)]), rgb[size_t(y * w * 3 + x)]) << y << "," << x;
  }
}

TEST(Png, WrongSizesAreRefusedAndLeaveNoFile) {
  test::TempDir dir;
  const std::string path = dir.file("bad.png");
  test::expectThrowContaining<ValueError>([&] { writePng(path, 2, 2, std::vector<uint8_t>(11)); }, path);
  test::expectThrowContaining<ValueError>([&] { writePng(path, 0, 2, {}); }, path);
  EXPECT_FALSE(std::filesystem::exists(path));
}

}  // namespace
}  // namespace st::io
