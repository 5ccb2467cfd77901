#include "pipeline/apps/applications.h"

#include <tbb/global_control.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <mutex>
#include <nlohmann/json.hpp>
#include <numeric>
#include <sstream>

#include "geometry/surface_samples.h"
#include "io/atomic_file.h"
#include "io/embree/scene.h"
#include "model/adamw.h"
#include "model/errors.h"
#include "model/init.h"
#include "pipeline/apps/model_codes.h"
#include "pipeline/train/step_graph.h"

namespace st::pipeline {

namespace {

using Clock = std::chrono::steady_clock;
double secondsSince(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

PointSet markerInput(const io::Mesh& canonical, const Mat<float>& offsets, const io::EncoderSamples& s) {
  const Index S = Index(s.face.size());
  PointSet out;
  out.positions.resize(S, 3);
  out.offsets.resize(S, 3);
  for (Index r = 0; r < S; ++r) {
    const auto f = canonical.faces.row(s.face[size_t(r)]);
    const auto b = s.barycentric.row(r);
    out.at.push_back({{Index(f[0]), Index(f[1]), Index(f[2])}, {b[0], b[1], b[2]}});
    for (int c = 0; c < 3; ++c) {
      out.positions(r, c) = b[0] * canonical.vertices(f[0], c) + b[1] * canonical.vertices(f[1], c) +
                            b[2] * canonical.vertices(f[2], c);
      out.offsets(r, c) = b[0] * offsets(f[0], c) + b[1] * offsets(f[1], c) + b[2] * offsets(f[2], c);
    }
  }
  return out;
}

}  // namespace

// ---------------------------------------------------------------- encoder input

io::EncoderSamples markerLayout(const io::Mesh& canonical, long count, uint64_t seed, const std::vector<char>& keep) {
  if (count < 1) throw ValueError("markers: the count must be at least 1");
  const Index V = canonical.vertices.rows();
  if (!keep.empty() && Index(keep.size()) != V) throw ShapeError("markers: the mask does not match the vertex count");
  std::vector<int32_t> faceOf;
  for (Index f = 0; f < canonical.faces.rows(); ++f) {
    const auto t = canonical.faces.row(f);
    if (keep.empty() || (keep[size_t(t[0])] && keep[size_t(t[1])] && keep[size_t(t[2])])) faceOf.push_back(int32_t(f));
  }
  if (faceOf.empty()) throw ValueError("markers: the mask holds no whole triangle to place markers on");
  io::Faces sub(Index(faceOf.size()), 3);
  for (size_t i = 0; i < faceOf.size(); ++i) sub.row(Index(i)) = canonical.faces.row(faceOf[i]);
  const geometry::SurfaceSamples s = geometry::poissonDiskSamples(canonical.vertices, sub, Index(count), seed);
  io::EncoderSamples out;
  out.barycentric = s.barycentric;
  out.face.resize(s.face.size());
  for (size_t i = 0; i < s.face.size(); ++i) out.face[i] = faceOf[size_t(s.face[i])];
  return out;
}

std::vector<Index> randomRows(Index N, long count, uint64_t seed) {
  std::vector<Index> order(static_cast<size_t>(N));
  std::iota(order.begin(), order.end(), Index(0));
  if (count <= 0 || count >= N) return order;
  Rng rng(mixSeed(seed, 0x5eed));
  partialShuffle(order, size_t(count), rng);
  order.resize(size_t(count));
  std::sort(order.begin(), order.end());
  return order;
}

PointSet randomSubset(const PointSet& points, long count, uint64_t seed) {
  const Index N = points.positions.rows();
  if (count <= 0 || count >= N) return points;
  const std::vector<Index> order = randomRows(N, count, seed);
  PointSet out;
  out.positions.resize(Index(count), 3);
  out.offsets.resize(Index(count), 3);
  for (Index r = 0; r < Index(count); ++r) {
    out.positions.row(r) = points.positions.row(order[size_t(r)]);
    out.offsets.row(r) = points.offsets.row(order[size_t(r)]);
    if (!points.at.empty()) out.at.push_back(points.at[size_t(order[size_t(r)])]);
  }
  return out;
}

EncoderSelection encoderSelection(const std::string& mask, const std::string& landmarks, long markers,
                                  long markerSeed, long points, long pointsSeed, Index vertices) {
  if (markers < 0 || points < 0) throw ParameterError("{markers} and {points} must be non-negative");
  if (markerSeed < 0 || pointsSeed < 0) throw ValueError("seeds must be non-negative");
  EncoderSelection sel;
  if (!mask.empty()) sel.keep = readVertexMask(mask, vertices);
  if (!landmarks.empty()) sel.vertices = readVertexList(landmarks, vertices);
  sel.markers = markers;
  sel.markerSeed = uint64_t(markerSeed);
  sel.subset = points;
  sel.subsetSeed = uint64_t(pointsSeed);
  return sel;
}

PointSet selectEncoderInput(const io::Model& m, const Mat<float>& vertices, const EncoderSelection& sel,
                            const std::string& what) {
  const Index V = m.canonical.vertices.rows();
  if (vertices.rows() != V)
    throw ShapeError(what + ": " + std::to_string(vertices.rows()) + " vertices, the model's canonical has " +
                     std::to_string(V) + " (map other topologies onto the canonical and pass --topology)");
  if (!sel.keep.empty() && Index(sel.keep.size()) != V) throw ShapeError(what + ": the mask does not match the mesh");
  if (!sel.vertices.empty() && (!sel.keep.empty() || sel.markers > 0))
    throw ValueError(what + ": sparse vertices exclude a mask and markers (give one of them)");
  if (sel.subset < 0) throw ValueError(what + ": the point count must be positive");
  const Mat<float> offsets = vertices - m.canonical.vertices;
  PointSet in;
  if (!sel.vertices.empty()) {
    const Index n = Index(sel.vertices.size());
    in.positions.resize(n, 3);
    in.offsets.resize(n, 3);
    for (Index r = 0; r < n; ++r) {
      const Index v = sel.vertices[size_t(r)];
      if (v < 0 || v >= V) throw ShapeError(what + ": vertex index " + std::to_string(v) + " out of range");
      in.positions.row(r) = m.canonical.vertices.row(v);
      in.offsets.row(r) = offsets.row(v);
      in.at.push_back(SurfacePoint::atVertex(v));
    }
  } else if (sel.markers > 0) {
    in = markerInput(m.canonical, offsets, markerLayout(m.canonical, sel.markers, sel.markerSeed, sel.keep));
  } else {
    in = encoderInputFromOffsets(m, offsets, sel.keep.empty() ? nullptr : &sel.keep, what);
  }
  return randomSubset(in, sel.subset, sel.subsetSeed);
}

PointSet topologyEncoderInput(const Mat<float>& canonicalPositions, const Mat<float>& vertices,
                              const std::vector<char>& keep, const std::string& what) {
  const Index V = canonicalPositions.rows();
  if (vertices.rows() != V)
    throw ShapeError(what + ": " + std::to_string(vertices.rows()) + " vertices, the topology has " +
                     std::to_string(V));
  if (!keep.empty() && Index(keep.size()) != V) throw ShapeError(what + ": the mask does not match the topology");
  Index n = 0;
  for (Index i = 0; i < V; ++i) n += keep.empty() || keep[size_t(i)] ? 1 : 0;
  if (n == 0) throw ValueError(what + ": the mask selects no vertex");
  PointSet out;
  out.positions.resize(n, 3);
  out.offsets.resize(n, 3);
  for (Index i = 0, r = 0; i < V; ++i)
    if (keep.empty() || keep[size_t(i)]) {
      out.positions.row(r) = canonicalPositions.row(i);
      out.offsets.row(r++) = vertices.row(i) - canonicalPositions.row(i);
    }
  return out;
}

// ---------------------------------------------------------------- masks and regions

std::vector<Index> readVertexList(const std::string& path, Index count) {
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
  if (ids.empty()) throw FormatError(path + ": the list selects no vertex");
  return ids;
}

std::vector<char> readVertexMask(const std::string& path, Index count) {
  std::vector<char> keep(size_t(count), 0);
  for (Index i : readVertexList(path, count)) keep[size_t(i)] = 1;
  return keep;
}

Regions readRegions(const std::string& path, Index count) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(io::readWholeFile(path));
  } catch (const nlohmann::json::exception& e) {
    throw FormatError(path + ": not valid JSON (" + std::string(e.what()) + ")");
  }
  if (!j.is_object() || !j.contains("regions") || !j["regions"].is_object() || j["regions"].empty())
    throw FormatError(path + ": expected {\"regions\": {\"name\": [vertex indices], ...}}");
  Regions r;
  r.ofVertex.assign(size_t(count), -1);
  for (auto it = j["regions"].begin(); it != j["regions"].end(); ++it) {
    const std::string name = it.key();
    if (name == "rest") throw FormatError(path + ": the region name 'rest' is reserved for the unlisted vertices");
    if (!it.value().is_array() || it.value().empty())
      throw FormatError(path + ": region '" + name + "' is not a non-empty array of vertex indices");
    const int32_t id = int32_t(r.names.size());
    r.names.push_back(name);
    for (const auto& v : it.value()) {
      if (!v.is_number_integer()) throw FormatError(path + ": region '" + name + "' holds a non-integer");
      const long long i = v.get<long long>();
      if (i < 0 || i >= count)
        throw FormatError(path + ": region '" + name + "' holds vertex " + std::to_string(i) + " outside [0, " +
                          std::to_string(count) + ")");
      if (r.ofVertex[size_t(i)] >= 0)
        throw FormatError(path + ": vertex " + std::to_string(i) + " is in regions '" +
                          r.names[size_t(r.ofVertex[size_t(i)])] + "' and '" + name + "'");
      r.ofVertex[size_t(i)] = id;
    }
  }
  const int32_t rest = int32_t(r.names.size());
  bool any = false;
  for (int32_t& v : r.ofVertex)
    if (v < 0) {
      v = rest;
      any = true;
    }
  if (any) r.names.push_back("rest");
  return r;
}

// ---------------------------------------------------------------- fitting

namespace {

/// Adam on code tables: one fit stage.
FitStage fitStage(const std::string& name, const Parameters<float>& params, DecoderCodes<float>& codes,
                  const Mat<float>& positions, const std::vector<const Mat<float>*>& targets,
                  const std::vector<RowVec<float>>& tails, const FitOptions& o, double rate, Workspace<float>& ws,
                  Clock::time_point start, const RowVec<float>* anchor = nullptr) {
  const double scale = params.config().offsetScale;
  FitStage st;
  st.name = name;
  const auto t0 = Clock::now();
  std::vector<Mat<float>> grad;
  std::vector<Adam<float>> adam;
  for (const Mat<float>& t : codes.tables) adam.emplace_back(size_t(t.size()));
  std::vector<Mat<float>> best = codes.tables;
  double bestLoss = INFINITY;
  std::vector<double> losses;
  st.stopReason = "iterations";
  bool stopping = false;
  for (long it = 0; it <= o.iterations; ++it) {
    const bool last = it == o.iterations || stopping;
    for (Mat<float>& g : grad) g.setZero();
    // the mean over the targets of their mean distance; with tails, target s decodes the codes with tail s
    double distance = 0;
    const float share = 1.0f / float(targets.size());
    for (size_t s = 0; s < targets.size(); ++s) {
      DecoderCodes<float> withTail;
      if (!tails.empty()) {
        withTail = codes;
        for (Mat<float>& t : withTail.tables) t.rightCols(tails[s].size()).rowwise() = tails[s];
      }
      const DecoderCodes<float>& c = tails.empty() ? codes : withTail;
      if (!o.linear) {
        distance += double(share) * decoderLossAndGradient<float>(params, c, positions, *targets[s], nullptr,
                                                                 last ? nullptr : &grad, share, o.chunk, &ws,
                                                                 DecoderLoss::MeanDistance);
        continue;
      }
      // format 2: the network fits what the codes' linear part leaves; that part's gradient is B^T dLoss/d(offsets)
      const Index L = o.linear->size();
      const Mat<float> target = *targets[s] - linearOffsets(*o.linear, o.linearAt,
                                                            Mat<float>(c.tables[0].leftCols(L)), c.tokenCode);
      Mat<float> dOffsets;
      distance += double(share) * decoderLossAndGradient<float>(params, c, positions, target, nullptr,
                                                               last ? nullptr : &grad, share, o.chunk, &ws,
                                                               DecoderLoss::MeanDistance, last ? nullptr : &dOffsets);
      if (last) continue;
      Mat<float> dLinear = Mat<float>::Zero(c.tables[0].rows(), L);
      linearOffsetsBackward(*o.linear, o.linearAt, dOffsets, c.tokenCode, dLinear);
      grad[0].leftCols(L) += dLinear;
    }
    double loss = distance;
    if (anchor && o.localPrior > 0) {  // localPrior / K sum_k |c_k - anchor|^2, over all tables' rows
      Index K = 0;
      for (const Mat<float>& t : codes.tables) K += t.rows();
      const double w = o.localPrior / double(K);
      double prior = 0;
      for (size_t k = 0; k < codes.tables.size(); ++k) {
        const Mat<double> d = codes.tables[k].cast<double>().rowwise() - anchor->cast<double>();
        prior += w * d.squaredNorm();
        if (!last) grad[k] += (2 * w * d).cast<float>();
      }
      st.prior.push_back(prior);
      loss += prior;
    }
    if (!std::isfinite(loss)) throw ParameterError("fit: the loss became non-finite (lower {learningRate})");
    losses.push_back(loss);
    st.error.push_back(scale * distance);
    if (loss < bestLoss) {
      bestLoss = loss;
      best = codes.tables;
    }
    if (o.progress) o.progress(name, it, st.error.back());
    if (last) break;
    st.iterations = it + 1;
    if (o.fixedTail > 0)
      for (Mat<float>& g : grad) g.rightCols(o.fixedTail).setZero();
    for (size_t k = 0; k < codes.tables.size(); ++k) adam[k].step(codes.tables[k].data(), grad[k].data(), rate);
    // an early stop evaluates the updated codes once more (the loop's next pass), then ends
    if (o.tolerance > 0 && it >= 20 && losses[size_t(it - 20)] - loss < o.tolerance * losses[size_t(it - 20)])
      st.stopReason = "tolerance";
    else if (o.timeLimit > 0 && secondsSince(start) >= o.timeLimit)
      st.stopReason = "time limit";
    stopping = st.stopReason != "iterations";
  }
  codes.tables = std::move(best);
  st.seconds = secondsSince(t0);
  return st;
}

}  // namespace

namespace {

FitResult fitTargets(const Parameters<float>& params, const RowVec<float>& initial, const Mat<float>& positions,
                     const std::vector<const Mat<float>*>& targets, const std::vector<RowVec<float>>& tails,
                     const FitOptions& o, const std::vector<int32_t>* pointRegion, bool perPoint) {
  const Index N = positions.rows(), C = params.config().codeSize;
  if (initial.size() != C)
    throw ShapeError("fit: the initial code has " + std::to_string(initial.size()) + " values, the model expects " +
                     std::to_string(C));
  if (targets.empty()) throw ValueError("fit: no target");
  for (const Mat<float>* t : targets) {
    if (positions.cols() != 3 || t->rows() != N || t->cols() != 3 || N < 1)
      throw ShapeError("fit: positions and target offsets must both be N x 3 with N >= 1");
    if (!t->allFinite()) throw ValueError("fit: the target holds NaN or Inf");
  }
  o.check();
  if (o.fixedTail < 0 || o.fixedTail >= C)
    throw ShapeError("fit: " + std::to_string(o.fixedTail) + " fixed code entries of " + std::to_string(C));
  if (pointRegion && perPoint) throw ValueError("fit: per-region and per-vertex codes exclude each other");
  if (o.linear && (o.linear->size() > C || Index(o.linearAt.size()) != N))
    throw ShapeError("fit: the linear basis needs " + std::to_string(N) + " point locations and at most " +
                     std::to_string(C) + " modes");
  if (pointRegion && Index(pointRegion->size()) != N)
    throw ShapeError("fit: " + std::to_string(pointRegion->size()) + " region labels for " + std::to_string(N) +
                     " points");
  const auto start = Clock::now();
  Workspace<float> ws;
  FitResult r;
  r.codes = DecoderCodes<float>::global(initial);
  // the global code from a fixed random subset (its own decoding context), or from every point
  Mat<float> subPositions;
  std::vector<Mat<float>> subTargets;
  std::vector<const Mat<float>*> globalTargets = targets;
  FitOptions go = o;
  if (o.points > 0 && o.points < N) {
    const std::vector<Index> rows = randomRows(N, o.points, o.pointsSeed);
    const Index M = Index(rows.size());
    subPositions.resize(M, 3);
    subTargets.assign(targets.size(), Mat<float>(M, 3));
    go.linearAt.clear();
    for (Index k = 0; k < M; ++k) {
      const Index i = rows[size_t(k)];
      subPositions.row(k) = positions.row(i);
      for (size_t t = 0; t < targets.size(); ++t) subTargets[t].row(k) = targets[t]->row(i);
      if (o.linear) go.linearAt.push_back(o.linearAt[size_t(i)]);
    }
    for (size_t t = 0; t < targets.size(); ++t) globalTargets[t] = &subTargets[t];
  }
  const Mat<float>& globalPositions = subTargets.empty() ? positions : subPositions;
  r.stages.push_back(
      fitStage("global", params, r.codes, globalPositions, globalTargets, tails, go, o.learningRate, ws, start));
  if (pointRegion || perPoint) {
    const RowVec<float> global = r.codes.tables[0];
    Index K = 0;
    r.codes.tokenCode.resize(size_t(N));
    for (Index i = 0; i < N; ++i) {
      const int32_t k = perPoint ? int32_t(i) : (*pointRegion)[size_t(i)];
      if (k < 0) throw ShapeError("fit: negative region label");
      r.codes.tokenCode[size_t(i)] = k;
      K = std::max<Index>(K, Index(k) + 1);
    }
    r.codes.tables[0] = global.replicate(K, 1);
    r.stages.push_back(
        fitStage(perPoint ? "per-vertex" : "regions", params, r.codes, positions, targets, tails, o,
                 o.localLearningRate, ws, start, &global));
  }
  r.seconds = secondsSince(start);
  return r;
}

}  // namespace

void FitSettings::check() const {
  if (iterations < 0) throw ParameterError("fit: {iterations} must be non-negative");
  if (points < 0) throw ParameterError("fit: {points} must be non-negative");
  if (!(learningRate > 0) || !(localLearningRate > 0))
    throw ParameterError("fit: {learningRate} and {localLearningRate} must be positive");
  if (!(tolerance >= 0)) throw ParameterError("fit: {tolerance} must be non-negative");
  if (!(localPrior >= 0) || !std::isfinite(localPrior))
    throw ParameterError("fit: {localPrior} must be non-negative and finite");
  if (!(timeLimit >= 0)) throw ParameterError("fit: {timeLimit} must be non-negative");
}

FitResult fitCodes(const Parameters<float>& params, const RowVec<float>& initial, const Mat<float>& positions,
                   const Mat<float>& targetOffsets, const FitOptions& o, const std::vector<int32_t>* pointRegion,
                   bool perPoint) {
  return fitTargets(params, initial, positions, {&targetOffsets}, {}, o, pointRegion, perPoint);
}

FitResult fitCodesJointly(const Parameters<float>& params, const RowVec<float>& initial, const Mat<float>& positions,
                          const std::vector<Mat<float>>& targetOffsets, const std::vector<RowVec<float>>& tails,
                          const FitOptions& o, const std::vector<int32_t>* pointRegion, bool perPoint) {
  if (targetOffsets.empty() || tails.size() != targetOffsets.size())
    throw ShapeError("fit: " + std::to_string(targetOffsets.size()) + " targets and " + std::to_string(tails.size()) +
                     " expression parts; a joint fit needs one each, at least one");
  for (const RowVec<float>& t : tails)
    if (t.size() != o.fixedTail || o.fixedTail < 1)
      throw ShapeError("fit: an expression part of " + std::to_string(t.size()) + " values for " +
                       std::to_string(o.fixedTail) + " fixed code entries");
  std::vector<const Mat<float>*> targets;
  for (const Mat<float>& t : targetOffsets) targets.push_back(&t);
  RowVec<float> start = initial;
  if (start.size() >= o.fixedTail) start.tail(o.fixedTail) = tails[0];
  return fitTargets(params, start, positions, targets, tails, o, pointRegion, perPoint);
}

// ---------------------------------------------------------------- code arithmetic

std::vector<RowVec<float>> interpolateCodes(const RowVec<float>& a, const RowVec<float>& b, long count) {
  if (count < 2) throw ParameterError("interpolate: {steps} must be at least 2 (the two ends)");
  if (a.size() != b.size()) throw ShapeError("interpolate: the two codes differ in size");
  std::vector<RowVec<float>> out;
  for (long k = 0; k < count; ++k) {
    const double t = double(k) / double(count - 1);
    out.push_back(k == 0 ? a : k == count - 1 ? b : RowVec<float>((a.cast<double>() * (1 - t) + b.cast<double>() * t).cast<float>()));
  }
  return out;
}

io::CodeDistribution fitCodeDistribution(const Mat<double>& codes) {
  if (codes.rows() < 2) throw ValueError("code distribution: at least 2 codes are needed");
  if (!codes.allFinite()) throw ValueError("code distribution: a code holds NaN or Inf");
  io::CodeDistribution d;
  d.count = long(codes.rows());
  d.mean = codes.colwise().mean();
  const Mat<double> centred = codes.rowwise() - d.mean;
  d.covariance = (centred.transpose() * centred) / double(codes.rows() - 1);
  d.covariance = 0.5 * (d.covariance + d.covariance.transpose()).eval();
  return d;
}

std::vector<RowVec<float>> sampleCodes(const io::CodeDistribution& d, long count, uint64_t seed, double scale) {
  if (count < 1) throw ParameterError("sample: {count} must be at least 1");
  if (!(scale >= 0)) throw ParameterError("sample: {scale} must be non-negative");
  // A square root of the covariance that tolerates rank deficiency: U sqrt(max(l, 0)).
  Eigen::SelfAdjointEigenSolver<Mat<double>> eig(d.covariance);
  if (eig.info() != Eigen::Success) throw ValueError("sample: the code covariance could not be factorised");
  const Mat<double> root = eig.eigenvectors() * eig.eigenvalues().cwiseMax(0.0).cwiseSqrt().asDiagonal();
  Rng rng(mixSeed(seed, 0x5a3b1e));
  std::vector<RowVec<float>> out;
  const Index C = d.mean.size();
  for (long k = 0; k < count; ++k) {
    Eigen::VectorXd n(C);
    for (Index i = 0; i < C; ++i) n[i] = rng.normal();
    out.push_back((d.mean + scale * (root * n).transpose()).cast<float>());
  }
  return out;
}

// ---------------------------------------------------------------- decoding

Mat<float> decodeInGroups(const Parameters<float>& params, const DecoderCodes<float>& codes,
                          const Mat<float>& positions, long groupSize, uint64_t seed, const ChunkOptions& options) {
  const Index N = positions.rows();
  if (groupSize < 1) throw ValueError("decode: the context size must be at least 1");
  codes.validate(params.config(), N);
  if (groupSize >= N) return decode(params, codes, positions, options);
  const Index groups = (N + groupSize - 1) / groupSize;
  std::vector<Index> order(static_cast<size_t>(N));
  std::iota(order.begin(), order.end(), Index(0));
  Rng rng(mixSeed(seed, 0xc0de7e57));
  shuffle(order, rng);
  Mat<float> out(N, 3);
  Workspace<float> ws;
  for (Index g = 0; g < groups; ++g) {
    const Index b = g * N / groups, e = (g + 1) * N / groups;  // near-equal groups
    Mat<float> pos(e - b, 3);
    DecoderCodes<float> sub;
    sub.tables = codes.tables;
    if (!codes.tokenCode.empty()) sub.tokenCode.resize(size_t(e - b));
    for (Index i = b; i < e; ++i) {
      pos.row(i - b) = positions.row(order[size_t(i)]);
      if (!codes.tokenCode.empty()) sub.tokenCode[size_t(i - b)] = codes.tokenCode[size_t(order[size_t(i)])];
    }
    const Mat<float> off = decode(params, sub, pos, options, &ws);
    for (Index i = b; i < e; ++i) out.row(order[size_t(i)]) = off.row(i - b);
  }
  return out;
}


void checkOutputName(const std::string& name, const std::string& what) {
  if (name.empty() || name == "." || name == ".." || name.find_first_of(std::string("/\\\0", 3)) != std::string::npos)
    throw ValueError(what + ": the code name '" + name + "' cannot be a file name (no '/', '\\', '.' or '..')");
}

void decodeBatch(const Parameters<float>& params, const std::vector<DecoderCodes<float>>& codes,
                 const io::Mesh& topology, const std::function<void(size_t, const io::Mesh&)>& write,
                 const BatchOptions& o) {
  for (const DecoderCodes<float>& c : codes) c.validate(params.config(), topology.vertices.rows());
  if (o.linear && (Index(o.linearAt.size()) != topology.vertices.rows() || o.linear->size() > params.config().codeSize))
    throw ShapeError("decode-batch: the linear basis needs a location for each of the topology's " +
                     std::to_string(topology.vertices.rows()) + " vertices");
  const size_t threads =
      std::max<size_t>(1, tbb::global_control::active_value(tbb::global_control::max_allowed_parallelism));
  StepGraphOptions g;
  g.assemblers = threads;
  g.inFlight = o.inFlight > 0 ? size_t(o.inFlight) : 2 * threads;
  // Workspaces for the concurrent decodes: taken from and returned to a pool
  // (a thread may start a second decode while it waits inside the first).
  std::mutex poolMutex;
  std::vector<std::unique_ptr<Workspace<float>>> pool;
  struct Decoded {
    size_t index = 0;
    io::Mesh mesh;
  };
  size_t next = 0, done = 0;
  runStepGraph<size_t, Decoded, size_t>(
      g,
      [&](size_t& i) {
        if (next >= codes.size()) return false;
        i = next++;
        return true;
      },
      [&](const size_t& i) {
        std::unique_ptr<Workspace<float>> ws;
        {
          std::lock_guard<std::mutex> lock(poolMutex);
          if (!pool.empty()) {
            ws = std::move(pool.back());
            pool.pop_back();
          }
        }
        if (!ws) ws = std::make_unique<Workspace<float>>();
        Decoded d;
        d.index = i;
        Mat<float> off = decode(params, codes[i], topology.vertices, o.chunk, ws.get());
        if (o.linear)
          off += linearOffsets(*o.linear, o.linearAt,
                               Mat<float>(codes[i].tables[0].leftCols(o.linear->size())), codes[i].tokenCode);
        {
          std::lock_guard<std::mutex> lock(poolMutex);
          pool.push_back(std::move(ws));
        }
        if (!off.allFinite()) throw ValueError("decode-batch: code " + std::to_string(i) + " decodes to NaN or Inf");
        d.mesh.vertices = topology.vertices + off;
        d.mesh.faces = topology.faces;
        d.mesh.uv = topology.uv;
        d.mesh.texcoords = topology.texcoords;
        d.mesh.faceTexcoords = topology.faceTexcoords;
        return d;
      },
      [&](Decoded&& d) {
        write(d.index, d.mesh);
        return ++done;
      },
      {[&](const size_t& n) {
        if (o.progress) o.progress(n, codes.size());
      }});
}

// ---------------------------------------------------------------- expression support

std::vector<float> expressionSupport(const std::vector<size_t>& groupSizes,
                                     const std::function<Mat<float>(size_t, size_t)>& scan, Index vertices,
                                     const std::string& what) {
  std::vector<float> support(size_t(vertices), 0.0f);
  bool any = false;
  Mat<float> lo, hi;
  for (size_t g = 0; g < groupSizes.size(); ++g) {
    if (groupSizes[g] < 2) continue;
    any = true;
    for (size_t k = 0; k < groupSizes[g]; ++k) {
      const Mat<float> x = scan(g, k);
      if (x.rows() != vertices || x.cols() != 3)
        throw ShapeError(what + ": a scan of " + std::to_string(x.rows()) + " vertices, expected " +
                         std::to_string(vertices));
      if (!x.allFinite()) throw ValueError(what + ": a scan holds NaN or infinite values");
      if (k == 0) {
        lo = x;
        hi = x;
      } else {
        lo = lo.cwiseMin(x);
        hi = hi.cwiseMax(x);
      }
    }
    const Eigen::VectorXf extent = (hi - lo).rowwise().norm();
    for (Index v = 0; v < vertices; ++v) support[size_t(v)] = std::max(support[size_t(v)], extent[v]);
  }
  if (!any) support.clear();
  return support;
}

double defaultStaticThreshold(const io::Model& model) { return 1e-3 * model.config().positionScale; }

Eigen::VectorXf holdWeights(const io::Model& model, const Mat<float>& points, const io::Faces* faces, double threshold,
                            const std::string& modelPath) {
  if (model.expressionSupport.empty())
    throw ParameterError(modelPath +
                     ": the model has no expression support (train {disentangle} writes one; for an older model "
                     "run expression-support)");
  if (!(threshold > 0) || !std::isfinite(threshold)) throw ParameterError("{staticThreshold} must be positive");
  const Eigen::Map<const Eigen::VectorXf> s(model.expressionSupport.data(), Index(model.expressionSupport.size()));
  const std::vector<SurfacePoint> located = canonicalLocations(model, points, faces, modelPath + ": decoded point");
  Eigen::VectorXf at(points.rows());
  for (Index i = 0; i < points.rows(); ++i) {
    const SurfacePoint& p = located[size_t(i)];
    at[i] = p.weight[0] * s[p.corner[0]] + p.weight[1] * s[p.corner[1]] + p.weight[2] * s[p.corner[2]];
  }
  return (at / float(threshold)).cwiseMin(1.0f).cwiseMax(0.0f);
}

Mat<float> holdStatic(const Mat<float>& reference, const Mat<float>& changed, const Eigen::VectorXf& weights) {
  if (reference.rows() != changed.rows() || reference.rows() != weights.size() || reference.cols() != changed.cols())
    throw ShapeError("holdStatic: " + std::to_string(reference.rows()) + ", " + std::to_string(changed.rows()) +
                     " and " + std::to_string(weights.size()) + " rows");
  return reference + Mat<float>((changed - reference).array().colwise() * weights.array());
}

}  // namespace st::pipeline
