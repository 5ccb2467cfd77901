#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <limits>

#include "io/atomic_file.h"
#include "io/ply.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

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
  expectThrowContaining<FormatError>([&] { parsePly(good.substr(0, good.size() - 5), "t.ply"); }, "past the end");
  std::string lie = good;
  lie.replace(lie.find("element vertex 4"), 16, "element vertex 9999999");
  expectThrowContaining<FormatError>([&] { parsePly(lie, "l.ply"); }, "9999999 records cannot fit");
  std::string ascii = good;
  ascii.replace(ascii.find("binary_little_endian"), 20, "ascii");
  expectThrowContaining<FormatError>([&] { parsePly(ascii, "a.ply"); }, "a.ply: not a number");
  std::string badIndex = good;
  const size_t faceData = badIndex.size() - 2 * 13;
  int32_t big = 17;
  std::memcpy(&badIndex[faceData + 1], &big, 4);
  expectThrowContaining<FormatError>([&] { parsePly(badIndex, "i.ply"); }, "face 0 references vertex 17");
  std::string negative = good;
  int32_t minus = -1;
  std::memcpy(&negative[faceData + 13 + 5], &minus, 4);
  expectThrowContaining<FormatError>([&] { parsePly(negative, "m.ply"); }, "face 1 references vertex -1");
  std::string quad = good;  // a count that is not 3 leaves the bulk path
  quad[faceData + 13] = 4;
  expectThrowContaining<FormatError>([&] { parsePly(quad, "q.ply"); }, "q.ply");
  std::string nan = good;
  const size_t vertexData = nan.find("end_header\n") + 11;
  float qnan = std::nanf("");
  std::memcpy(&nan[vertexData + 4], &qnan, 4);
  expectThrowContaining<FormatError>([&] { parsePly(nan, "n.ply"); }, "vertex 0 has a non-finite coordinate");
  expectThrowContaining<FormatError>([&] { parsePly(good + "garbage!", "g.ply"); }, "trailing bytes");
  expectThrowContaining<IoError>([&] { readPly(d.file("none.ply")); }, "none.ply");
}

// readPly() streams the common layout (float xyz, uchar/int triangles) block by
// block in parallel; it must agree with parsePly() on the same bytes, and every
// corruption must still get the parser's message (several blocks, so that the
// bad record is not in the first one).
TEST(Ply, StreamedReaderAgreesWithParserAndNamesErrors) {
  TempDir d;
  Mesh m;
  const Index side = 120;  // 14,400 vertices, 28,322 triangles: 2 and 4 blocks
  m.vertices.resize(side * side, 3);
  for (Index i = 0; i < side * side; ++i) m.vertices.row(i) << float(i % side), float(i / side), float(i % 7) * 0.1f;
  m.faces.resize(2 * (side - 1) * (side - 1), 3);
  Index f = 0;
  for (Index y = 0; y + 1 < side; ++y)
    for (Index x = 0; x + 1 < side; ++x) {
      const int32_t a = int32_t(y * side + x), b = a + 1, c = a + int32_t(side), e = c + 1;
      m.faces.row(f++) << a, b, e;
      m.faces.row(f++) << a, e, c;
    }
  const std::string path = d.file("grid.ply");
  writePly(path, m);
  const Mesh r = readPly(path);
  EXPECT_EQ(r.vertices, m.vertices);
  EXPECT_EQ(r.faces, m.faces);
  const std::string good = readWholeFile(path);
  const size_t vertexData = good.find("end_header\n") + 11, faceData = vertexData + size_t(side * side) * 12;
  auto corrupt = [&](const std::string& name, auto edit) {
    std::string bytes = good;
    edit(bytes);
    writeBytes(d.file(name), bytes);
    return d.file(name);
  };
  const Index lastFace = m.faces.rows() - 1;
  const std::string badIndex = corrupt("index.ply", [&](std::string& b) {
    const int32_t big = int32_t(side * side);
    std::memcpy(&b[faceData + size_t(lastFace) * 13 + 5], &big, 4);
  });
  expectThrowContaining<FormatError>([&] { readPly(badIndex); },
                                     "face " + std::to_string(lastFace) + " references vertex " +
                                         std::to_string(side * side));
  const std::string nan = corrupt("nan.ply", [&](std::string& b) {
    const float inf = std::numeric_limits<float>::infinity();
    std::memcpy(&b[vertexData + size_t(side * side - 1) * 12 + 8], &inf, 4);
  });
  expectThrowContaining<FormatError>([&] { readPly(nan); },
                                     "vertex " + std::to_string(side * side - 1) + " has a non-finite coordinate");
  // A quad and a 2-gon take 17 + 9 bytes, the size of two triangles: the byte count
  // matches the common layout, the records do not.
  const std::string mixed = corrupt("mixed.ply", [&](std::string& b) {
    std::string tail;
    tail += char(4);
    for (int32_t v : {0, 1, 2, 3}) tail.append(reinterpret_cast<const char*>(&v), 4);
    tail += char(2);
    for (int32_t v : {0, 1}) tail.append(reinterpret_cast<const char*>(&v), 4);
    b.replace(b.size() - 26, 26, tail);
  });
  expectThrowContaining<FormatError>([&] { readPly(mixed); }, "has 2 vertices");
  const std::string truncated = corrupt("short.ply", [&](std::string& b) { b.resize(b.size() - 7); });
  expectThrowContaining<FormatError>([&] { readPly(truncated); }, "short.ply");
  const std::string trailing = corrupt("trail.ply", [&](std::string& b) { b += "x"; });
  expectThrowContaining<FormatError>([&] { readPly(trailing); }, "trailing");
}

TEST(Ply, AsciiWithVertexIndexCommentsAndSt) {
  const std::string text =
      "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement vertex 4\r\nproperty float x\r\n"
      "property float y\r\nproperty float z\r\nproperty float s\r\nproperty float t\r\nelement face 2\r\n"
      "property list uchar int vertex_index\r\nend_header\r\n"
      "0 0 0 0 0\r\n1 0 0 1 0\r\n1 1 0.5 1 1\r\n0 1 1e-7 0 1\r\n3 0 1 2\r\n4 0 2 3 1\r\n";
  const Mesh m = parsePly(text, "a.ply");
  EXPECT_EQ(m.vertices, quadMesh().vertices);
  ASSERT_EQ(m.faces.rows(), 3);
  EXPECT_EQ(m.uv(2, 0), 1.0f);
  EXPECT_EQ(m.uv(3, 1), 1.0f);
  std::string bad = text;
  bad.replace(bad.find("1 1 0.5"), 7, "1 x 0.5");
  expectThrowContaining<FormatError>([&] { parsePly(bad, "b.ply"); }, "b.ply: not a number: 'x' (line 15)");
  std::string range = text;
  range.replace(range.find("4 0 2 3 1"), 9, "4 0 2 3 9");
  expectThrowContaining<FormatError>([&] { parsePly(range, "r.ply"); }, "face 1 references vertex 9 outside [0, 4)");
  expectThrowContaining<FormatError>([&] { parsePly(text.substr(0, text.size() - 6), "t.ply"); }, "(line 18)");
}

TEST(Ply, BigEndianMatchesLittleEndian) {
  auto be = [](auto v) {
    std::string s = bin(v);
    std::reverse(s.begin(), s.end());
    return s;
  };
  std::string h =
      "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
      "property double z\nelement face 1\nproperty list uchar short vertex_indices\nend_header\n";
  std::string body;
  for (int i = 0; i < 3; ++i) body += be(float(i)) + be(float(2 * i)) + be(double(0.25 * i));
  body += bin(uint8_t(3)) + be(int16_t(2)) + be(int16_t(1)) + be(int16_t(0));
  const Mesh m = parsePly(h + body, "be.ply");
  ASSERT_EQ(m.vertices.rows(), 3);
  EXPECT_EQ(m.vertices(2, 1), 4.0f);
  EXPECT_EQ(m.vertices(1, 2), 0.25f);
  EXPECT_EQ(m.faces.row(0), (Eigen::RowVector3i(2, 1, 0)).cast<int32_t>());
}

TEST(Ply, TriStripsWithRestarts) {
  std::string h =
      "ply\nformat ascii 1.0\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\n"
      "element tristrips 1\nproperty list int int vertex_indices\nend_header\n";
  std::string v = "0 0 0\n1 0 0\n0 1 0\n1 1 0\n2 0 0\n2 1 0\n";
  const Mesh m = parsePly(h + v + "8 0 1 2 3 -1 1 4 3\n", "s.ply");
  ASSERT_EQ(m.faces.rows(), 3);
  EXPECT_EQ(m.faces.row(0), (Eigen::RowVector3i(0, 1, 2)).cast<int32_t>());
  EXPECT_EQ(m.faces.row(1), (Eigen::RowVector3i(2, 1, 3)).cast<int32_t>());
  EXPECT_EQ(m.faces.row(2), (Eigen::RowVector3i(1, 4, 3)).cast<int32_t>());
  // every strip triangle faces the same way as the first (+z normals)
  for (Index f = 0; f < m.faces.rows(); ++f) {
    const Eigen::Vector3f a = m.vertices.row(m.faces(f, 0)), b = m.vertices.row(m.faces(f, 1)),
                          c = m.vertices.row(m.faces(f, 2));
    EXPECT_GT((b - a).cross(c - a).z(), 0) << "triangle " << f;
  }
}

TEST(Ply, PerFaceTexcoordsRoundTrip) {
  TempDir d;
  Mesh m = quadMesh();
  m.texcoords.resize(6, 2);
  m.texcoords << 0, 0, 1, 0, 1, 1, 0.5f, 0.5f, 0.25f, 0.75f, 0, 1;
  m.faceTexcoords.resize(2, 3);
  m.faceTexcoords << 0, 1, 2, 3, 4, 5;
  writePly(d.file("t.ply"), m);
  const Mesh r = readPly(d.file("t.ply"));
  ASSERT_EQ(r.faceTexcoords.rows(), 2);
  for (Index f = 0; f < 2; ++f)
    for (int c = 0; c < 3; ++c)
      EXPECT_EQ(r.texcoords.row(r.faceTexcoords(f, c)), m.texcoords.row(m.faceTexcoords(f, c)));
}

TEST(Ply, EmptyElements) {
  // found by the fuzzer: zero vertices must not copy into an empty matrix
  const std::string h =
      "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
      "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n";
  const Mesh m = parsePly(h, "e.ply");
  EXPECT_EQ(m.vertices.rows(), 0);
  EXPECT_EQ(m.faces.rows(), 0);
  expectThrowContaining<FormatError>([&] { parsePly(h + std::string(40, '\0'), "e.ply"); }, "trailing bytes");
}

TEST(Ply, ElementWithoutPropertiesTakesNoTimeWhateverItsCount) {
  // found by the fuzzer: a property-less element claiming 2^62 records made the parser loop over nothing
  const std::string h =
      "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
      "property float z\nelement junk 4611686018427387904\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n";
  const std::string body = bin(1.0f) + bin(2.0f) + bin(3.0f) + std::string(1, '\3') + bin(0) + bin(0) + bin(0);
  const Mesh m = parsePly(h + body, "j.ply");
  ASSERT_EQ(m.vertices.rows(), 1);
  EXPECT_EQ(m.vertices(0, 2), 3.0f);
  ASSERT_EQ(m.faces.rows(), 1);
  EXPECT_EQ(m.faces(0, 1), 0);
  expectThrowContaining<FormatError>([&] { parsePly(h + body + "x", "j.ply"); }, "trailing bytes");
}

TEST(Ply, FailedWriteLeavesNoFile) {
  TempDir d;
  const std::string target = d.file("sub/missing/m.ply");
  EXPECT_THROW(writePly(target, quadMesh()), IoError);
  EXPECT_FALSE(std::filesystem::exists(target));
}

}  // namespace
}  // namespace st::io
