// The application commands: fit, interpolate, sample, mix, decode-batch,
// code-distribution, mask (the library functions are in applications.h).
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <sstream>

#include "geometry/subdivision.h"
#include "io/atomic_file.h"
#include "io/code_json.h"
#include "io/manifest.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "io/obj.h"
#include "io/ply.h"
#include "io/png.h"
#include "model/errors.h"
#include "pipeline/apps/applications.h"
#include "pipeline/apps/model_codes.h"
#include "pipeline/cli/command_values.h"
#include "pipeline/cli/commands.h"
#include "pipeline/eval/surface_eval.h"
#include "pipeline/export/displacement.h"
#include "pipeline/train/distributed.h"
#include "pipeline/version.h"

namespace st::pipeline {

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;
double secondsSince(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }
double secondsBetween(Clock::time_point a, Clock::time_point b) { return std::chrono::duration<double>(b - a).count(); }
std::string fixed(double x, int digits) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", digits, x);
  return buf;
}

/// A progress line at most every half second (every line when not a terminal: one per call).
class Progress {
 public:
  explicit Progress(std::string what) : what_(std::move(what)), tty_(::isatty(2)) {}
  template <class... A>
  void line(bool force, const char* fmt, A... args) {
    const double now = secondsSince(start_);
    if (!force && now - last_ < (tty_ ? 0.25 : 2.0)) return;
    last_ = now;
    char buf[512];
    std::snprintf(buf, sizeof buf, fmt, args...);
    std::fprintf(stderr, tty_ ? "\r%s: %s\033[K" : "%s: %s\n", what_.c_str(), buf);
    pending_ = tty_;
  }
  void done() {
    if (pending_) std::fprintf(stderr, "\n");
    pending_ = false;
  }
  double elapsed() const { return secondsSince(start_); }

 private:
  std::string what_;
  bool tty_;
  Clock::time_point start_ = Clock::now();
  double last_ = -1e9;
  bool pending_ = false;
};

std::string indexName(const std::string& prefix, size_t i, size_t count) {
  const size_t digits = std::max<size_t>(3, std::to_string(count > 0 ? count - 1 : 0).size());
  std::string n = std::to_string(i);
  return prefix + std::string(digits > n.size() ? digits - n.size() : 0, '0') + n;
}

/// Decodes codes[i] on the topology to DIR/names[i].FORMAT (plus DIR/codes.json when asked).
/// Decodes dc[i] to OUT/names[i].<format> through the batch graph; `codesJson`
/// (if not empty: one global code per mesh) goes to OUT/codes.json.
void writeDecodes(const io::Model& m, const std::vector<std::string>& names, const std::vector<DecoderCodes<float>>& dc,
                  const std::vector<RowVec<float>>& codesJson, const std::string& topologyPath, const BatchOutput& out,
                  const char* what, const std::function<void(size_t, io::Mesh&)>& adjust = {}) {
  if (out.format != "ply" && out.format != "obj") throw ValueError("--format must be ply or obj");
  if (out.inFlight < 0) throw ValueError("--in-flight must be positive");
  for (const std::string& n : names) checkOutputName(n, what);
  const io::Mesh topo = io::readMesh(topologyPath);
  std::error_code ec;
  fs::create_directories(out.outDir, ec);
  if (ec || !fs::is_directory(out.outDir)) throw IoError(out.outDir + ": cannot create the output folder");
  // under mpirun each rank decodes and writes a consecutive share of the codes (docs/CLUSTER.md)
  const dist::Share mine = dist::myShare(dc.size());
  const bool lead = dist::rank() == 0;
  if (!codesJson.empty() && lead) {
    std::vector<io::NamedCode> named;
    for (size_t i = 0; i < codesJson.size(); ++i)
      named.push_back({names[i], std::vector<float>(codesJson[i].data(), codesJson[i].data() + codesJson[i].size())});
    io::writeCodes((fs::path(out.outDir) / "codes.json").string(), named);
  }
  Progress progress(what);
  BatchOptions bo;
  bo.chunk = chunkOptions(out.chunk);
  bo.inFlight = out.inFlight;
  if (m.linear) {
    bo.linear = &*m.linear;
    bo.linearAt = canonicalLocations(m, topo.vertices, &topo.faces, topologyPath + ": vertex");
  }
  const int ranks = dist::size();
  bo.progress = [&](size_t done, size_t total) {
    if (!lead) return;
    const double el = progress.elapsed(), rate = double(done) / std::max(el, 1e-9);
    progress.line(done == total, "%zu / %zu meshes%s (%.1f meshes/s, ETA %.0f s)", done, total,
                  ranks > 1 ? " of rank 0's share" : "", rate, double(total - done) / std::max(rate, 1e-9));
  };
  const std::vector<DecoderCodes<float>> share(dc.begin() + long(mine.begin), dc.begin() + long(mine.end));
  decodeBatch(
      m.params, share, topo,
      [&](size_t k, const io::Mesh& mesh) {
        const size_t i = mine.begin + k;
        const std::string path = (fs::path(out.outDir) / (names[i] + "." + out.format)).string();
        if (adjust) {
          io::Mesh changed = mesh;
          adjust(i, changed);
          io::writeMesh(path, changed);
        } else {
          io::writeMesh(path, mesh);
        }
      },
      bo);
  if (lead) progress.done();
  dist::barrier();  // every rank's meshes are written
  if (lead)
    std::fprintf(stderr, "%s: %zu meshes of %ld vertices -> %s/ (%.2f s%s)\n", what, dc.size(),
                 long(topo.vertices.rows()), out.outDir.c_str(), progress.elapsed(),
                 ranks > 1 ? (", " + std::to_string(ranks) + " ranks").c_str() : "");
}

void writeBatch(const io::Model& m, const std::vector<std::string>& names, const std::vector<RowVec<float>>& codes,
                const std::string& topologyPath, const BatchOutput& out, bool writeCodesJson, const char* what,
                const std::function<void(size_t, io::Mesh&)>& adjust = {}) {
  std::vector<DecoderCodes<float>> dc;
  for (const RowVec<float>& c : codes) dc.push_back(DecoderCodes<float>::global(c));
  writeDecodes(m, names, dc, writeCodesJson ? codes : std::vector<RowVec<float>>{}, topologyPath, out, what, adjust);
}

RowVec<float> codeRow(const std::vector<float>& v) { return Eigen::Map<const RowVec<float>>(v.data(), Index(v.size())); }

/// fit's targets: one mesh, or several scans of one subject (one identity, each at its own
/// blend weights), in the model's canonical topology or in --topology's.
struct FitTargets {
  std::vector<std::string> paths, weightPaths;
  std::vector<io::Mesh> meshes;
  io::Mesh topology;                      ///< where the targets' vertices are (the canonical, or --topology)
  std::vector<Mat<float>> offsets;        ///< each target's vertices - the topology's
  std::vector<std::vector<float>> known;  ///< --blendweights, in the model's order, one per target
};

FitTargets readFitTargets(const FitCommandOptions& o, const io::Model& m) {
  FitTargets t;
  t.paths = commaList(o.target);
  t.weightPaths = o.blendweights.empty() ? std::vector<std::string>{} : commaList(o.blendweights);
  if (t.paths.empty()) throw ValueError("--target: no mesh given");
  if (t.paths.size() > 1 && t.weightPaths.size() != t.paths.size())
    throw ValueError("--target: " + std::to_string(t.paths.size()) + " meshes need as many --blendweights files "
                     "(one identity, each scan at its own expression), not " + std::to_string(t.weightPaths.size()));
  if (t.paths.size() == 1 && t.weightPaths.size() > 1)
    throw ValueError("--blendweights: " + std::to_string(t.weightPaths.size()) + " files for one --target mesh");
  for (const std::string& path : t.paths) t.meshes.push_back(io::readMesh(path));
  if (!o.topology.empty()) t.topology = io::readMesh(o.topology);
  for (size_t k = 0; k < t.meshes.size(); ++k) {
    const Index n = t.meshes[k].vertices.rows();
    if (o.topology.empty() && n != m.canonical.vertices.rows())
      throw ShapeError(t.paths[k] + ": " + std::to_string(n) + " vertices, the model's canonical has " +
                       std::to_string(m.canonical.vertices.rows()) +
                       " (give --topology for a target in another topology)");
    if (!o.topology.empty() && n != t.topology.vertices.rows())
      throw ShapeError(t.paths[k] + ": " + std::to_string(n) + " vertices, the topology " + o.topology + " has " +
                       std::to_string(t.topology.vertices.rows()));
  }
  if (o.topology.empty()) t.topology = m.canonical;
  for (const io::Mesh& mesh : t.meshes) t.offsets.push_back(mesh.vertices - t.topology.vertices);
  if (!o.blendweights.empty()) {
    if (!m.config().disentangled())
      throw ValueError(o.model + ": --blendweights needs a disentangled model (train --disentangle)");
    for (const std::string& path : t.weightPaths) t.known.push_back(io::readBlendweights(path, m.expressionNames));
  }
  return t;
}

/// The code the fit starts from: the encoder's (several targets: the mean of their codes, their
/// identities pooled), zero, or a code file.
RowVec<float> initialFitCode(const FitCommandOptions& o, const io::Model& m, const FitTargets& t) {
  const int C = m.config().codeSize;
  if (o.init == "zero") return RowVec<float>::Zero(C);
  if (o.init != "encoder") return codeRow(io::readCode(o.init, C));
  RowVec<float> initial = RowVec<float>::Zero(C);
  for (size_t k = 0; k < t.meshes.size(); ++k) {
    if (o.topology.empty()) {
      initial += encodeMesh(m, t.meshes[k].vertices, EncoderSelection{}, t.paths[k], chunkOptions(o.chunk)) /
                 float(t.meshes.size());
      continue;
    }
    PointSet in = topologyEncoderInput(t.topology.vertices, t.meshes[k].vertices, {}, t.paths[k]);
    if (m.linear) in.at = canonicalLocations(m, in.positions, nullptr, o.topology + ": vertex");
    initial += encodeCode(m, in, nullptr, chunkOptions(o.chunk)) / float(t.meshes.size());
  }
  return initial;
}

/// fit's outputs: the code (or a code per region or vertex), --decoded, --log-json.
void writeFitOutputs(const FitCommandOptions& o, const io::Model& m, const FitTargets& t, const FitResult& r,
                     const FitOptions& fo, const std::optional<Regions>& regions, const nlohmann::json& log) {
  const int C = m.config().codeSize;
  const Mat<float>& table = r.codes.tables[0];
  if (table.rows() == 1) {
    io::writeCode(o.out, std::vector<float>(table.data(), table.data() + C), m.config().identityCodeSize);
  } else {
    std::vector<io::NamedCode> named;
    for (Index k = 0; k < table.rows(); ++k) {
      const RowVec<float> row = table.row(k);
      named.push_back({regions ? regions->names[size_t(k)] : std::to_string(k),
                       std::vector<float>(row.data(), row.data() + C)});
    }
    io::writeCodes(o.out, named);
  }
  if (!o.decoded.empty()) {
    io::Mesh out = t.topology;
    out.vertices = t.topology.vertices + decodeOffsets(m, r.codes, t.topology.vertices, fo.chunk, nullptr, &fo.linearAt);
    io::writeMesh(o.decoded, out);
  }
  if (!o.logJson.empty()) {
    std::string text;
    for (const auto& row : log) text += row.dump() + "\n";
    io::AtomicFile f(o.logJson);
    f.write(text.data(), text.size());
    f.commit();
  }
}

}  // namespace

void runFit(const FitCommandOptions& o) {
  // the options first: a bad one is reported before the targets are read and encoded
  FitOptions fo;
  static_cast<FitSettings&>(fo) = o.fit;
  fo.chunk = chunkOptions(o.chunk);
  fo.check();
  if (fo.localPrior > 0 && o.regions.empty() && !o.perVertex)
    throw ValueError("--local-prior goes with --per-vertex or --regions");
  const io::Model m = io::loadModel(o.model);
  const FitTargets t = readFitTargets(o, m);
  const int C = m.config().codeSize, Cid = m.config().identityCodeSize;
  std::optional<Regions> regions;
  if (!o.regions.empty()) regions = readRegions(o.regions, t.topology.vertices.rows());
  RowVec<float> initial = initialFitCode(o, m, t);
  if (!o.blendweights.empty()) {  // the expression is known: fit the identity part only
    initial = disentangledCode(m.params, RowVec<float>(initial.head(Cid)), codeRow(t.known[0]));
    fo.fixedTail = C - Cid;
  }
  if (m.linear) {  // format 2: the basis at the topology's points
    fo.linear = &*m.linear;
    fo.linearAt = canonicalLocations(m, t.topology.vertices, &t.topology.faces,
                                     (o.topology.empty() ? o.model : o.topology) + ": vertex");
  }
  const std::string& units = m.config().units;
  Progress progress("fit");
  nlohmann::json log = nlohmann::json::array();
  fo.progress = [&](const std::string& stage, long it, double err) {
    progress.line(false, "%s iteration %ld: mean error %.4f %s", stage.c_str(), it, err, units.c_str());
    if (!o.logJson.empty()) log.push_back({{"stage", stage}, {"iteration", it}, {"mean_error", err}});
  };
  // the expression part of each target (several targets only)
  std::vector<RowVec<float>> tails;
  for (const std::vector<float>& w : t.known)
    tails.push_back(disentangledCode(m.params, RowVec<float>(initial.head(Cid)), codeRow(w)).tail(C - Cid));
  const auto targetErrors = [&](const DecoderCodes<float>& codes) {  // each target at its own expression
    std::vector<double> errors;
    for (size_t k = 0; k < t.meshes.size(); ++k) {
      DecoderCodes<float> c = codes;
      if (t.meshes.size() > 1)
        for (Mat<float>& table : c.tables) table.rightCols(C - Cid).rowwise() = tails[k];
      const Mat<float> off = decodeOffsets(m, c, t.topology.vertices, fo.chunk, nullptr, &fo.linearAt);
      errors.push_back(double((off - t.offsets[k]).rowwise().norm().mean()));
    }
    return errors;
  };
  const auto mean = [](const std::vector<double>& v) {
    double sum = 0;
    for (double x : v) sum += x;
    return sum / double(v.size());
  };
  const std::vector<double> errorsBefore = targetErrors(DecoderCodes<float>::global(initial));
  const std::vector<int32_t>* regionOf = regions ? &regions->ofVertex : nullptr;
  const FitResult r =
      t.meshes.size() > 1
          ? fitCodesJointly(m.params, initial, t.topology.vertices, t.offsets, tails, fo, regionOf, o.perVertex)
          : fitCodes(m.params, initial, t.topology.vertices, t.offsets[0], fo, regionOf, o.perVertex);
  progress.done();
  const std::vector<double> errorsAfter = targetErrors(r.codes);
  for (const FitStage& s : r.stages)
    std::fprintf(stderr, "fit: %s: %ld iterations (%s), mean error %.4f -> %.4f %s, %.2f s\n", s.name.c_str(),
                 s.iterations, s.stopReason.c_str(), s.error.front(), s.error.back(), units.c_str(), s.seconds);
  if (t.meshes.size() > 1)  // the mean hides a scan the shared identity fits badly
    for (size_t k = 0; k < t.meshes.size(); ++k)
      std::fprintf(stderr, "fit: %s (at %s): mean error %.4f -> %.4f %s\n", t.paths[k].c_str(),
                   t.weightPaths[k].c_str(), errorsBefore[k], errorsAfter[k], units.c_str());
  writeFitOutputs(o, m, t, r, fo, regions, log);
  std::printf("fit: mean error %.4f %s (%s code) -> %.4f %s (%s) in %.2f s; wrote %s\n", mean(errorsBefore),
              units.c_str(), o.init.c_str(), mean(errorsAfter), units.c_str(), r.stages.back().name.c_str(), r.seconds,
              o.out.c_str());
}

void runInterpolate(const InterpolateOptions& o) {
  const io::Model m = io::loadModel(o.model);
  const ModelConfig& c = m.config();
  const int C = c.codeSize;
  if (o.part != "all" && o.part != "identity" && o.part != "expression")
    throw ValueError("--part must be all, identity or expression");
  if (o.part != "all" && !c.disentangled())
    throw ValueError(o.model + ": --part " + o.part + " needs a disentangled model (train --disentangle)");
  const RowVec<float> from = codeRow(io::readCode(o.from, C)), to = codeRow(io::readCode(o.to, C));
  RowVec<float> target = from;  // only the chosen part moves
  if (o.part == "all") target = to;
  if (o.part == "identity") target.head(c.identityCodeSize) = to.head(c.identityCodeSize);
  if (o.part == "expression") target.tail(c.expressionCodeSize()) = to.tail(c.expressionCodeSize());
  const std::vector<RowVec<float>> codes = interpolateCodes(from, target, o.steps);
  std::vector<std::string> names;
  for (size_t i = 0; i < codes.size(); ++i) names.push_back(indexName("interp_", i, codes.size()));
  if (o.mask.empty()) {
    writeBatch(m, names, codes, o.topology, o.output, true, "interpolate");
    return;
  }
  // on a vertex subset: the masked vertices take the interpolated code, the others keep --from's
  const Index V = io::readMesh(o.topology).vertices.rows();
  const std::vector<char> keep = readVertexMask(o.mask, V);
  std::vector<DecoderCodes<float>> dc;
  for (const RowVec<float>& code : codes) {
    DecoderCodes<float> d;
    Mat<float> table(2, C);
    table.row(0) = from;
    table.row(1) = code;
    d.tables.push_back(table);
    d.tokenCode.resize(size_t(V));
    for (Index v = 0; v < V; ++v) d.tokenCode[size_t(v)] = keep[size_t(v)] ? 1 : 0;
    dc.push_back(std::move(d));
  }
  writeDecodes(m, names, dc, codes, o.topology, o.output, "interpolate");
}

void runSample(const SampleOptions& o) {
  const io::Model m = io::loadModel(o.model);
  if (!m.codeDistribution)
    throw ValueError(o.model + ": the model holds no code distribution (train writes one; for an older model run "
                               "`shape-transformer code-distribution --model M --manifest F`)");
  if (o.seed < 0) throw ValueError("--seed must be non-negative");
  std::vector<RowVec<float>> codes = sampleCodes(*m.codeDistribution, o.count, uint64_t(o.seed), o.scale);
  if (!o.blendweights.empty() || !o.expressionOf.empty()) {  // new identities, one fixed expression
    if (!m.config().disentangled())
      throw ValueError(o.model + ": --blendweights / --expression-of need a disentangled model (train --disentangle)");
    const int Ce = m.config().expressionCodeSize();
    RowVec<float> x;
    if (!o.blendweights.empty()) {
      const std::vector<float> e = io::readBlendweights(o.blendweights, m.expressionNames);
      x = expressionCodes(m.params, Mat<float>(codeRow(e))).row(0);
    } else {
      x = codeRow(io::readCode(o.expressionOf, m.config().codeSize)).tail(Ce);
    }
    for (RowVec<float>& z : codes) z.tail(Ce) = x;
  }
  std::vector<std::string> names;
  for (size_t i = 0; i < codes.size(); ++i) names.push_back(indexName("sample_", i, codes.size()));
  writeBatch(m, names, codes, o.topology, o.output, true, "sample");
}

void runRetarget(const RetargetOptions& o) {
  const io::Model m = io::loadModel(o.model);
  const ModelConfig& c = m.config();
  if (!c.disentangled()) throw ValueError(o.model + ": retarget needs a disentangled model (train --disentangle)");
  if (o.frames.empty() == o.sourceCodes.empty()) throw ValueError("give one of --frames and --source-codes");
  const int C = c.codeSize, Ce = c.expressionCodeSize();
  // the performance: one expression code per frame
  std::vector<std::string> frameNames;
  std::vector<RowVec<float>> frameCodes;
  if (!o.frames.empty()) {  // {"frames": {"name": {blend weights}, ...}}, as blend weights per frame
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(io::readWholeFile(o.frames));
    } catch (const nlohmann::json::exception& e) {
      throw FormatError(o.frames + ": not valid JSON (" + std::string(e.what()) + ")");
    }
    if (!j.is_object() || !j.contains("frames") || !j["frames"].is_object() || j["frames"].empty())
      throw FormatError(o.frames + ": expected {\"frames\": {\"name\": {\"blendshape\": weight, ...}, ...}}");
    for (auto it = j["frames"].begin(); it != j["frames"].end(); ++it) {
      frameNames.push_back(it.key());
      const std::vector<float> e =
          io::blendweightsFromJson(it.value().dump(), m.expressionNames, o.frames + ": frame '" + it.key() + "'");
      frameCodes.push_back(expressionCodes(m.params, Mat<float>(codeRow(e))).row(0));
    }
  } else {  // the source actor's encoded frames: their expression parts
    for (const io::NamedCode& n : io::readCodes(o.sourceCodes, C)) {
      frameNames.push_back(n.name);
      frameCodes.push_back(codeRow(n.values).tail(Ce));
    }
  }
  // the targets: a code each ({"code": ...}), or one per vertex of the topology ({"codes": {"0": ..., ...}},
  // as fit --per-vertex writes them); only their identity parts are used
  const io::Mesh topo = io::readMesh(o.topology);
  const Index V = topo.vertices.rows();
  std::vector<std::string> names;
  std::vector<DecoderCodes<float>> codes, targetCodes;
  std::vector<RowVec<float>> globalCodes;  // DIR/codes.json, when every target is one code
  bool allGlobal = true;
  size_t targets = 0;
  for (const std::string& t : commaList(o.targets)) {
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(io::readWholeFile(t));
    } catch (const nlohmann::json::exception& e) {
      throw FormatError(t + ": not valid JSON (" + std::string(e.what()) + ")");
    }
    DecoderCodes<float> target;
    if (j.is_object() && j.contains("codes")) {  // per vertex
      target = readPerVertexCodes(t, C, V);
      allGlobal = false;
    } else {
      target = DecoderCodes<float>::global(codeRow(io::readCode(t, C)));
    }
    const std::string stem = fs::path(t).stem().string();
    ++targets;
    for (size_t f = 0; f < frameCodes.size(); ++f) {
      DecoderCodes<float> z = target;
      for (Mat<float>& table : z.tables) table.rightCols(Ce).rowwise() = frameCodes[f];
      names.push_back(stem + "_" + frameNames[f]);
      if (z.tokenCode.empty()) globalCodes.push_back(z.tables[0].row(0));
      codes.push_back(std::move(z));
    }
    targetCodes.push_back(std::move(target));
  }
  if (!targets) throw ValueError("--targets: no target code given");
  if (!allGlobal) globalCodes.clear();
  if (o.scans.empty() && !o.holdStatic) {
    writeDecodes(m, names, codes, globalCodes, o.topology, o.output, "retarget");
  } else {
    // each output: base + w * (decode(frame) - decode(target's own code)), base the target's scan
    // (--scans) or its own decode, w the expression support's weights (--hold-static) or 1
    std::vector<std::string> scanPaths;
    if (!o.scans.empty()) {
      scanPaths = commaList(o.scans);
      if (scanPaths.size() != targets)
        throw ShapeError("--scans: " + std::to_string(scanPaths.size()) + " scans for " + std::to_string(targets) +
                         " targets (one per target, in the same order)");
    }
    Eigen::VectorXf w;
    if (o.holdStatic)
      w = holdWeights(m, topo.vertices, &topo.faces,
                      o.staticThreshold > 0 ? o.staticThreshold : defaultStaticThreshold(m), o.model);
    std::vector<Mat<float>> own, base;  // each target's own decode, and what its change is added to
    for (size_t t = 0; t < targets; ++t) {
      own.push_back(topo.vertices + decode(m.params, targetCodes[t], topo.vertices, chunkOptions(o.output.chunk)));
      if (scanPaths.empty()) {
        base.push_back(own.back());
        continue;
      }
      const io::Mesh scan = io::readMesh(scanPaths[t]);
      if (scan.vertices.rows() != V)
        throw ShapeError(scanPaths[t] + ": " + std::to_string(scan.vertices.rows()) + " vertices, the topology " +
                         o.topology + " has " + std::to_string(V));
      base.push_back(scan.vertices);
    }
    const size_t perTarget = frameCodes.size();
    writeDecodes(m, names, codes, globalCodes, o.topology, o.output, "retarget", [&](size_t i, io::Mesh& mesh) {
      const size_t t = i / perTarget;
      mesh.vertices = o.holdStatic ? holdStatic(base[t], base[t] + (mesh.vertices - own[t]), w)
                                   : Mat<float>(base[t] + (mesh.vertices - own[t]));
    });
  }
  std::fprintf(stderr, "retarget: %zu frames onto %zu targets\n", frameCodes.size(), targets);
}

void runMix(const MixOptions& o) {
  const io::Model m = io::loadModel(o.model);
  const int C = m.config().codeSize, blocks = m.config().decoderBlocks;
  const std::vector<std::string> files = commaList(o.blockCodes);
  if (int(files.size()) != blocks)
    throw ValueError("--block-codes: " + std::to_string(files.size()) + " codes for " + std::to_string(blocks) +
                     " decoder blocks (give one code file per block, comma-separated)");
  DecoderCodes<float> codes;
  for (const std::string& f : files) codes.tables.push_back(codeRow(io::readCode(f, C)));
  const io::Mesh topo = io::readMesh(o.topology);
  io::Mesh out = topo;
  out.vertices = topo.vertices + decodeOffsets(m, codes, topo.vertices, chunkOptions(o.chunk));
  if (!out.vertices.allFinite()) throw ValueError(o.model + ": the decoder produced non-finite offsets");
  io::writeMesh(o.out, out);
  std::fprintf(stderr, "mix: %d block codes, %ld points -> %s\n", blocks, long(topo.vertices.rows()), o.out.c_str());
}

void runDecodeBatch(const DecodeBatchOptions& o) {
  const io::Model m = io::loadModel(o.model);
  const std::vector<io::NamedCode> named = io::readCodes(o.codes, m.config().codeSize);
  std::vector<std::string> names;
  std::vector<RowVec<float>> codes;
  for (const io::NamedCode& c : named) {
    names.push_back(c.name);
    codes.push_back(codeRow(c.values));
  }
  writeBatch(m, names, codes, o.topology, o.output, false, "decode-batch");
}

void runCodeDistribution(const CodeDistributionOptions& o) {
  io::Model m = io::loadModel(o.model);
  const io::Manifest man = io::readManifest(o.manifest);
  if (o.limit < 2) throw ValueError("--limit must be at least 2");
  std::vector<const io::ManifestScan*> scans;
  for (const io::ManifestScan& s : man.scans)
    if (o.split == "all" || s.split == o.split) scans.push_back(&s);
  if (scans.size() < 2) throw ValueError(o.manifest + ": fewer than 2 scans in split '" + o.split + "'");
  const size_t n = std::min(scans.size(), size_t(o.limit));
  const double toModel = millimetresPerUnit(man.units) / millimetresPerUnit(m.config().units);
  Mat<double> codes(Index(n), m.config().codeSize);
  Workspace<float> ws;
  Progress progress("code-distribution");
  for (size_t i = 0; i < n; ++i) {
    const io::ManifestScan& s = *scans[i * scans.size() / n];
    io::Mesh mesh = io::readMesh(s.resolved);
    mesh.vertices *= float(toModel);
    codes.row(Index(i)) = encodeMesh(m, mesh.vertices, EncoderSelection{}, s.resolved, ChunkOptions{}, &ws).cast<double>();
    progress.line(i + 1 == n, "%zu / %zu scans encoded", i + 1, n);
  }
  progress.done();
  m.codeDistribution = fitCodeDistribution(codes);
  const std::string out = o.out.empty() ? o.model : o.out;
  io::saveModel(out, m);
  std::fprintf(stderr, "code-distribution: the Gaussian of %zu codes -> %s\n", n, out.c_str());
}

void runExpressionSupport(const ExpressionSupportOptions& o) {
  io::Model m = io::loadModel(o.model);
  if (!m.config().disentangled())
    throw ValueError(o.model + ": expression-support needs a disentangled model (train --disentangle)");
  const io::Manifest man = io::readManifest(o.manifest);
  if (o.split != "all" && o.split != "train" && o.split != "val" && o.split != "test")
    throw ValueError("--split must be train, val, test or all (not '" + o.split + "')");
  std::map<std::string, std::vector<const io::ManifestScan*>> bySubject;
  for (const io::ManifestScan& s : man.scans)
    if (o.split == "all" || s.split == o.split) {
      if (s.subject.empty())
        throw ValueError(o.manifest + ": " + s.path + " has no subject (the support compares a subject's own scans)");
      bySubject[s.subject].push_back(&s);
    }
  std::vector<std::vector<const io::ManifestScan*>> groups;
  std::vector<size_t> sizes;
  size_t scans = 0;
  for (auto& [subject, own] : bySubject) {
    groups.push_back(own);
    sizes.push_back(own.size());
    if (own.size() > 1) scans += own.size();
  }
  const double toModel = millimetresPerUnit(man.units) / millimetresPerUnit(m.config().units);
  const Index V = m.canonical.vertices.rows();
  Progress progress("expression-support");
  size_t done = 0;
  m.expressionSupport = expressionSupport(
      sizes,
      [&](size_t g, size_t k) {
        const io::ManifestScan& s = *groups[g][k];
        io::Mesh mesh = io::readMesh(s.resolved);
        if (mesh.vertices.rows() != V)
          throw ShapeError(s.resolved + ": " + std::to_string(mesh.vertices.rows()) +
                           " vertices, the model's canonical has " + std::to_string(V));
        if (!mesh.vertices.allFinite()) throw ValueError(s.resolved + ": NaN or infinite vertex positions");
        ++done;
        progress.line(done == scans, "%zu / %zu scans read", done, scans);
        return Mat<float>(mesh.vertices * float(toModel));
      },
      V, o.manifest);
  progress.done();
  if (m.expressionSupport.empty())
    throw ValueError(o.manifest + ": no subject has two scans in split '" + o.split + "'");
  const Eigen::Map<const Eigen::VectorXf> s(m.expressionSupport.data(), V);
  const double threshold = defaultStaticThreshold(m);
  const long held = long((s.array() < float(threshold)).count());
  const std::string out = o.out.empty() ? o.model : o.out;
  io::saveModel(out, m);
  if (!o.map.empty()) {  // the weight that --hold-static gives each vertex, blue (held) to red (free)
    const Eigen::VectorXf w = holdWeights(m, m.canonical.vertices, &m.canonical.faces, threshold, out);
    const std::vector<float> values(w.data(), w.data() + w.size());
    const std::vector<uint8_t> rgb = errorColours(values, 1.0);
    io::writePly(o.map + ".ply", m.canonical, &rgb);
    ColourBar bar;
    bar.max = 1;
    bar.units = "w";
    bar.missKey = false;
    char what[160];
    std::snprintf(what, sizeof what, "--hold-static weight min(1, support / %.4g %s): 0 held, 1 free", threshold,
                  m.config().units.c_str());
    const Image front = renderErrorMap(m.canonical, rgb, 1024, 768, bar);
    io::writePng(o.map + ".png", front.width, front.height, front.rgb, {{"Title", what}, {"Comment", "front"}});
    io::Mesh turned = m.canonical;  // half a turn about y: the back of the head
    turned.vertices.col(0) *= -1.0f;
    turned.vertices.col(2) *= -1.0f;
    const Image back = renderErrorMap(turned, rgb, 1024, 768, bar);
    io::writePng(o.map + ".back.png", back.width, back.height, back.rgb, {{"Title", what}, {"Comment", "back"}});
    std::fprintf(stderr, "expression-support: %s -> %s.ply, %s.png, %s.back.png\n", what, o.map.c_str(),
                 o.map.c_str(), o.map.c_str());
  }
  std::fprintf(stderr,
               "expression-support: %zu subjects, %zu scans; %ld of %ld vertices move less than %.4g %s (held by "
               "--hold-static), the most %.4g %s -> %s\n",
               bySubject.size(), scans, held, long(V), threshold, m.config().units.c_str(), double(s.maxCoeff()),
               m.config().units.c_str(), out.c_str());
}

namespace {
io::ExrWriteOptions exrOptions(const std::string& compression, bool tiled) {
  io::ExrWriteOptions wo;
  if (compression == "zip")
    wo.compression = io::ExrCompression::Zip;
  else if (compression == "piz")
    wo.compression = io::ExrCompression::Piz;
  else
    throw ValueError("--compression must be zip or piz (lossless; DWA is lossy on R, G, B and is not offered)");
  wo.tiled = tiled;
  return wo;
}

/// `target` relative to the folder of the output prefix (what a header records:
/// no absolute path of the machine that wrote it).
std::string relativeToPrefix(const std::string& target, const std::string& prefix) {
  std::error_code ec;
  const fs::path dir = fs::absolute(fs::path(prefix)).parent_path();
  const fs::path rel = fs::relative(fs::absolute(fs::path(target)), dir, ec);
  return ec || rel.empty() ? fs::path(target).filename().string() : rel.generic_string();
}

/// The midlevel a map's header records (0 when none), for readers of the maps.
double midlevelOf(const io::ExrImage& im, const std::string& path) {
  const auto it = im.attributes.find("shapeTransformer:midlevel");
  if (it == im.attributes.end()) return 0.0;
  try {
    size_t used = 0;
    const double v = std::stod(it->second, &used);
    if (used == it->second.size() && std::isfinite(v)) return v;
  } catch (const std::exception&) {
  }
  throw FormatError(path + ": the shapeTransformer:midlevel attribute '" + it->second + "' is not a number");
}

/// A map set in the layout DCC tools read, from tiles with channels R, G, B, disp
/// and mask: PREFIX.<udim>.exr (R, G, B), PREFIX.disp.<udim>.exr (Y: disp) and
/// PREFIX.mask.<udim>.exr (Y: mask); `midlevel` added to R, G, B and disp. Plain
/// channels without alpha, which hosts would premultiply (Blender treats an EXR's
/// alpha as premultiplied and divides it out when it samples). `vectorSpace` and
/// `scalarSpace` describe R, G, B and disp in the headers. Every file (and `extra`: path, contents) is
/// encoded before any is committed, so all appear or none; the paths are printed.
/// Returns the covered texels.
size_t writeMapSet(const std::map<int, io::ExrImage>& tiles, const std::string& prefix, double midlevel,
                   std::map<std::string, std::string> attributes, const std::string& vectorSpace,
                   const std::string& scalarSpace, const io::ExrWriteOptions& wo,
                   const std::vector<std::pair<std::string, std::string>>& extra = {}) {
  const float mid = float(midlevel);
  attributes["shapeTransformer:colorSpace"] = "data (non-colour): read as raw values";
  std::vector<std::pair<std::string, std::unique_ptr<io::AtomicFile>>> files;
  auto add = [&](const std::string& path, const io::ExrImage& im) {
    files.emplace_back(path, std::make_unique<io::AtomicFile>(path));
    io::encodeExr(im, wo, *files.back().second, path);
  };
  size_t covered = 0;
  for (const auto& [udim, im] : tiles) {
    io::ExrImage v, y, a;
    v.width = y.width = a.width = im.width;
    v.height = y.height = a.height = im.height;
    v.channelNames = {"R", "G", "B"};
    for (const char* ch : {"R", "G", "B"}) {
      std::vector<float> plane = im.channel(ch, prefix);
      for (float& x : plane) x += mid;
      v.channels.push_back(std::move(plane));
    }
    y.channelNames = a.channelNames = {"Y"};
    y.channels.push_back(im.channel("disp", prefix));
    for (float& x : y.channels[0]) x += mid;
    a.channels.push_back(im.channel("mask", prefix));
    for (float x : a.channels[0]) covered += x > 0 ? 1 : 0;
    v.attributes = y.attributes = a.attributes = attributes;
    v.attributes["shapeTransformer:midlevel"] = y.attributes["shapeTransformer:midlevel"] = fixed(midlevel, 9);
    v.attributes["shapeTransformer:space"] = vectorSpace + " (+ midlevel)";
    y.attributes["shapeTransformer:space"] = scalarSpace + " (+ midlevel)";
    a.attributes["shapeTransformer:space"] = "Y: 1 where the texel holds a value, 0 in the gutter and outside";
    add(io::udimPath(prefix, udim), v);
    add(io::udimPath(prefix + ".disp", udim), y);
    add(io::udimPath(prefix + ".mask", udim), a);
  }
  for (const auto& [path, text] : extra) {
    files.emplace_back(path, std::make_unique<io::AtomicFile>(path));
    files.back().second->write(text);
  }
  for (auto& f : files) f.second->commit();
  for (const auto& f : files) std::printf("%s\n", f.first.c_str());
  return covered;
}
}  // namespace

void runBake(const BakeCommandOptions& o) {
  const io::ExrWriteOptions wo = exrOptions(o.compression, o.tiled);
  if (o.resolution < 1 || o.resolution > 16384) throw ValueError("--resolution must be in 1..16384");
  if (o.gutter < 0) throw ValueError("--gutter must be non-negative");
  if (o.space != "tangent" && o.space != "object") throw ValueError("--space must be tangent or object");
  if (!std::isfinite(o.midlevel)) throw ValueError("--midlevel must be a finite number");
  if (o.tangentOrder != "tbn" && o.tangentOrder != "tnb") throw ValueError("--tangent-order must be tbn or tnb");
  if (o.tangentOrder != "tbn" && o.space != "tangent") throw ValueError("--tangent-order needs --space tangent");
  if (o.model.empty() != o.code.empty()) throw ValueError("--model and --code come together");
  const auto tRead = Clock::now();
  const io::Mesh base = io::readMesh(o.base);
  if (base.faces.rows() == 0) throw ValueError(o.base + ": the base mesh has no faces");
  io::Mesh dense = io::readMesh(o.dense);
  if (!o.denseFaces.empty()) {  // a vertices-only scan takes the faces of its topology
    const io::Mesh topo = io::readMesh(o.denseFaces);
    if (topo.vertices.rows() != dense.vertices.rows())
      throw ShapeError(o.denseFaces + ": " + std::to_string(topo.vertices.rows()) + " vertices, the dense mesh has " +
                       std::to_string(dense.vertices.rows()));
    dense.faces = topo.faces;
  }
  if (dense.faces.rows() == 0)
    throw ValueError(o.dense + ": the dense mesh has no faces (give --dense-faces for a vertices-only scan)");
  const auto t0 = Clock::now();
  std::string source = relativeToPrefix(o.dense, o.out);
  std::string units = o.units;
  if (!o.model.empty()) {  // the dense surface decoded on the fly: --dense is the topology
    const io::Model m = io::loadModel(o.model);
    const std::vector<float> code = io::readCode(o.code, m.config().codeSize);
    dense.vertices += decodeOffsets(m, DecoderCodes<float>::global(codeRow(code)), dense.vertices, chunkOptions(o.chunk));
    if (!dense.vertices.allFinite()) throw ValueError(o.model + ": the decoder produced non-finite offsets");
    source = relativeToPrefix(o.code, o.out) + " decoded by " + relativeToPrefix(o.model, o.out) + " on " + source;
    units = m.config().units;
  }
  const MeshDiagnostics diag = diagnose(base);
  if (diag.degenerateUvTriangles)
    std::fprintf(stderr, "bake: warning: %s: %zu triangles have zero area in UV and get no texels\n", o.base.c_str(),
                 diag.degenerateUvTriangles);
  if (diag.nonManifoldEdges)
    std::fprintf(stderr, "bake: warning: %s: %zu edges are shared by more than two triangles (normals there are "
                 "averages)\n", o.base.c_str(), diag.nonManifoldEdges);
  BakeOptions bo;
  bo.resolution = int(o.resolution);
  bo.gutter = int(o.gutter);
  bo.searchDistance = o.searchDistance;
  bo.space = o.space == "object" ? BakeSpace::Object : BakeSpace::Tangent;
  bo.tangentOrder = o.tangentOrder == "tnb" ? TangentOrder::TNB : TangentOrder::TBN;
  BakeResult r;
  try {
    r = bakeDisplacement(base, dense, bo);
  } catch (const ValueError& e) {
    throw ValueError(o.base + ": " + e.what());
  }
  if (r.misses == r.texels)
    throw ValueError(o.dense + ": no ray from the base hit it within " + std::to_string(r.searchDistance) +
                     " (are the meshes aligned? raise --search-distance)");
  const std::map<std::string, std::string> attributes = {
      {"shapeTransformer:units", units},
      {"shapeTransformer:sign", "disp > 0 along the base's normal (counter-clockwise triangles)"},
      {"shapeTransformer:source", "shape-transformer " + std::string(version()) + " bake"},
      {"shapeTransformer:dense", source},
      {"shapeTransformer:base", relativeToPrefix(o.base, o.out)}};
  const auto tWrite = Clock::now();
  writeMapSet(r.tiles, o.out, o.midlevel, attributes,
              o.space == "object" ? "R, G, B: the vector to the dense surface in object space"
                                  : std::string("R, G, B: the vector to the dense surface in tangent space, ") +
                                        (o.tangentOrder == "tnb" ? "components T, N, B" : "components T, B, N") +
                                        " (T = dP/du orthogonalised, B = N x T, N = interpolated normal)",
              "Y: the distance to the dense surface along the base's interpolated normal", wo);
  std::string phases = "read " + fixed(secondsBetween(tRead, t0), 2);
  for (const auto& [name, s] : r.phases) phases += ", " + name + " " + fixed(s, 2);
  phases += ", encode + write " + fixed(secondsSince(tWrite), 2);
  std::fprintf(stderr, "bake: seconds: %s\n", phases.c_str());
  std::fprintf(stderr,
               "bake: %zu texels in %zu tile(s) at %ld^2, %.2f %% missed (search distance %.4g), %.2f %% from a "
               "sheet facing away (no facing one in reach), displacement %.4g .. %.4g %s (%.2f s)\n",
               r.texels, r.tiles.size(), o.resolution, 100.0 * double(r.misses) / double(r.texels), r.searchDistance,
               100.0 * double(r.backFacing) / double(r.texels), r.minDisp, r.maxDisp, units.c_str(), secondsSince(t0));
}

void runExportOffsets(const ExportOffsetsOptions& o) {
  if (o.resolution < 1 || o.resolution > 16384) throw ValueError("--resolution must be in 1..16384");
  if (o.gutter < 0) throw ValueError("--gutter must be non-negative");
  if (!std::isfinite(o.midlevel)) throw ValueError("--midlevel must be a finite number");
  const io::ExrWriteOptions wo = exrOptions(o.compression, o.tiled);
  const io::Model m = io::loadModel(o.model);
  const std::vector<float> code = io::readCode(o.code, m.config().codeSize);
  const bool ownUvs = m.canonical.uv.rows() == m.canonical.vertices.rows() ||
                      (m.canonical.texcoords.rows() > 0 && m.canonical.faceTexcoords.rows() == m.canonical.faces.rows());
  if (o.uvMesh.empty() && !ownUvs)
    throw ValueError(o.model + ": the model has no UVs; give --uv-mesh (or store them: train --uv-mesh, "
                     "init --canonical MESH.obj)");
  const std::string uvName = o.uvMesh.empty() ? o.model + " (its canonical's UVs)" : o.uvMesh;
  io::Mesh uv = m.canonical;  // the canonical with the UVs (its own, or --uv-mesh's: same vertices and faces)
  if (!o.uvMesh.empty()) attachUvs(uv, io::readMesh(o.uvMesh), o.uvMesh);
  Mat<float> context = m.canonical.vertices;
  std::string contextName = "the canonical's vertices";
  if (!o.contextMesh.empty()) {
    const io::Mesh cm = io::readMesh(o.contextMesh);
    if (cm.vertices.rows() == 0) throw ValueError(o.contextMesh + ": the context mesh has no vertices");
    if (!cm.vertices.allFinite()) throw ValueError(o.contextMesh + ": the context mesh holds NaN or Inf");
    context = cm.vertices;
    contextName = "the vertices of " + relativeToPrefix(o.contextMesh, o.out);
  } else if (o.texelContext) {
    contextName = "the texels (their own set)";
  }
  const MeshDiagnostics diag = diagnose(uv);
  if (diag.degenerateUvTriangles)
    std::fprintf(stderr, "export-offsets: warning: %s: %zu triangles have zero area in UV and get no texels\n",
                 uvName.c_str(), diag.degenerateUvTriangles);
  OffsetMapOptions mo;
  mo.resolution = int(o.resolution);
  mo.gutter = int(o.gutter);
  mo.chunk = chunkOptions(o.chunk);
  mo.linear = m.linear ? &*m.linear : nullptr;
  mo.context = o.texelContext ? nullptr : &context;
  const auto t0 = Clock::now();
  std::map<int, io::ExrImage> maps;
  try {
    maps = offsetMaps(m.params, DecoderCodes<float>::global(codeRow(code)), m.canonical.vertices, uv, mo);
  } catch (const ValueError& e) {
    throw ValueError(uvName + ": " + e.what());
  }
  const std::string basePath = o.out + ".base.obj";
  const std::map<std::string, std::string> attributes = {
      {"shapeTransformer:units", m.config().units},
      {"shapeTransformer:sign", "offset = decoded - base (PREFIX.base.obj); disp > 0 along the base's "
                                "area-weighted vertex normal (counter-clockwise triangles)"},
      {"shapeTransformer:context", contextName},
      {"shapeTransformer:base", relativeToPrefix(basePath, o.out)},
      {"shapeTransformer:model", relativeToPrefix(o.model, o.out)},
      {"shapeTransformer:code", relativeToPrefix(o.code, o.out)},
      {"shapeTransformer:source", "shape-transformer " + std::string(version()) + " export-offsets"}};
  const io::Mesh& base = uv;  // the surface the offsets are relative to, with the UVs
  const size_t covered = writeMapSet(maps, o.out, o.midlevel, attributes, "R, G, B: the offset in object space",
                                     "Y: the offset along the base's unit normal", wo,
                                     {{basePath, io::formatObj(base)}});
  std::fprintf(stderr,
               "export-offsets: %zu texels decoded against %s -> %zu tile(s) of %s.<udim>.exr (R, G, B), "
               "%s.disp.<udim>.exr (Y) and %s.mask.<udim>.exr (Y) at %ld^2, midlevel %g, base %s (%.2f s)\n",
               covered, contextName.c_str(), maps.size(), o.out.c_str(), o.out.c_str(), o.out.c_str(), o.resolution,
               o.midlevel, basePath.c_str(), secondsSince(t0));
}

void runEvaluateSurface(const EvaluateSurfaceOptions& o) {
  const io::Mesh mesh = io::readMesh(o.mesh);
  io::Mesh ref = io::readMesh(o.reference);
  if (!o.referenceFaces.empty()) {  // a vertices-only scan (synth ict) takes the faces of its topology
    const io::Mesh topo = io::readMesh(o.referenceFaces);
    if (topo.vertices.rows() != ref.vertices.rows())
      throw ShapeError(o.referenceFaces + ": " + std::to_string(topo.vertices.rows()) + " vertices, the reference has " +
                       std::to_string(ref.vertices.rows()));
    ref.faces = topo.faces;
  }
  if (mesh.faces.rows() == 0) throw ValueError(o.mesh + ": the mesh has no faces");
  if (ref.faces.rows() == 0)
    throw ValueError(o.reference + ": the reference has no faces (give --reference-faces for a vertices-only scan)");
  if (!mesh.vertices.allFinite()) throw ValueError(o.mesh + ": the mesh holds NaN or Inf");
  if (!ref.vertices.allFinite()) throw ValueError(o.reference + ": the reference holds NaN or Inf");
  if (o.size < 16 || o.size > 16384) throw ValueError("--size must be in 16..16384");
  const double D = o.searchDistance > 0 ? o.searchDistance
                                        : 0.05 * double((mesh.vertices.colwise().maxCoeff() -
                                                         mesh.vertices.colwise().minCoeff()).norm());
  const auto t0 = Clock::now();
  const std::vector<float> there = surfaceDistances(mesh, ref, D), back = surfaceDistances(ref, mesh, D);
  const DistanceStats a = distanceStats(there), b = distanceStats(back);
  const char* u = o.units.c_str();
  std::printf("evaluate-surface: mesh -> reference: mean %.4f %s, median %.4f, p95 %.4f, max %.4f, %.2f %% missed "
              "(%zu vertices)\n", a.mean, u, a.median, a.p95, a.max, 100 * a.missFraction(), a.count);
  std::printf("evaluate-surface: reference -> mesh: mean %.4f %s, median %.4f, p95 %.4f, max %.4f, %.2f %% missed "
              "(%zu vertices)\n", b.mean, u, b.median, b.p95, b.max, 100 * b.missFraction(), b.count);
  std::printf("evaluate-surface: symmetric mean %.4f %s (search distance %.4g, %.2f s)\n", 0.5 * (a.mean + b.mean), u,
              D, secondsSince(t0));
  const double scale = o.maxError > 0 ? o.maxError : std::max(a.p95, 1e-9);
  const std::vector<uint8_t> colours = errorColours(there, scale);
  if (!o.outPly.empty()) io::writePly(o.outPly, mesh, &colours);
  if (!o.png.empty()) {
    ColourBar bar;
    bar.max = scale;
    bar.units = o.units;
    const Image im = renderErrorMap(mesh, colours, int(o.size), int(o.size * 3 / 4), bar);
    char range[128];
    std::snprintf(range, sizeof range, "0 .. %.4g %s (bottom .. top of the bar); magenta: no hit", scale, u);
    io::writePng(o.png, im.width, im.height, im.rgb, {{"Title", "error map of " + o.mesh}, {"Comment", range}});
    std::printf("evaluate-surface: %s: colour bar %s\n", o.png.c_str(), range);
  }
  if (!o.json.empty()) {
    auto row = [](const DistanceStats& s) {
      return nlohmann::json{{"mean", s.mean}, {"median", s.median}, {"p95", s.p95}, {"max", s.max},
                            {"miss_fraction", s.missFraction()}, {"vertices", s.count}};
    };
    const nlohmann::json j{{"mesh", o.mesh}, {"reference", o.reference}, {"units", o.units},
                           {"search_distance", D}, {"mesh_to_reference", row(a)}, {"reference_to_mesh", row(b)},
                           {"symmetric_mean", 0.5 * (a.mean + b.mean)}};
    const std::string text = j.dump(1) + "\n";
    io::AtomicFile f(o.json);
    f.write(text);
    f.commit();
  }
}

void runDisplace(const DisplaceOptions& o) {
  if (o.subdivide < 0 || o.subdivide > 8) throw ValueError("--subdivide must be in 0..8");
  if (o.vector && o.subdivide > 0) throw ValueError("--vector and --subdivide exclude each other");
  io::Mesh mesh = io::readMesh(o.mesh);
  if (mesh.faces.rows() == 0) throw ValueError(o.mesh + ": the mesh has no faces");
  std::map<int, io::ExrImage> tiles;
  for (int udim = 1001; udim < 1101; ++udim) {
    const std::string path = io::udimPath(o.maps, udim);
    if (!fs::exists(path)) continue;
    io::ExrImage& im = tiles[udim] = io::readExr(path);
    const double mid = midlevelOf(im, path);
    if (o.vector) {
      const auto space = im.attributes.find("shapeTransformer:space");
      if (space != im.attributes.end() && space->second.find("tangent space") != std::string::npos)
        throw ValueError(path + ": R, G, B are in tangent space (bake --space tangent); --vector reads object space");
      for (const char* ch : {"R", "G", "B"})
        for (float& x : im.channel(ch, path)) x -= float(mid);  // the error names the file
      continue;
    }
    if (im.hasChannel("disp")) {  // earlier releases' layout: the scalar beside the vector
      for (float& x : im.channel("disp", path)) x -= float(mid);
      continue;
    }
    // export-offsets' layout: the scalar in PREFIX.disp.<udim>.exr's Y
    const std::string sp = io::udimPath(o.maps + ".disp", udim);
    if (!fs::exists(sp)) throw IoError(path + ": no disp channel, and " + sp + " (the scalar map beside it) is missing");
    const io::ExrImage y = io::readExr(sp);
    if (y.width != im.width || y.height != im.height)
      throw FormatError(sp + ": " + std::to_string(y.width) + " x " + std::to_string(y.height) + ", " + path + " is " +
                        std::to_string(im.width) + " x " + std::to_string(im.height));
    const double ymid = midlevelOf(y, sp);
    im.channelNames.push_back("disp");
    im.channels.push_back(y.channel("Y", sp));
    for (float& x : im.channels.back()) x -= float(ymid);
  }
  if (tiles.empty()) throw IoError(o.maps + ".<udim>.exr: no tile found (1001 .. 1100)");
  try {
    if (o.vector) {
      mesh.vertices = displaceByVectors(mesh, tiles);
    } else if (o.subdivide > 0) {
      geometry::Subdivided s = geometry::subdivideLinear(mesh, int(o.subdivide));
      s.mesh.vertices = displaceAlongNormals(s.mesh, tiles, s.normals);
      mesh = std::move(s.mesh);
    } else {
      mesh.vertices = displaceAlongNormals(mesh, tiles);
    }
  } catch (const ValueError& e) {
    throw ValueError(o.mesh + ": " + e.what());
  }
  io::writeMesh(o.out, mesh);
  std::fprintf(stderr, "displace: %ld vertices, %ld triangles moved %s by %zu tile(s) of %s -> %s\n",
               long(mesh.vertices.rows()), long(mesh.faces.rows()), o.vector ? "by R, G, B" : "along the normals",
               tiles.size(), o.maps.c_str(), o.out.c_str());
}

void runMask(const MaskOptions& o) {
  const io::Mesh mesh = io::readMesh(o.mesh);
  struct Cond {
    int axis;
    std::string op;
    double value;
  };
  std::vector<Cond> conds;
  std::stringstream ss(o.keep);
  for (std::string term; std::getline(ss, term, ',');) {
    term.erase(std::remove(term.begin(), term.end(), ' '), term.end());
    const auto bad = [&] {
      return ValueError("--keep: cannot read '" + term + "' (expected AXIS OP VALUE, e.g. x>0 or z<=-12.5)");
    };
    if (term.size() < 3 || (term[0] != 'x' && term[0] != 'y' && term[0] != 'z')) throw bad();
    Cond c;
    c.axis = term[0] - 'x';
    const size_t opLen = (term[2] == '=') ? 2 : 1;
    c.op = term.substr(1, opLen);
    if (c.op != "<" && c.op != ">" && c.op != "<=" && c.op != ">=") throw bad();
    const std::string num = term.substr(1 + opLen);
    char* end = nullptr;
    c.value = std::strtod(num.c_str(), &end);
    if (num.empty() || *end || !std::isfinite(c.value)) throw bad();
    conds.push_back(c);
  }
  if (conds.empty()) throw ValueError("--keep: no condition given");
  std::string text = "# vertices of " + o.mesh + " where " + o.keep + "\n";
  long kept = 0;
  for (Index i = 0; i < mesh.vertices.rows(); ++i) {
    bool in = true;
    for (const Cond& c : conds) {
      const double v = mesh.vertices(i, c.axis);
      in = in && (c.op == "<" ? v < c.value : c.op == ">" ? v > c.value : c.op == "<=" ? v <= c.value : v >= c.value);
    }
    if (in) {
      text += std::to_string(i) + "\n";
      ++kept;
    }
  }
  if (kept == 0) throw ValueError(o.mesh + ": no vertex satisfies " + o.keep);
  io::AtomicFile f(o.out);
  f.write(text.data(), text.size());
  f.commit();
  std::fprintf(stderr, "mask: %ld of %ld vertices -> %s\n", kept, long(mesh.vertices.rows()), o.out.c_str());
}

}  // namespace st::pipeline
