#include "pipeline/apps/model_codes.h"

#include "geometry/projection.h"
#include "io/embree/scene.h"
#include "model/errors.h"

namespace st::pipeline {

std::vector<SurfacePoint> canonicalLocations(const io::Model& model, PointsRef<float> points, const io::Faces* faces,
                                             const std::string& what) {
  const Mat<float>& C = model.canonical.vertices;
  const double extent = (C.colwise().maxCoeff() - C.colwise().minCoeff()).cwiseAbs().maxCoeff();
  const bool sameTopology = points.rows() == C.rows() && faces && faces->rows() == model.canonical.faces.rows() &&
                            *faces == model.canonical.faces;
  if (points.rows() == C.rows() &&
      (sameTopology || (points - C).cwiseAbs().maxCoeff() <= 1e-5 * std::max(extent, 1.0)))
    return vertexPoints(C.rows());  // the canonical topology: vertex by vertex
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, C, model.canonical.faces);
  const float limit = float(geometry::kProjectionLimit * model.config().positionScale);
  const geometry::SurfaceProjection p = geometry::projectOntoSurface(scene, Mat<float>(points), limit);
  if (p.missed >= 0)
    throw ValueError(what + " " + std::to_string(p.missed) + " is farther than " + std::to_string(limit) + " " +
                     model.config().units + " from the canonical surface (is the topology in canonical space?)");
  std::vector<SurfacePoint> out(p.hits.size());
  for (size_t i = 0; i < p.hits.size(); ++i) {
    const io::embree::ClosestPoint& h = p.hits[i];
    const auto f = model.canonical.faces.row(h.face);
    out[i] = {{Index(f[0]), Index(f[1]), Index(f[2])}, {h.bary[0], h.bary[1], h.bary[2]}};
  }
  return out;
}

RowVec<float> encodeCode(const io::Model& m, const PointSet& tokens, const PointSet* fit, const ChunkOptions& options,
                         Workspace<float>* ws, LinearFitCache<float>* cache) {
  const ModelConfig& c = m.config();
  const Index L = c.linearCodeSize, C = c.codeSize;
  if (L == 0) return encode(m.params, tokens.positions, tokens.offsets, options, ws);
  const PointSet& f = fit ? *fit : tokens;
  if (f.at.size() != size_t(f.offsets.rows()))
    throw ShapeError("encode: the points of a linear fit need their canonical surface locations");
  const RowVec<float> a =
      cache ? cache->at(*m.linear, f.at)(f.offsets) : fitLinearCoefficients(*m.linear, f.at, f.offsets);
  if (L == C) return a;
  if (tokens.at.size() != size_t(tokens.offsets.rows()))
    throw ShapeError("encode: the encoder's tokens need their canonical surface locations");
  const Mat<float> residual = tokens.offsets - linearOffsets(*m.linear, tokens.at, Mat<float>(a));
  RowVec<float> z = encode(m.params, tokens.positions, residual, options, ws);
  z.head(L) = a;
  return z;
}

PointSet linearFitInput(const io::Model& m, const Mat<float>& vertices, const EncoderSelection& sel) {
  if (!sel.vertices.empty() || sel.markers > 0)  // sparse input: the tokens themselves
    return selectEncoderInput(m, vertices, sel, "encode");
  const Index V = m.canonical.vertices.rows();
  if (vertices.rows() != V || (!sel.keep.empty() && Index(sel.keep.size()) != V))
    throw ShapeError("encode: the mesh or the mask does not match the model's " + std::to_string(V) + " vertices");
  PointSet fit;  // every kept vertex, then the same random subset as the tokens
  for (Index v = 0; v < V; ++v)
    if (sel.keep.empty() || sel.keep[size_t(v)]) fit.at.push_back(SurfacePoint::atVertex(v));
  if (fit.at.empty()) throw ValueError("encode: the mask selects no vertex");
  fit.positions = interpolateAt(m.canonical.vertices, fit.at);
  fit.offsets = interpolateAt(Mat<float>(vertices - m.canonical.vertices), fit.at);
  return randomSubset(fit, sel.subset, sel.subsetSeed);
}

RowVec<float> encodeMesh(const io::Model& m, const Mat<float>& vertices, const EncoderSelection& sel,
                         const std::string& what, const ChunkOptions& options, Workspace<float>* ws) {
  const PointSet tokens = selectEncoderInput(m, vertices, sel, what);
  if (m.config().linearCodeSize == 0) return encodeCode(m, tokens, nullptr, options, ws);
  const PointSet fit = linearFitInput(m, vertices, sel);
  return encodeCode(m, tokens, &fit, options, ws);
}

Mat<float> linearPart(const io::Model& m, const DecoderCodes<float>& codes, const std::vector<SurfacePoint>& at) {
  const Index L = m.config().linearCodeSize;
  if (L == 0) return Mat<float>::Zero(Index(at.size()), 3);
  if (codes.tables.empty()) throw ShapeError("decode: no codes");
  return linearOffsets(*m.linear, at, Mat<float>(codes.tables[0].leftCols(L)), codes.tokenCode);
}

Mat<float> decodeOffsets(const io::Model& m, const DecoderCodes<float>& codes, PointsRef<float> points,
                         const ChunkOptions& options, Workspace<float>* ws, const std::vector<SurfacePoint>* located) {
  Mat<float> out = decode(m.params, codes, points, options, ws);
  if (m.config().linearCodeSize == 0) return out;
  std::vector<SurfacePoint> own;
  if (!located) own = canonicalLocations(m, points, nullptr, "decode: point");
  const std::vector<SurfacePoint>& at = located ? *located : own;
  if (at.size() != size_t(points.rows()))
    throw ShapeError("decode: " + std::to_string(at.size()) + " canonical locations for " +
                     std::to_string(points.rows()) + " points");
  out += linearPart(m, codes, at);
  return out;
}

void attachUvs(io::Mesh& canonical, const io::Mesh& uv, const std::string& what) {
  if (uv.vertices.rows() != canonical.vertices.rows())
    throw ShapeError(what + ": " + std::to_string(uv.vertices.rows()) + " vertices, the canonical has " +
                     std::to_string(canonical.vertices.rows()) + " (the UV mesh must be in the canonical topology)");
  if (uv.faces.rows() != canonical.faces.rows() || uv.faces != canonical.faces)
    throw ShapeError(what + ": its faces are not the canonical's (" + std::to_string(uv.faces.rows()) + " against " +
                     std::to_string(canonical.faces.rows()) + "; the UV mesh must be in the canonical topology)");
  const bool corners = uv.faceTexcoords.rows() == uv.faces.rows() && uv.texcoords.rows() > 0;
  if (!corners && uv.uv.rows() != uv.vertices.rows())
    throw ValueError(what + ": the mesh has no texture coordinates (per corner or per vertex)");
  if (!(corners ? uv.texcoords : uv.uv).allFinite()) throw ValueError(what + ": its UVs hold NaN or Inf");
  canonical.uv = corners ? Mat<float>() : uv.uv;
  canonical.texcoords = corners ? uv.texcoords : Mat<float>();
  canonical.faceTexcoords = corners ? uv.faceTexcoords : io::Faces();
}

}  // namespace st::pipeline
