// Per-vertex normals of a triangle mesh.
//
//   vertices  V x 3 float positions      faces  F x 3 int32 triangles
//   returns   V x 3 float unit normals (zero rows for vertices no face uses)
#pragma once
#include "io/mesh.h"

namespace st::geometry {

/// Unit area-weighted vertex normals of a triangle mesh (zero for unused vertices).
Mat<float> vertexNormals(const Mat<float>& vertices, const io::Faces& faces);

}  // namespace st::geometry
