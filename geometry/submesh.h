// The part of a mesh on a subset of its vertices.
//
//   mesh  V vertices (uv V x 2 and per-corner texcoords carried along)
//   keep  V flags
//   returns the kept vertices in their order, the faces whose three corners are
//   kept (reindexed, in their order) and those faces' texcoord corners
#pragma once
#include <vector>

#include "io/mesh.h"

namespace st::geometry {

/// ShapeError when keep does not have one flag per vertex.
io::Mesh subMesh(const io::Mesh& mesh, const std::vector<char>& keep);

}  // namespace st::geometry
