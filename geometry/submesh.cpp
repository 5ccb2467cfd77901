#include "geometry/submesh.h"

#include "model/errors.h"

namespace st::geometry {

io::Mesh subMesh(const io::Mesh& mesh, const std::vector<char>& keep) {
  const Index V = mesh.vertices.rows();
  if (Index(keep.size()) != V) throw ShapeError("sub-mesh: the mask does not match the vertex count");
  std::vector<int32_t> remap(size_t(V), -1);
  Index n = 0;
  for (Index i = 0; i < V; ++i)
    if (keep[size_t(i)]) remap[size_t(i)] = int32_t(n++);
  io::Mesh out;
  out.vertices.resize(n, 3);
  if (mesh.uv.rows() == V) out.uv.resize(n, 2);
  for (Index i = 0; i < V; ++i)
    if (remap[size_t(i)] >= 0) {
      out.vertices.row(remap[size_t(i)]) = mesh.vertices.row(i);
      if (out.uv.size()) out.uv.row(remap[size_t(i)]) = mesh.uv.row(i);
    }
  std::vector<Index> faces;
  for (Index f = 0; f < mesh.faces.rows(); ++f) {
    const auto t = mesh.faces.row(f);
    if (remap[size_t(t[0])] >= 0 && remap[size_t(t[1])] >= 0 && remap[size_t(t[2])] >= 0) faces.push_back(f);
  }
  const bool corners = mesh.faceTexcoords.rows() == mesh.faces.rows() && mesh.texcoords.size();
  out.faces.resize(Index(faces.size()), 3);
  if (corners) {
    out.texcoords = mesh.texcoords;
    out.faceTexcoords.resize(Index(faces.size()), 3);
  }
  for (size_t k = 0; k < faces.size(); ++k) {
    for (int c = 0; c < 3; ++c) out.faces(Index(k), c) = remap[size_t(mesh.faces(faces[k], c))];
    if (corners) out.faceTexcoords.row(Index(k)) = mesh.faceTexcoords.row(faces[k]);
  }
  return out;
}

}  // namespace st::geometry
