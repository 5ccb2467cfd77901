#include "geometry/subdivision.h"

#include "geometry/normals.h"
#include "model/errors.h"

namespace st::geometry {

Subdivided subdivideLinear(const io::Mesh& base, int levels) {
  if (levels < 0 || levels > 8) throw ValueError("subdivide: the levels must be in 0..8");
  if (base.faces.rows() == 0) throw ValueError("subdivide: the mesh has no faces");
  const bool corners = base.faceTexcoords.rows() == base.faces.rows() && base.texcoords.rows() > 0;
  const bool perVertex = !corners && base.uv.rows() == base.vertices.rows() && base.uv.rows() > 0;
  const Subdivision sub = Subdivision::ofLevels(base.faces, base.vertices.rows(), levels);
  Subdivided s;
  s.mesh.vertices = sub.apply(base.vertices);
  s.mesh.faces = sub.faces;
  // normals interpolate linearly (midpoints of midpoints are barycentric blends), normalised at the end
  s.normals = sub.apply(vertexNormals(base.vertices, base.faces));
  for (Index v = 0; v < s.normals.rows(); ++v) {
    const float len = s.normals.row(v).norm();
    if (len > 0) s.normals.row(v) /= len;
  }
  if (perVertex) s.mesh.uv = sub.apply(base.uv);
  if (corners) {  // the corners' own index set, split in the same pattern: seams stay seams
    const Subdivision tex = Subdivision::ofLevels(base.faceTexcoords, base.texcoords.rows(), levels);
    s.mesh.texcoords = tex.apply(base.texcoords);
    s.mesh.faceTexcoords = tex.faces;
  }
  return s;
}

Mat<float> subdivideLinear(const Mat<float>& V, const io::Faces& F, Index minVertices, io::Faces* denseFaces) {
  const Subdivision sub(F, V.rows(), minVertices);
  if (denseFaces) *denseFaces = sub.faces;
  return sub.apply(V);
}

}  // namespace st::geometry
