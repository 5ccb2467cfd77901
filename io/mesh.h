// A triangle mesh: V x 3 float positions, F x 3 int32 vertex indices.
#pragma once
#include <Eigen/Core>
#include <cstdint>

#include "model/tensor.h"

namespace st::io {

using Faces = Eigen::Matrix<int32_t, Eigen::Dynamic, 3, Eigen::RowMajor>;

struct Mesh {
  Mat<float> vertices;  ///< V x 3
  Faces faces;          ///< F x 3, indices into vertices
  Mat<float> uv;        ///< V x 2 per-vertex texture coordinates, or empty
  Mat<float> texcoords; ///< T x 2 per-corner texture coordinates (OBJ vt, PLY texcoord), or empty
  Faces faceTexcoords;  ///< F x 3 indices into texcoords (one per face corner), or empty
};

}  // namespace st::io
