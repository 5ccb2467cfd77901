#include "io/ply.h"

#include <gtest/gtest.h>

#include "io/atomic_file.h"
#include "model/errors.h"
#include "tests/io/test_util.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;
using test::writeBytes;

Mesh quadMesh() {
  Mesh m;
  m.vertices.resize(4, 3);
  m.vertices << 0, 0, 0, 1, 0, 0, 1, 1, 0.5f, 0, 1, 1e-7f;
  m.faces.resize(2, 3);
  m.faces << 0, 1, 2, 0, 2, 3;
  return m;
}

template <class T>
std::string bin(T v) {
  return std::string(reinterpret_cast<const char*>(&v), sizeof v);
}

TEST(Ply, RoundTrip) {
  TempDir d;
  Mesh m = quadMesh();
  writePly(d.file("m.ply"), m);
  const Mesh r = readPly(d.file("m.ply"));
  EXPECT_EQ(r.vertices, m.vertices);
  EXPECT_EQ(r.faces, m.faces);
  m.uv.resize(4, 2);
  m.uv << 0, 0, 1, 0, 1, 1, 0, 1;
  writePly(d.file("uv.ply"), m);
  EXPECT_EQ(readPly(d.file("uv.ply")).uv, m.uv);
}

TEST(Ply, ReadsOtherTypesOrdersAndPolygons) {
  // double coordinates in z, x, y order with an extra property, ushort/uint index lists, a quad
  std::string h =
      "ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex 4\nproperty double z\n"
      "property uchar red\nproperty double x\nproperty double y\nelement face 1\n"
      "property list ushort uint vertex_index\nelement extra 1\nproperty list uchar float values\nend_header\n";
  std::string body;
  const double xyz[4][3] = {{0, 0, 0}, {1, 0, 0}, {1, 1, 0}, {0, 1, 2}};
  for (auto& v : xyz) body += bin(v[2]) + bin(uint8_t(7)) + bin(v[0]) + bin(v[1]);
  body += bin(uint16_t(4)) + bin(uint32_t(0)) + bin(uint32_t(1)) + bin(uint32_t(2)) + bin(uint32_t(3));
  body += bin(uint8_t(2)) + bin(1.0f) + bin(2.0f);
  const Mesh m = parsePly(h + body, "t.ply");
  ASSERT_EQ(m.vertices.rows(), 4);
  EXPECT_EQ(m.vertices(3, 2), 2.0f);
  EXPECT_EQ(m.vertices(1, 0), 1.0f);
  ASSERT_EQ(m.faces.rows(), 2);  // the quad, fan-triangulated
  EXPECT_EQ(m.faces.row(1), (Eigen::RowVector3i(0, 2, 3)).cast<int32_t>());
}

TEST(Ply, RejectsJunkTruncationAndLies) {
  TempDir d;
  writePly(d.file("m.ply"), quadMesh());
  const std::string good = readWholeFile(d.file("m.ply"));
  expectThrowContaining<FormatError>([] { parsePly("hello", "j.ply"); }, "j.ply: not a PLY file");
  expectThrowContaining<FormatError>([&] { parsePly(good.substr(0, good.size() - 5), "t.ply"); }, "overruns");
  std::string lie = good;
  lie.replace(lie.find("element vertex 4"), 16, "element vertex 9999999");
  expectThrowContaining<FormatError>([&] { parsePly(lie, "l.ply"); }, "overrun the file");
  std::string ascii = good;
  ascii.replace(ascii.find("binary_little_endian"), 20, "ascii");
  expectThrowContaining<FormatError>([&] { parsePly(ascii, "a.ply"); }, "not supported yet");
  std::string badIndex = good;
  const size_t faceData = badIndex.size() - 2 * 13;
  int32_t big = 17;
  std::memcpy(&badIndex[faceData + 1], &big, 4);
  expectThrowContaining<FormatError>([&] { parsePly(badIndex, "i.ply"); }, "face 0 references vertex 17");
  std::string nan = good;
  const size_t vertexData = nan.find("end_header\n") + 11;
  float qnan = std::nanf("");
  std::memcpy(&nan[vertexData + 4], &qnan, 4);
  expectThrowContaining<FormatError>([&] { parsePly(nan, "n.ply"); }, "vertex 0 has a non-finite coordinate");
  expectThrowContaining<FormatError>([&] { parsePly(good + "garbage!", "g.ply"); }, "trailing bytes");
  expectThrowContaining<IoError>([&] { readPly(d.file("none.ply")); }, "none.ply");
}

TEST(Ply, FailedWriteLeavesNoFile) {
  TempDir d;
  const std::string target = d.file("sub/missing/m.ply");
  EXPECT_THROW(writePly(target, quadMesh()), IoError);
  EXPECT_FALSE(std::filesystem::exists(target));
}

}  // namespace
}  // namespace st::io
