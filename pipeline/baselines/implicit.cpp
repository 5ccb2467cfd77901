// The implicit per-point MLP baseline (model/implicit.h): auto-decoder training
// on a dataset store, its model file, and code fitting for new scans.
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>
#include <numeric>

#include "io/atomic_file.h"
#include "io/dataset_store.h"
#include "io/safetensors.h"
#include "model/adamw.h"
#include "model/errors.h"
#include "model/init.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/train/train.h"

namespace st::pipeline {

namespace {

constexpr const char* kImplicitFormat = "shape-transformer-implicit/1";
constexpr const char* kImplicitKey = "shape_transformer_implicit";

double since(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count();
}

std::string clock(double s) {
  char b[32];
  const long t = long(s + 0.5);
  if (t >= 3600)
    std::snprintf(b, sizeof b, "%ldh%02ldm", t / 3600, t / 60 % 60);
  else
    std::snprintf(b, sizeof b, "%ldm%02lds", t / 60, t % 60);
  return b;
}

nlohmann::json configJson(const ImplicitConfig& c) {
  return {{"format", kImplicitFormat},
          {"code_size", c.codeSize},
          {"width", c.width},
          {"layers", c.layers},
          {"skip", c.skip},
          {"position_center", {c.positionCenter[0], c.positionCenter[1], c.positionCenter[2]}},
          {"position_scale", c.positionScale},
          {"offset_scale", c.offsetScale},
          {"units", c.units}};
}

}  // namespace

void writeImplicitModel(const std::string& path, const ImplicitModel& m) {
  io::SafetensorsFile f;
  f.metadata[kImplicitKey] = configJson(m.net.config).dump();
  for (size_t l = 0; l < m.net.layers.size(); ++l) {
    const ImplicitLayer& y = m.net.layers[l];
    const std::string p = "implicit.layers." + std::to_string(l);
    f.add(p + ".weight", io::DType::F32, {y.out, y.in}, m.net.values.data() + y.weight);
    f.add(p + ".bias", io::DType::F32, {y.out}, m.net.values.data() + y.bias);
  }
  f.add("implicit.training_codes", io::DType::F32, {m.trainingCodes.rows(), m.net.config.codeSize},
        m.trainingCodes.data());
  f.add("canonical.vertices", io::DType::F32, {m.canonical.vertices.rows(), 3}, m.canonical.vertices.data());
  f.add("canonical.faces", io::DType::I32, {m.canonical.faces.rows(), 3}, m.canonical.faces.data());
  io::writeSafetensors(path, f);
}

ImplicitModel readImplicitModel(const std::string& path) {
  const io::SafetensorsFile f = io::readSafetensors(path);
  auto fail = [&](const std::string& what) -> void { throw FormatError(path + ": " + what); };
  const auto meta = f.metadata.find(kImplicitKey);
  if (meta == f.metadata.end()) fail("not an implicit baseline model (no " + std::string(kImplicitKey) + " metadata)");
  const nlohmann::json j = nlohmann::json::parse(meta->second, nullptr, false);
  if (!j.is_object() || j.value("format", std::string()) != kImplicitFormat)
    fail("implicit model metadata: unknown or missing format (expected " + std::string(kImplicitFormat) + ")");
  ImplicitConfig c;
  try {
    c.codeSize = j.at("code_size").get<int>();
    c.width = j.at("width").get<int>();
    c.layers = j.at("layers").get<int>();
    c.skip = j.at("skip").get<int>();
    const auto& pc = j.at("position_center");
    if (!pc.is_array() || pc.size() != 3) fail("implicit model metadata: position_center must hold 3 numbers");
    for (int k = 0; k < 3; ++k) c.positionCenter[k] = pc[size_t(k)].get<double>();
    c.positionScale = j.at("position_scale").get<double>();
    c.offsetScale = j.at("offset_scale").get<double>();
    c.units = j.at("units").get<std::string>();
  } catch (const nlohmann::json::exception& e) {
    fail(std::string("implicit model metadata: ") + e.what());
  }
  if (c.codeSize > 4096 || c.width > 16384 || c.layers > 64) fail("implicit model metadata: sizes out of range");
  try {
    c.validate();
  } catch (const ValueError& e) {
    fail(e.what());
  }
  ImplicitModel m{ImplicitNet<float>(c), {}, {}};
  auto tensor = [&](const std::string& name, io::DType dt, const std::vector<int64_t>& shape) -> const io::StTensor& {
    const io::StTensor* t = f.find(name);
    if (!t) fail("missing tensor " + name);
    if (t->dtype != dt) fail("tensor " + name + " has dtype " + io::dtypeName(t->dtype));
    bool ok = t->shape.size() == shape.size();
    for (size_t k = 0; ok && k < shape.size(); ++k) ok = shape[k] < 0 || t->shape[k] == shape[k];
    if (!ok) fail("tensor " + name + " has the wrong shape");
    return *t;
  };
  auto floats = [&](const io::StTensor& t, float* dst) {
    const std::vector<float> v = t.as<float>();
    for (float x : v)
      if (!std::isfinite(x)) fail("tensor " + t.name + " holds a non-finite value");
    std::copy(v.begin(), v.end(), dst);
  };
  for (size_t l = 0; l < m.net.layers.size(); ++l) {
    const ImplicitLayer& y = m.net.layers[l];
    const std::string p = "implicit.layers." + std::to_string(l);
    floats(tensor(p + ".weight", io::DType::F32, {y.out, y.in}), m.net.values.data() + y.weight);
    floats(tensor(p + ".bias", io::DType::F32, {y.out}), m.net.values.data() + y.bias);
  }
  const io::StTensor& codes = tensor("implicit.training_codes", io::DType::F32, {-1, c.codeSize});
  m.trainingCodes.resize(Index(codes.shape[0]), c.codeSize);
  floats(codes, m.trainingCodes.data());
  const io::StTensor& v = tensor("canonical.vertices", io::DType::F32, {-1, 3});
  m.canonical.vertices.resize(Index(v.shape[0]), 3);
  floats(v, m.canonical.vertices.data());
  const io::StTensor& fa = tensor("canonical.faces", io::DType::I32, {-1, 3});
  const std::vector<int32_t> faces = fa.as<int32_t>();
  m.canonical.faces.resize(Index(fa.shape[0]), 3);
  for (size_t i = 0; i < faces.size(); ++i) {
    if (faces[i] < 0 || faces[i] >= m.canonical.vertices.rows())
      fail("canonical.faces references a vertex outside [0, " + std::to_string(m.canonical.vertices.rows()) + ")");
    m.canonical.faces.data()[i] = faces[i];
  }
  return m;
}

bool isImplicitModelFile(const std::string& path) {
  const nlohmann::json j = nlohmann::json::parse(io::readSafetensorsHeaderText(path), nullptr, false);
  return j.is_object() && j.contains("__metadata__") && j["__metadata__"].is_object() &&
         j["__metadata__"].contains(kImplicitKey);
}

ImplicitTrainResult trainImplicit(const ImplicitOptions& o) {
  if (o.steps < 1 || o.batch < 1 || o.points < 1) throw ParameterError("{steps}, {batch} and {points} must be at least 1");
  if (!(o.lr > 0) || !(o.codeLr > 0) || o.warmup < 0 || o.halfLife < 1 || !(o.codeRegularisation >= 0))
    throw ParameterError(
        "{learningRate} and {codeLr} must be positive, {warmup} >= 0, {lrHalfLife} >= 1, "
        "{codeRegularisation} >= 0");
  if (o.timeLimit < 0) throw ParameterError("{timeLimit} must be non-negative");
  const io::DatasetStore store(o.data);
  ImplicitConfig c;
  c.codeSize = int(o.codeSize);
  c.width = int(o.width);
  c.layers = int(o.layers);
  c.skip = int(o.skip);
  const io::StoreNormalisation& norm = store.normalisation();
  for (int k = 0; k < 3; ++k) c.positionCenter[k] = norm.positionCenter[k];
  c.positionScale = norm.positionScale;
  c.offsetScale = norm.offsetScale;
  c.units = store.units();
  c.validate();
  std::vector<size_t> train;
  for (size_t s = 0; s < store.scans().size(); ++s)
    if (store.scans()[s].split == "train") train.push_back(s);
  if (train.empty()) throw ValueError(o.data + ": no training scans");
  std::vector<Mat<float>> rows;  // each topology's canonical positions in store row order
  for (size_t t = 0; t < store.topologies().size(); ++t) rows.push_back(store.canonicalRows(int(t)));

  ImplicitModel m{initializeImplicit(c, mixSeed(uint64_t(o.seed), 1)), {}, {}};
  m.canonical = store.topologies()[0].canonical;
  const Index N = Index(train.size()), C = c.codeSize;
  m.trainingCodes.resize(N, C);
  {  // DeepSDF's code initialisation: N(0, 1 / C)
    Rng r(mixSeed(uint64_t(o.seed), 2));
    for (Index i = 0; i < m.trainingCodes.size(); ++i)
      m.trainingCodes.data()[i] = float(r.normal() / std::sqrt(double(C)));
  }
  Adam<float> adam(m.net.size()), codeAdam(size_t(m.trainingCodes.size()));
  std::vector<float> grad(m.net.size()), codeGrad(size_t(m.trainingCodes.size()));
  std::vector<size_t> order(train.size());
  long cachedEpoch = -1;
  const auto t0 = std::chrono::steady_clock::now();
  ImplicitTrainResult res;
  double lastPrint = -1e9, lossSum = 0, lossCount = 0;
  const bool tty = o.report.live;
  std::unique_ptr<std::ofstream> log;
  if (!o.logJson.empty()) {
    log = std::make_unique<std::ofstream>(o.logJson, std::ios::trunc);
    if (!*log) throw IoError(o.logJson + ": cannot open for writing");
  }
  Mat<float> P, O;
  for (long step = 0; step < o.steps; ++step) {
    if (o.stop && o.stop->load()) {
      res.interrupted = true;
      break;
    }
    if (o.timeLimit > 0 && since(t0) >= o.timeLimit) {
      res.stopped = true;
      break;
    }
    std::fill(grad.begin(), grad.end(), 0.0f);
    std::fill(codeGrad.begin(), codeGrad.end(), 0.0f);
    double loss = 0;
    const float w = 1.0f / float(o.batch);
    for (long b = 0; b < o.batch; ++b) {
      const uint64_t g = uint64_t(step) * uint64_t(o.batch) + uint64_t(b);
      const long epoch = long(g / train.size());
      if (epoch != cachedEpoch) {  // a fresh order per epoch
        std::iota(order.begin(), order.end(), size_t(0));
        Rng r(mixSeed(uint64_t(o.seed), 0x5ca7 + uint64_t(epoch)));
        shuffle(order, r);
        cachedEpoch = epoch;
      }
      const size_t i = order[g % train.size()], scan = train[i];
      const int topo = store.scans()[scan].topology;
      const Mat<float>& canon = rows[size_t(topo)];
      const RowWindow win = decoderWindow(uint64_t(o.seed), scan, epoch, long(canon.rows()), o.points);
      P.resize(win.count, 3);
      O.resize(win.count, 3);
      const Index first = std::min<Index>(win.count, canon.rows() - win.begin);
      store.readRows(scan, win.begin, first, O.data());
      if (win.count > first) store.readRows(scan, 0, win.count - first, O.data() + 3 * first);
      P.topRows(first) = canon.middleRows(win.begin, first);
      if (win.count > first) P.bottomRows(win.count - first) = canon.topRows(win.count - first);
      const RowVec<float> z = m.trainingCodes.row(Index(i));
      RowVec<float> gz = RowVec<float>::Zero(C);
      loss += double(implicitLossAndGradient(m.net, P, O, z, &grad, &gz, w)) * w;
      // the code prior: lambda |z|^2 per scan
      gz += float(2 * o.codeRegularisation) * w * z;
      for (Index k = 0; k < C; ++k) codeGrad[size_t(Index(i) * C + k)] += gz[k];
    }
    if (!std::isfinite(loss) || !std::all_of(grad.begin(), grad.end(), [](float x) { return std::isfinite(x); }))
      throw ParameterError("baseline implicit: training diverged at step " + std::to_string(step + 1) + ": lower {learningRate}");
    const double decay = std::pow(0.5, double(std::max(0L, step - o.warmup)) / double(o.halfLife));
    const double ramp = o.warmup > 0 ? std::min(1.0, double(step + 1) / double(o.warmup)) : 1.0;
    adam.step(m.net.values.data(), grad.data(), o.lr * ramp * decay);
    codeAdam.step(m.trainingCodes.data(), codeGrad.data(), o.codeLr * ramp * decay);
    res.steps = step + 1;
    res.finalLoss = loss;
    lossSum += loss;
    lossCount += 1;
    const double el = since(t0);
    if (log) *log << nlohmann::json{{"step", step + 1}, {"loss", loss}, {"elapsed_s", el}}.dump() << "\n";
    if (!o.quiet && o.report && (el - lastPrint >= (tty ? 1.0 : 10.0) || step + 1 == o.steps)) {
      lastPrint = el;
      const double rate = double(step + 1) / std::max(el, 1e-9);
      double eta = double(o.steps - step - 1) / std::max(rate, 1e-9);
      if (o.timeLimit > 0) eta = std::min(eta, std::max(0.0, o.timeLimit - el));
      // the RMS point error over the steps since the last line, in the store's units
      const double rms = c.offsetScale * std::sqrt(3 * lossSum / std::max(lossCount, 1.0));
      o.report.show(step + 1 == o.steps, "baseline implicit: step %ld/%ld  loss %.5f  rms %.3f %s  %.2f steps/s  ETA %s",
                    step + 1, o.steps, loss, rms, c.units.c_str(), rate, clock(eta).c_str());
      lossSum = lossCount = 0;
    }
  }
  res.seconds = since(t0);
  res.model = std::move(m);
  return res;
}

ImplicitTrainResult runBaselineImplicit(const ImplicitOptions& o) {
  if (o.out.empty()) throw ParameterError("{out} is required");
  ImplicitTrainResult r = trainImplicit(o);
  if (r.interrupted) {
    o.report.say("baseline implicit: interrupted after %ld steps; nothing written", r.steps);
    return r;
  }
  writeImplicitModel(o.out, r.model);
  o.report.say("baseline implicit: %ld steps in %s%s, last loss %.5f; %ld training codes; %zu parameters -> %s",
               r.steps, clock(r.seconds).c_str(), r.stopped ? " (stopped)" : "", r.finalLoss,
               long(r.model.trainingCodes.rows()), r.model.net.size(), o.out.c_str());
  return r;
}

RowVec<float> fitImplicitCode(const ImplicitModel& m, const Mat<float>& positions, const Mat<float>& offsets,
                              const ImplicitFitOptions& o) {
  if (positions.rows() != offsets.rows() || positions.cols() != 3 || offsets.cols() != 3 || positions.rows() == 0)
    throw ShapeError("implicit fit: positions and offsets must both be N x 3, N > 0");
  if (o.iterations < 0 || o.points < 1 || !(o.lr > 0)) throw ValueError("implicit fit: bad options");
  const Index C = m.net.config.codeSize, N = positions.rows(), n = std::min<Index>(N, Index(o.points));
  // start at the training codes' mean (the prior's centre)
  RowVec<float> z = m.trainingCodes.rows() ? RowVec<float>(m.trainingCodes.colwise().mean()) : RowVec<float>::Zero(C);
  Adam<float> adam(static_cast<size_t>(C));
  Rng r(mixSeed(o.seed, 0xf17));
  std::vector<Index> pick(static_cast<size_t>(N));
  std::iota(pick.begin(), pick.end(), Index(0));
  Mat<float> P(n, 3), O(n, 3);
  for (long it = 0; it < o.iterations; ++it) {
    if (n < N)  // a fresh random subset per iteration (a partial shuffle)
      partialShuffle(pick, size_t(n), r);
    for (Index k = 0; k < n; ++k) {
      P.row(k) = positions.row(pick[size_t(k)]);
      O.row(k) = offsets.row(pick[size_t(k)]);
    }
    RowVec<float> gz = RowVec<float>::Zero(C);
    implicitLossAndGradient(m.net, P, O, z, nullptr, &gz, 1.0f);
    gz += float(2 * o.regularisation) * z;
    // the rate falls linearly to a tenth over the iterations
    const double lr = o.lr * (1.0 - 0.9 * double(it) / double(std::max<long>(o.iterations, 1)));
    adam.step(z.data(), gz.data(), lr);
  }
  return z;
}

}  // namespace st::pipeline
