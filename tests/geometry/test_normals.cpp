// geometry/normals.h.
#include <gtest/gtest.h>

#include "geometry/normals.h"
#include "tests/common/meshes.h"

namespace st::geometry {
namespace {

using st::test::uvMesh;

TEST(Normals, AreaWeightedUnitVectors) {
  const io::Mesh m = uvMesh({{0, 0}, {1, 0}, {0, 1}}, {{0, 1, 2}});
  const Mat<float> n = vertexNormals(m.vertices, m.faces);
  for (Index i = 0; i < 3; ++i) EXPECT_NEAR(n.row(i).norm(), 1.0f, 1e-6f);
  EXPECT_GT(n(0, 2), 0.9f);  // counter-clockwise in the xy plane: +z
}

}  // namespace
}  // namespace st::geometry
