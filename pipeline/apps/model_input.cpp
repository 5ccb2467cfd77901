#include "pipeline/apps/model_input.h"

#include "model/errors.h"

namespace st::pipeline {

std::vector<SurfacePoint> encoderPoints(const io::Model& m, const std::vector<char>* keep, const std::string& what) {
  const Index V = m.canonical.vertices.rows();
  if (keep && Index(keep->size()) != V) throw ShapeError(what + ": the mask does not match the vertex count");
  auto kept = [&](Index v) { return !keep || (*keep)[size_t(v)]; };
  std::vector<SurfacePoint> out;
  if (!m.samples) {
    for (Index v = 0; v < V; ++v)
      if (kept(v)) out.push_back(SurfacePoint::atVertex(v));
    if (out.empty()) throw ValueError(what + ": the mask selects no vertex");
    return out;
  }
  for (size_t s = 0; s < m.samples->face.size(); ++s) {
    const auto f = m.canonical.faces.row(m.samples->face[s]);
    if (!kept(f[0]) || !kept(f[1]) || !kept(f[2])) continue;
    const auto b = m.samples->barycentric.row(Index(s));
    out.push_back({{Index(f[0]), Index(f[1]), Index(f[2])}, {b[0], b[1], b[2]}});
  }
  if (out.empty()) throw ValueError(what + ": the mask leaves no encoder sample (no triangle fully inside it)");
  return out;
}

Mat<float> interpolateAt(const Mat<float>& values, const std::vector<SurfacePoint>& points) {
  Mat<float> out(Index(points.size()), values.cols());
  for (size_t r = 0; r < points.size(); ++r) {
    const SurfacePoint& p = points[r];
    for (Index c = 0; c < values.cols(); ++c)
      out(Index(r), c) = p.weight[0] * values(p.corner[0], c) + p.weight[1] * values(p.corner[1], c) +
                         p.weight[2] * values(p.corner[2], c);
  }
  return out;
}

PointSet encoderInputFromOffsets(const io::Model& m, const Mat<float>& offsets, const std::vector<char>* keep,
                                 const std::string& what) {
  const Index V = m.canonical.vertices.rows();
  if (offsets.rows() != V)
    throw ShapeError(what + ": " + std::to_string(offsets.rows()) + " vertices, the model's canonical has " +
                     std::to_string(V) + " (map other topologies onto the canonical first)");
  const std::vector<SurfacePoint> points = encoderPoints(m, keep, what);
  return {interpolateAt(m.canonical.vertices, points), interpolateAt(offsets, points), points};
}

PointSet encoderInput(const io::Model& m, const Mat<float>& vertices, const std::vector<char>* keep,
                      const std::string& what) {
  if (vertices.rows() != m.canonical.vertices.rows())
    throw ShapeError(what + ": " + std::to_string(vertices.rows()) + " vertices, the model's canonical has " +
                     std::to_string(m.canonical.vertices.rows()) +
                     " (map other topologies onto the canonical first)");
  return encoderInputFromOffsets(m, vertices - m.canonical.vertices, keep, what);
}

double millimetresPerUnit(const std::string& units) {
  if (units == "mm") return 1;
  if (units == "cm") return 10;
  if (units == "m") return 1000;
  if (units == "in") return 25.4;
  throw ValueError("unknown units '" + units + "' (mm, cm, m or in)");
}

}  // namespace st::pipeline
