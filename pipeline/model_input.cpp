#include "pipeline/model_input.h"

#include "model/errors.h"

namespace st::pipeline {

PointSet encoderInputFromOffsets(const io::Model& m, const Mat<float>& offsets, const std::vector<char>* keep,
                                 const std::string& what) {
  const Index V = m.canonical.vertices.rows();
  if (offsets.rows() != V)
    throw ShapeError(what + ": " + std::to_string(offsets.rows()) + " vertices, the model's canonical has " +
                     std::to_string(V) + " (map other topologies onto the canonical first)");
  if (keep && Index(keep->size()) != V) throw ShapeError(what + ": the mask does not match the vertex count");
  auto kept = [&](Index v) { return !keep || (*keep)[size_t(v)]; };
  PointSet out;
  if (!m.samples) {
    Index n = 0;
    for (Index i = 0; i < V; ++i) n += kept(i) ? 1 : 0;
    out.positions.resize(n, 3);
    out.offsets.resize(n, 3);
    for (Index i = 0, r = 0; i < V; ++i)
      if (kept(i)) {
        out.positions.row(r) = m.canonical.vertices.row(i);
        out.offsets.row(r++) = offsets.row(i);
      }
    if (n == 0) throw ValueError(what + ": the mask selects no vertex");
    return out;
  }
  std::vector<Index> use;
  for (size_t s = 0; s < m.samples->face.size(); ++s) {
    const auto f = m.canonical.faces.row(m.samples->face[s]);
    if (kept(f[0]) && kept(f[1]) && kept(f[2])) use.push_back(Index(s));
  }
  if (use.empty()) throw ValueError(what + ": the mask leaves no encoder sample (no triangle fully inside it)");
  out.positions.resize(Index(use.size()), 3);
  out.offsets.resize(Index(use.size()), 3);
  for (size_t r = 0; r < use.size(); ++r) {
    const Index s = use[r];
    const auto f = m.canonical.faces.row(m.samples->face[size_t(s)]);
    const auto b = m.samples->barycentric.row(s);
    for (int c = 0; c < 3; ++c) {
      out.positions(Index(r), c) = b[0] * m.canonical.vertices(f[0], c) + b[1] * m.canonical.vertices(f[1], c) +
                                   b[2] * m.canonical.vertices(f[2], c);
      out.offsets(Index(r), c) = b[0] * offsets(f[0], c) + b[1] * offsets(f[1], c) + b[2] * offsets(f[2], c);
    }
  }
  return out;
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
