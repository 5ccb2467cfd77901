// geometry/submesh.h.
#include <gtest/gtest.h>

#include "geometry/submesh.h"
#include "model/errors.h"

namespace st::geometry {
namespace {

TEST(SubMesh, KeepsTheFacesInsideAndReindexes) {
  io::Mesh m;
  m.vertices = Mat<float>::Random(5, 3);
  m.faces.resize(3, 3);
  m.faces << 0, 1, 2, 1, 3, 4, 2, 3, 4;
  const io::Mesh s = subMesh(m, {0, 1, 1, 1, 1});
  ASSERT_EQ(s.vertices.rows(), 4);
  EXPECT_EQ(s.vertices.row(0), m.vertices.row(1));
  ASSERT_EQ(s.faces.rows(), 2);
  EXPECT_EQ(s.faces.row(0), (Eigen::Matrix<int32_t, 1, 3>() << 0, 2, 3).finished());
}

}  // namespace
}  // namespace st::geometry
