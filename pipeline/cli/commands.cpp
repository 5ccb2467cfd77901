#include "pipeline/cli/commands.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <map>
#include <optional>
#include <sstream>
#include <vector>

#include "geometry/projection.h"
#include "geometry/submesh.h"
#include "io/atomic_file.h"
#include "io/code_json.h"
#include "io/embree/scene.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "model/errors.h"
#include "model/init.h"
#include "model/network.h"
#include "pipeline/apps/applications.h"
#include "pipeline/apps/model_codes.h"
#include "pipeline/apps/model_input.h"
#include "pipeline/cli/command_values.h"

namespace st::pipeline {

ChunkOptions chunkOptions(long chunk, double budgetMiB) {
  if (chunk < 1) throw ValueError("--chunk must be at least 1");
  if (!(budgetMiB >= 0)) throw ValueError("--memory-budget must be non-negative");
  ChunkOptions c;
  c.chunk = chunk;
  c.memoryBudget = size_t(budgetMiB * 1024 * 1024);
  return c;
}

std::vector<std::string> commaList(const std::string& text) {
  std::vector<std::string> out;
  std::stringstream ss(text);
  for (std::string item; std::getline(ss, item, ',');) out.push_back(item);
  return out;
}

namespace {

using Clock = std::chrono::steady_clock;
double secondsSince(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

using io::readMesh;

}  // namespace

void runInit(const InitOptions& o) {
  io::Mesh canonical = readMesh(o.canonical);
  if (canonical.faces.rows() == 0)
    throw FormatError(o.canonical + ": the canonical mesh has no faces (a triangulated surface is needed)");
  ModelConfig defaults;
  const Eigen::RowVector3f lo = canonical.vertices.colwise().minCoeff(), hi = canonical.vertices.colwise().maxCoeff();
  for (int k = 0; k < 3; ++k) defaults.positionCenter[size_t(k)] = 0.5 * (double(lo[k]) + double(hi[k]));
  defaults.positionScale = std::max(0.5 * double((hi - lo).maxCoeff()), 1e-12);
  defaults.offsetScale = 0.05 * defaults.positionScale;
  ModelConfig config = defaults;
  if (!o.config.empty()) config = io::configFromJson(io::readWholeFile(o.config), o.config, false, defaults);
  io::Model m;
  m.params = initializeParameters(std::make_shared<const ParameterLayout>(config), o.seed);
  m.canonical = std::move(canonical);
  io::saveModel(o.out, m);
  std::fprintf(stderr, "init: %s: %zu parameters, canonical %ld vertices / %ld triangles\n", o.out.c_str(),
               m.params.values.size(), long(m.canonical.vertices.rows()), long(m.canonical.faces.rows()));
}

void runEncode(const EncodeOptions& o) {
  const io::Model m = io::loadModel(o.model);
  const ChunkOptions chunk = chunkOptions(o.chunk);
  if (o.markers < 0 || o.points < 0) throw ValueError("--markers and --points must be positive");
  if (o.markerSeed < 0 || o.pointsSeed < 0) throw ValueError("seeds must be non-negative");
  const std::vector<std::string> paths = commaList(o.mesh);
  if (paths.empty() || std::find(paths.begin(), paths.end(), std::string()) != paths.end())
    throw ValueError("--mesh: an empty file name in '" + o.mesh + "'");
  const int Cid = m.config().identityCodeSize;
  if (paths.size() > 1 && !m.config().disentangled())
    throw ValueError(o.model + ": several --mesh files pool an identity, which needs a disentangled model "
                     "(train --disentangle)");
  // Every mesh is read and checked before anything is encoded or written.
  std::vector<io::Mesh> meshes;
  for (const std::string& path : paths) meshes.push_back(readMesh(path));
  std::optional<io::Mesh> topo;
  std::vector<char> topoKeep;
  if (!o.topology.empty()) {
    if (!o.landmarks.empty() || o.markers > 0)
      throw ValueError("--topology takes every (masked) vertex of the mesh; --landmarks and --markers need the "
                       "canonical topology");
    topo = readMesh(o.topology);
    if (!o.mask.empty()) topoKeep = readVertexMask(o.mask, topo->vertices.rows());
  }
  // the encoder's tokens, and a format-2 model's linear fit (empty: the tokens)
  std::vector<PointSet> inputs, fits;
  const bool linear = m.config().linearCodeSize > 0;
  std::string kind;
  for (size_t i = 0; i < meshes.size(); ++i) {
    if (topo) {
      PointSet in = topologyEncoderInput(topo->vertices, meshes[i].vertices, topoKeep, paths[i]);
      if (linear) in.at = canonicalLocations(m, in.positions, nullptr, o.topology + ": vertex");
      inputs.push_back(randomSubset(in, o.points, uint64_t(o.pointsSeed)));
      fits.emplace_back();
      kind = "vertices of " + o.topology;
      continue;
    }
    const Index V = m.canonical.vertices.rows();
    if (meshes[i].vertices.rows() != V)
      throw ShapeError(paths[i] + ": " + std::to_string(meshes[i].vertices.rows()) +
                       " vertices, the model's canonical has " + std::to_string(V) +
                       " (map other topologies with map-topology and pass --topology)");
    const EncoderSelection sel =
        encoderSelection(o.mask, o.landmarks, o.markers, o.markerSeed, o.points, o.pointsSeed, V);
    inputs.push_back(selectEncoderInput(m, meshes[i].vertices, sel, o.mask.empty() ? paths[i] : o.mask));
    fits.push_back(linear ? linearFitInput(m, meshes[i].vertices, sel) : PointSet{});
    kind = !o.landmarks.empty() ? "landmark vertices"
           : o.markers > 0      ? "markers"
           : m.samples          ? "encoder samples"
                                : "vertices";
  }
  const auto t0 = Clock::now();
  RowVec<float> z, identity;
  for (size_t i = 0; i < inputs.size(); ++i) {
    const RowVec<float> zi = encodeCode(m, inputs[i], fits[i].at.empty() ? nullptr : &fits[i], chunk);
    if (!zi.allFinite()) throw ValueError(o.model + ": the encoder produced a non-finite code for " + paths[i]);
    if (i == 0) {
      z = zi;
      identity = zi.head(Cid);
    } else {
      identity += zi.head(Cid);
    }
  }
  // Several meshes of one subject: the identity part is their mean, as training pools a
  // subject's scans; the expression part stays the first mesh's.
  z.head(Cid) = identity / float(inputs.size());
  io::writeCode(o.out, std::vector<float>(z.data(), z.data() + z.size()), Cid);
  if (inputs.size() == 1)
    std::fprintf(stderr, "encode: %ld %s -> %s (%.2f s)\n", long(inputs[0].positions.rows()), kind.c_str(),
                 o.out.c_str(), secondsSince(t0));
  else
    std::fprintf(stderr, "encode: %zu meshes (%ld %s each) -> the identity pooled over them, %s (%.2f s)\n",
                 inputs.size(), long(inputs[0].positions.rows()), kind.c_str(), o.out.c_str(), secondsSince(t0));
}

DecoderCodes<float> readPerVertexCodes(const std::string& path, int codeSize, Index points) {
  const std::vector<io::NamedCode> named = io::readCodes(path, codeSize);
  if (Index(named.size()) < points)
    throw ShapeError(path + ": " + std::to_string(named.size()) + " codes; per-vertex codes need one per vertex (" +
                     std::to_string(points) + ")");
  std::map<std::string, size_t> byName;
  for (size_t i = 0; i < named.size(); ++i) byName[named[i].name] = i;
  DecoderCodes<float> c;
  Mat<float> table(points, codeSize);
  c.tokenCode.resize(size_t(points));
  for (Index i = 0; i < points; ++i) {
    auto it = byName.find(std::to_string(i));
    if (it == byName.end()) throw ValueError(path + ": no code named '" + std::to_string(i) + "'");
    table.row(i) = Eigen::Map<const RowVec<float>>(named[it->second].values.data(), codeSize);
    c.tokenCode[size_t(i)] = int32_t(i);
  }
  c.tables.push_back(std::move(table));
  return c;
}

namespace {

/// The codes of a decode: one global code, per-region or per-vertex codes, or a local code on a subset.
DecoderCodes<float> decodeCodes(const DecodeOptions& o, const io::Model& m, Index points) {
  const int C = m.config().codeSize;
  const int modes = int(!o.regions.empty()) + int(o.perVertex) + int(!o.localCode.empty());
  if (modes > 1) throw ValueError("--regions, --per-vertex and --local-code exclude each other");
  if (o.localCode.empty() != o.localMask.empty()) throw ValueError("--local-code and --local-mask come together");
  if (o.perVertex) return readPerVertexCodes(o.code, C, points);
  if (!o.regions.empty()) {
    const std::vector<io::NamedCode> named = io::readCodes(o.code, C);
    std::map<std::string, size_t> byName;
    for (size_t i = 0; i < named.size(); ++i) byName[named[i].name] = i;
    DecoderCodes<float> c;
    const Regions r = readRegions(o.regions, points);
    const std::vector<std::string>& names = r.names;
    c.tokenCode = r.ofVertex;
    Mat<float> table(Index(names.size()), C);
    for (size_t k = 0; k < names.size(); ++k) {
      auto it = byName.find(names[k]);
      if (it == byName.end()) throw ValueError(o.code + ": no code named '" + names[k] + "'");
      table.row(Index(k)) = Eigen::Map<const RowVec<float>>(named[it->second].values.data(), C);
    }
    c.tables.push_back(std::move(table));
    return c;
  }
  const std::vector<float> code = io::readCode(o.code, C);
  DecoderCodes<float> c = DecoderCodes<float>::global(Eigen::Map<const RowVec<float>>(code.data(), C));
  if (!o.localCode.empty()) {
    const std::vector<float> local = io::readCode(o.localCode, C);
    const std::vector<char> keep = readVertexMask(o.localMask, points);
    Mat<float> table(2, C);
    table.row(0) = c.tables[0];
    table.row(1) = Eigen::Map<const RowVec<float>>(local.data(), C);
    c.tables[0] = table;
    c.tokenCode.resize(size_t(points));
    for (Index i = 0; i < points; ++i) c.tokenCode[size_t(i)] = keep[size_t(i)] ? 1 : 0;
  }
  return c;
}

}  // namespace

void runDecode(const DecodeOptions& o) {
  const io::Model m = io::loadModel(o.model);
  if (!o.blendweights.empty() && !m.config().disentangled())
    throw ValueError(o.model + ": --blendweights needs a disentangled model (identity_code_size > 0); this one is not");
  if (o.contextSize < 0) throw ValueError("--context-size must be positive (0: the whole decoded set)");
  if (o.contextSeed < 0) throw ValueError("--context-seed must be non-negative");
  if (!o.contextMesh.empty() && o.contextSize > 0) throw ValueError("--context-mesh and --context-size exclude each other");
  io::Mesh topo = readMesh(o.topology);
  const ChunkOptions opt = chunkOptions(o.chunk, o.memoryBudgetMiB);
  DecoderCodes<float> codes = decodeCodes(o, m, topo.vertices.rows());
  Mat<float> contextPoints;
  if (!o.contextMesh.empty()) {
    if (!codes.tokenCode.empty())
      throw ValueError("--context-mesh decodes against one global code; it does not combine with --local-code, "
                       "--regions or --per-vertex");
    contextPoints = readMesh(o.contextMesh).vertices;
    if (contextPoints.rows() == 0) throw ValueError(o.contextMesh + ": the context mesh has no vertices");
    if (!contextPoints.allFinite()) throw ValueError(o.contextMesh + ": the context mesh holds NaN or Inf");
  }
  if (o.holdStatic && o.blendweights.empty())
    throw ValueError("--hold-static holds what --blendweights changes; give --blendweights");
  // --hold-static: the codes with their own expression (a copy only when it is needed)
  const DecoderCodes<float> asGiven = o.holdStatic ? codes : DecoderCodes<float>{};
  if (!o.blendweights.empty()) {  // every code keeps its identity part and takes this expression
    const std::vector<float> e = io::readBlendweights(o.blendweights, m.expressionNames);
    const RowVec<float> x =
        expressionCodes(m.params, Mat<float>(Eigen::Map<const RowVec<float>>(e.data(), Index(e.size())))).row(0);
    for (Mat<float>& t : codes.tables) t.rightCols(x.size()).rowwise() = x;
  }
  std::optional<io::Mesh> reference;
  if (!o.reference.empty()) {
    reference = readMesh(o.reference);
    if (reference->vertices.rows() != topo.vertices.rows())
      throw ShapeError(o.reference + ": " + std::to_string(reference->vertices.rows()) +
                       " vertices, the topology has " + std::to_string(topo.vertices.rows()));
  }
  // --hold-static's weights, on the whole topology (its vertices match the canonical's when its faces do)
  const double threshold = o.staticThreshold > 0 ? o.staticThreshold : defaultStaticThreshold(m);
  Eigen::VectorXf w = o.holdStatic ? holdWeights(m, topo.vertices, &topo.faces, threshold, o.model) : Eigen::VectorXf();
  if (!o.mask.empty()) {  // decode a subset: the kept vertices (and their per-vertex codes) only
    const std::vector<char> keep = readVertexMask(o.mask, topo.vertices.rows());
    if (w.size()) {
      Eigen::VectorXf sub(std::count(keep.begin(), keep.end(), char(1)));
      for (size_t i = 0, j = 0; i < keep.size(); ++i)
        if (keep[i]) sub[Index(j++)] = w[Index(i)];
      w = sub;
    }
    if (!codes.tokenCode.empty()) {
      std::vector<int32_t> sub;
      for (size_t i = 0; i < keep.size(); ++i)
        if (keep[i]) sub.push_back(codes.tokenCode[i]);
      codes.tokenCode = std::move(sub);
    }
    if (reference) *reference = geometry::subMesh(*reference, keep);
    topo = geometry::subMesh(topo, keep);
  }
  const auto t0 = Clock::now();
  // a format-2 model's basis is read where the topology's points lie on the canonical surface
  const std::vector<SurfacePoint> at = m.config().linearCodeSize > 0
                                           ? canonicalLocations(m, topo.vertices, &topo.faces, o.topology + ": vertex")
                                           : std::vector<SurfacePoint>{};
  auto decodeWith = [&](const DecoderCodes<float>& c) {
    if (contextPoints.rows() > 0) {  // against the context mesh's vertices (MODEL-SPEC "Decoding against a context")
      Mat<float> off = decode(m.params, c, topo.vertices, decoderContext(m.params, c, contextPoints, opt), opt);
      if (!at.empty()) off += linearPart(m, c, at);
      return off;
    }
    if (o.contextSize <= 0) return decodeOffsets(m, c, topo.vertices, opt, nullptr, &at);
    Mat<float> off = decodeInGroups(m.params, c, topo.vertices, o.contextSize, uint64_t(o.contextSeed), opt);
    if (!at.empty()) off += linearPart(m, c, at);
    return off;
  };
  Mat<float> off = decodeWith(codes);
  if (o.holdStatic) {  // the change from the codes' own expression, held to the expression support
    DecoderCodes<float> own = asGiven;
    own.tokenCode = codes.tokenCode;  // the same points (after --mask) select the same table rows
    off = holdStatic(decodeWith(own), off, w);
    std::fprintf(stderr,
                 "decode: --hold-static: %ld of %ld points move less than %.4g %s in the training scans: their "
                 "change is scaled down, to nothing where no expression moved them\n",
                 long((w.array() < 1.0f).count()), long(w.size()), threshold, m.config().units.c_str());
  }
  const double secs = secondsSince(t0);
  if (!off.allFinite()) throw ValueError(o.model + ": the decoder produced non-finite offsets");
  io::Mesh out = topo;
  out.vertices = topo.vertices + off;
  io::writeMesh(o.out, out);
  std::fprintf(stderr, "decode: %ld points -> %s (%.2f s, %.0f points/s)\n", long(topo.vertices.rows()), o.out.c_str(),
               secs, double(topo.vertices.rows()) / std::max(secs, 1e-9));
  if (reference) {
    const Eigen::VectorXf e = (out.vertices - reference->vertices).rowwise().norm();
    std::printf("reconstruction error vs %s: mean %.4f %s, max %.4f %s over %ld vertices\n", o.reference.c_str(),
                double(e.mean()), m.config().units.c_str(), double(e.maxCoeff()), m.config().units.c_str(),
                long(e.size()));
  }
}

void runMapTopology(const MapTopologyOptions& o) {
  const io::Model m = io::loadModel(o.model);
  io::Mesh mesh = readMesh(o.mesh);
  if (mesh.vertices.rows() == 0) throw FormatError(o.mesh + ": the mesh has no vertices");
  const double limit = o.maxDistance >= 0 ? o.maxDistance : geometry::kProjectionLimit * m.config().positionScale;
  const auto t0 = Clock::now();
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, m.canonical.vertices, m.canonical.faces);
  const geometry::SurfaceProjection p = geometry::projectOntoSurface(scene, mesh.vertices);
  if (p.missed >= 0)
    throw ValueError(o.mesh + ": vertex " + std::to_string(p.missed) + " found no canonical triangle");
  const double mean = p.mean, worst = p.max;
  const std::string& u = m.config().units;
  if (worst > limit) {
    char buf[256];
    std::snprintf(buf, sizeof buf,
                  ": vertex %ld is %.4g %s from the canonical surface (mean %.4g %s; limit %.4g %s): is the mesh "
                  "aligned with the canonical? (--max-distance raises the limit)",
                  long(p.farthest), worst, u.c_str(), mean, u.c_str(), limit, u.c_str());
    throw ValueError(o.mesh + buf);
  }
  mesh.vertices = p.positions(mesh.vertices);
  io::writeMesh(o.out, mesh);
  std::printf("map-topology: %ld vertices onto the canonical surface: mean distance %.4g %s, max %.4g %s (%.2f s)\n",
              long(p.hits.size()), mean, u.c_str(), worst, u.c_str(), secondsSince(t0));
}

}  // namespace st::pipeline
