#include <gtest/gtest.h>

#include "io/atomic_file.h"
#include "io/mesh_io.h"
#include "io/obj.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;

TEST(Obj, EveryFaceFormPolygonsNegativeIndicesCommentsGroups) {
  const std::string text =
      "# a comment\nmtllib x.mtl\no thing\ng group1\nv 0 0 0\nv 1 0 0 0.5 0.5 0.5\nv 1 1 0\nv 0 1 0 1.0\n"
      "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\ns off\nusemtl m\n"
      "f 1/1 2/2 3/3 4/4\n"     // v/vt quad
      "f -4/-4 -2/-2 -1/-1\n";  // negative indices
  const Mesh m = parseObj(text, "a.obj");
  ASSERT_EQ(m.vertices.rows(), 4);
  ASSERT_EQ(m.faces.rows(), 3);
  EXPECT_EQ(m.faces.row(1), (Eigen::RowVector3i(0, 2, 3)).cast<int32_t>());
  EXPECT_EQ(m.faces.row(2), (Eigen::RowVector3i(0, 2, 3)).cast<int32_t>());
  ASSERT_EQ(m.faceTexcoords.rows(), 3);
  EXPECT_EQ(m.texcoords.row(m.faceTexcoords(0, 2)), Eigen::RowVector2f(1, 1));
  const Mesh n = parseObj("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\nf 1/ 2/ 3/\nf 3 2 1\n", "b.obj");
  EXPECT_EQ(n.faces.rows(), 3);
  EXPECT_EQ(n.faceTexcoords.rows(), 0);
  // a statement continued with '\', the v/vt/vn form
  const Mesh c =
      parseObj("v 0 0 0\nv 1 0 \\\n 7\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvn 0 0 1\nf 1/1/1 2/2/1 \\\n 3/3/1\n", "c.obj");
  EXPECT_EQ(c.vertices(1, 2), 7.0f);
  EXPECT_EQ(c.faces.rows(), 1);
  EXPECT_EQ(c.faceTexcoords.rows(), 1);
}

TEST(Obj, RoundTripWithTexcoordsIsExact) {
  TempDir d;
  Mesh m;
  m.vertices.resize(4, 3);
  m.vertices << 0.1f, 1.0f / 3.0f, -2e-7f, 12345.678f, 0, 1, 1, 1, 1, -1, 0.5f, 3;
  m.faces.resize(2, 3);
  m.faces << 0, 1, 2, 0, 2, 3;
  m.texcoords.resize(5, 2);
  m.texcoords << 0, 0, 1, 0, 1, 1, 0, 1, 0.123456789f, 0.987654321f;
  m.faceTexcoords.resize(2, 3);
  m.faceTexcoords << 0, 1, 2, 0, 2, 4;
  writeMesh(d.file("m.obj"), m);
  const Mesh r = readMesh(d.file("m.obj"));
  EXPECT_EQ(r.vertices, m.vertices);
  EXPECT_EQ(r.faces, m.faces);
  EXPECT_EQ(r.faceTexcoords, m.faceTexcoords);
  EXPECT_EQ(r.texcoords, m.texcoords);
  // and through PLY, per-corner texcoords survive
  writeMesh(d.file("m.ply"), r);
  const Mesh p = readMesh(d.file("m.ply"));
  for (Index f = 0; f < 2; ++f)
    for (int k = 0; k < 3; ++k)
      EXPECT_EQ(p.texcoords.row(p.faceTexcoords(f, k)), m.texcoords.row(m.faceTexcoords(f, k)));
}

TEST(Obj, RejectsJunk) {
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 0\nv 1 x 0\n", "j.obj"); }, "j.obj:2: not a number: 'x'");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 nan\n", "n.obj"); }, "n.obj:1: a coordinate is not finite");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 1e99999\n", "i.obj"); }, "not finite");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 0\nv 1 0 0\nf 1 2 3\n", "r.obj"); },
                                     "r.obj:3: vertex index 3 out of range (2 so far)");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 0\nf 0 1 1\n", "z.obj"); }, "vertex index 0 out of range");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 0\nv 1 0 0\nf 1 2\n", "t.obj"); }, "at least 3 corners");
  expectThrowContaining<FormatError>(
      [] { parseObj("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 2 3\n", "m.obj"); },
      "m.obj:6: some faces have texture coordinates and some do not");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0 0\nbogus 1\n", "u.obj"); },
                                     "u.obj:2: unknown statement 'bogus'");
  expectThrowContaining<FormatError>([] { parseObj("# nothing\n", "e.obj"); }, "e.obj: no vertices");
  expectThrowContaining<FormatError>([] { parseObj("v 0 0\n", "s.obj"); }, "needs x, y and z");
  expectThrowContaining<IoError>([] { readMesh("/nonexistent/x.stl"); }, "unsupported mesh format '.stl'");
}

}  // namespace
}  // namespace st::io

namespace st::io {
namespace {

TEST(Obj, TheBundledUvLayoutIsTheNeutralWithTwoUdimTiles) {
  const std::string dir = std::string(ST_SOURCE_DIR) + "/data/ict-face/";
  const Mesh uv = readMesh(dir + "neutral_uv.obj"), ply = readMesh(dir + "neutral.ply");
  ASSERT_EQ(uv.vertices.rows(), ply.vertices.rows());
  EXPECT_EQ(uv.vertices, ply.vertices);  // both float32 of the same millimetre values
  EXPECT_EQ(uv.faces, ply.faces);        // the same triangulation
  ASSERT_EQ(uv.faceTexcoords.rows(), uv.faces.rows());
  EXPECT_GT(uv.texcoords.rows(), uv.vertices.rows());  // seams: more corners' UVs than vertices
  EXPECT_GE(uv.texcoords.minCoeff(), 0.0f);
  EXPECT_LT(uv.texcoords.col(0).maxCoeff(), 2.0f);  // u in [0, 2): UDIM tiles 1001 and 1002
  EXPECT_GT(uv.texcoords.col(0).maxCoeff(), 1.0f);
  EXPECT_LT(uv.texcoords.col(1).maxCoeff(), 1.0f);
}

}  // namespace
}  // namespace st::io
