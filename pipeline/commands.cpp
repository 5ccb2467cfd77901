#include "pipeline/commands.h"

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <vector>

#include "io/atomic_file.h"
#include "io/code_json.h"
#include "io/embree/scene.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "model/errors.h"
#include "model/init.h"
#include "model/network.h"
#include "pipeline/model_input.h"

namespace st::pipeline {

const char* version() { return ST_VERSION; }

namespace {

using Clock = std::chrono::steady_clock;
double secondsSince(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

using io::readMesh;

/// Vertex indices, one per line; '#' comments and blank lines allowed.
std::vector<Index> readMask(const std::string& path, Index count) {
  std::istringstream in(io::readWholeFile(path));
  std::vector<Index> ids;
  std::vector<char> seen(size_t(count), 0);
  std::string line;
  int lineNo = 0;
  while (std::getline(in, line)) {
    ++lineNo;
    const auto hash = line.find('#');
    if (hash != std::string::npos) line.resize(hash);
    std::istringstream ls(line);
    long long v;
    if (!(ls >> v)) {
      std::string rest;
      ls.clear();
      if (ls >> rest) throw FormatError(path + ":" + std::to_string(lineNo) + ": not a vertex index: '" + rest + "'");
      continue;
    }
    std::string extra;
    if (ls >> extra) throw FormatError(path + ":" + std::to_string(lineNo) + ": one index per line expected");
    if (v < 0 || v >= count)
      throw FormatError(path + ":" + std::to_string(lineNo) + ": vertex index " + std::to_string(v) + " outside [0, " +
                        std::to_string(count) + ")");
    if (seen[size_t(v)])
      throw FormatError(path + ":" + std::to_string(lineNo) + ": duplicate vertex index " + std::to_string(v));
    seen[size_t(v)] = 1;
    ids.push_back(Index(v));
  }
  if (ids.empty()) throw FormatError(path + ": the mask selects no vertex");
  return ids;
}

ChunkOptions chunkOptions(long chunk, double budgetMiB = 512) {
  if (chunk < 1) throw ValueError("--chunk must be at least 1");
  if (!(budgetMiB >= 0)) throw ValueError("--memory-budget must be non-negative");
  ChunkOptions c;
  c.chunk = chunk;
  c.memoryBudget = size_t(budgetMiB * 1024 * 1024);
  return c;
}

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
  const io::Mesh mesh = readMesh(o.mesh);
  const Index V = m.canonical.vertices.rows();
  if (mesh.vertices.rows() != V)
    throw ShapeError(o.mesh + ": " + std::to_string(mesh.vertices.rows()) + " vertices, the model's canonical has " +
                     std::to_string(V) + " (map other topologies onto the canonical first)");
  std::vector<char> keep(size_t(V), 1);
  if (!o.mask.empty()) {
    std::fill(keep.begin(), keep.end(), 0);
    for (Index i : readMask(o.mask, V)) keep[size_t(i)] = 1;
  }
  const PointSet in = encoderInput(m, mesh.vertices, o.mask.empty() ? nullptr : &keep, o.mask.empty() ? o.mesh : o.mask);
  const Mat<float>& p = in.positions;
  const Mat<float>& d = in.offsets;
  const auto t0 = Clock::now();
  const RowVec<float> z = encode(m.params, p, d, chunkOptions(o.chunk));
  if (!z.allFinite()) throw ValueError(o.model + ": the encoder produced a non-finite code");
  io::writeCode(o.out, std::vector<float>(z.data(), z.data() + z.size()));
  std::fprintf(stderr, "encode: %ld points -> %s (%.2f s)\n", long(p.rows()), o.out.c_str(), secondsSince(t0));
}

void runDecode(const DecodeOptions& o) {
  const io::Model m = io::loadModel(o.model);
  if (!o.blendweights.empty())
    throw ValueError(o.model + ": --blendweights needs a disentangled model (identity_code_size > 0); this one is not");
  const std::vector<float> code = io::readCode(o.code, m.config().codeSize);
  io::Mesh topo = readMesh(o.topology);
  const ChunkOptions opt = chunkOptions(o.chunk, o.memoryBudgetMiB);
  std::optional<io::Mesh> reference;
  if (!o.reference.empty()) {
    reference = readMesh(o.reference);
    if (reference->vertices.rows() != topo.vertices.rows())
      throw ShapeError(o.reference + ": " + std::to_string(reference->vertices.rows()) +
                       " vertices, the topology has " + std::to_string(topo.vertices.rows()));
  }
  const auto t0 = Clock::now();
  const Mat<float> off =
      decode(m.params, DecoderCodes<float>::global(Eigen::Map<const RowVec<float>>(code.data(), Index(code.size()))),
             topo.vertices, opt);
  const double secs = secondsSince(t0);
  if (!off.allFinite()) throw ValueError(o.model + ": the decoder produced non-finite offsets");
  io::Mesh out;
  out.vertices = topo.vertices + off;
  out.faces = topo.faces;
  out.uv = topo.uv;
  out.texcoords = topo.texcoords;
  out.faceTexcoords = topo.faceTexcoords;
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
  const double limit = o.maxDistance >= 0 ? o.maxDistance : 0.1 * m.config().positionScale;
  const auto t0 = Clock::now();
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, m.canonical.vertices, m.canonical.faces);
  const std::vector<io::embree::ClosestPoint> hits = scene.closest(mesh.vertices);
  double sum = 0, worst = -1;
  Index worstVertex = 0;
  for (size_t i = 0; i < hits.size(); ++i) {
    if (hits[i].face < 0) throw ValueError(o.mesh + ": vertex " + std::to_string(i) + " found no canonical triangle");
    sum += hits[i].distance;
    if (hits[i].distance > worst) {
      worst = hits[i].distance;
      worstVertex = Index(i);
    }
  }
  const double mean = sum / double(hits.size());
  const std::string& u = m.config().units;
  if (worst > limit) {
    char buf[256];
    std::snprintf(buf, sizeof buf,
                  ": vertex %ld is %.4g %s from the canonical surface (mean %.4g %s; limit %.4g %s): is the mesh "
                  "aligned with the canonical? (--max-distance raises the limit)",
                  long(worstVertex), worst, u.c_str(), mean, u.c_str(), limit, u.c_str());
    throw ValueError(o.mesh + buf);
  }
  for (size_t i = 0; i < hits.size(); ++i)
    mesh.vertices.row(Index(i)) << hits[i].point[0], hits[i].point[1], hits[i].point[2];
  io::writeMesh(o.out, mesh);
  std::printf("map-topology: %ld vertices onto the canonical surface: mean distance %.4g %s, max %.4g %s (%.2f s)\n",
              long(hits.size()), mean, u.c_str(), worst, u.c_str(), secondsSince(t0));
}

}  // namespace st::pipeline
