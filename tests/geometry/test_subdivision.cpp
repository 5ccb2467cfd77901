// geometry/subdivision.h: midpoint subdivision of positions, UVs (seams kept) and normals.
#include <gtest/gtest.h>

#include <algorithm>
#include <set>
#include <string>
#include <utility>

#include "geometry/normals.h"
#include "geometry/subdivision.h"
#include "io/mesh_io.h"
#include "model/errors.h"

namespace st::geometry {
namespace {

TEST(Subdivide, MidpointsOfPositionsUvsAndNormalsWithSeamsKept) {
  const io::Mesh base = io::readMesh(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral_uv.obj");
  ASSERT_EQ(base.faceTexcoords.rows(), base.faces.rows());
  const Subdivided s = subdivideLinear(base, 1);
  const Index F = base.faces.rows();
  ASSERT_EQ(s.mesh.faces.rows(), 4 * F);
  ASSERT_EQ(s.mesh.faceTexcoords.rows(), 4 * F);
  // Euler: every edge got one midpoint vertex, and the old vertices stay first, unchanged
  std::set<std::pair<int32_t, int32_t>> edges, texEdges;
  for (Index f = 0; f < F; ++f)
    for (int k = 0; k < 3; ++k) {
      const int32_t a = base.faces(f, k), b = base.faces(f, (k + 1) % 3);
      edges.insert({std::min(a, b), std::max(a, b)});
      const int32_t ta = base.faceTexcoords(f, k), tb = base.faceTexcoords(f, (k + 1) % 3);
      texEdges.insert({std::min(ta, tb), std::max(ta, tb)});
    }
  EXPECT_EQ(s.mesh.vertices.rows(), base.vertices.rows() + Index(edges.size()));
  EXPECT_EQ(s.mesh.texcoords.rows(), base.texcoords.rows() + Index(texEdges.size()));  // seams: one UV per side
  EXPECT_EQ(s.mesh.vertices.topRows(base.vertices.rows()), base.vertices);
  const Mat<float> n0 = vertexNormals(base.vertices, base.faces);
  double worstPos = 0, worstUv = 0, worstNormal = 0;
  for (Index f = 0; f < F; f += 7) {
    // the centre child (corner k is the midpoint of parent edge k, k + 1)
    for (int k = 0; k < 3; ++k) {
      const int32_t a = base.faces(f, k), b = base.faces(f, (k + 1) % 3), m = s.mesh.faces(4 * f + 3, k);
      worstPos = std::max(worstPos, double((s.mesh.vertices.row(m) -
                                            0.5f * (base.vertices.row(a) + base.vertices.row(b))).norm()));
      const int32_t ta = base.faceTexcoords(f, k), tb = base.faceTexcoords(f, (k + 1) % 3),
                    tm = s.mesh.faceTexcoords(4 * f + 3, k);
      worstUv = std::max(worstUv, double((s.mesh.texcoords.row(tm) -
                                          0.5f * (base.texcoords.row(ta) + base.texcoords.row(tb))).norm()));
      const Eigen::RowVector3f want = (n0.row(a) + n0.row(b)).normalized();
      worstNormal = std::max(worstNormal, double((s.normals.row(m) - want).norm()));
    }
  }
  EXPECT_LT(worstPos, 1e-5);
  EXPECT_LT(worstUv, 1e-7);
  EXPECT_LT(worstNormal, 1e-6);
  EXPECT_THROW(subdivideLinear(base, 9), ValueError);
  EXPECT_EQ(subdivideLinear(base, 0).mesh.faces, base.faces);
}

}  // namespace
}  // namespace st::geometry
