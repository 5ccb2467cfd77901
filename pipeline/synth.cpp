#include "pipeline/synth.h"

#include <tbb/parallel_for.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "io/atomic_file.h"
#include "io/linear_model.h"
#include "io/ply.h"
#include "model/errors.h"
#include "model/init.h"

namespace st::pipeline {

std::string bundledFaceModel() { return std::string(ST_DATA_DIR) + "/ict-face/ict-face-model.safetensors"; }

namespace {

uint64_t mix(uint64_t a, uint64_t b) {
  Rng r(a * 0x9E3779B97F4A7C15ull ^ (b + 0x632BE59BD9B4E019ull));
  return r.next();
}

struct Draw {
  std::vector<double> identity, expression;
};

}  // namespace

void runSynthIct(const SynthIctOptions& o) {
  if (o.count < 1) throw ValueError("--count must be at least 1");
  if (o.perSubject < 1) throw ValueError("--per-subject must be at least 1");
  const long val = o.valCount < 0 ? std::max(1L, o.count / 10) : o.valCount;
  const std::string modelPath = o.faceModel.empty() ? bundledFaceModel() : o.faceModel;
  const io::LinearShapeModel m = io::readLinearShapeModel(modelPath);
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::create_directories(fs::path(o.out) / "scans", ec);
  if (ec) throw IoError(o.out + ": cannot create the output folder (" + ec.message() + ")");

  const auto t0 = std::chrono::steady_clock::now();
  const long total = o.count + val;
  const long trainSubjects = (o.count + o.perSubject - 1) / o.perSubject;
  const Index K = m.identity.rows(), J = m.expression.rows();
  const size_t n = static_cast<size_t>(total);
  std::vector<Draw> draws(n);
  std::vector<std::string> names(n), subjects(n);
  std::atomic<long> done{0};
  const bool tty = ::isatty(2);
  tbb::parallel_for(long(0), total, [&](long i) {
    const bool isVal = i >= o.count;
    const long subject = isVal ? trainSubjects + (i - o.count) / o.perSubject : i / o.perSubject;
    const long within = isVal ? (i - o.count) % o.perSubject : i % o.perSubject;
    Draw& d = draws[size_t(i)];
    Rng rid(mix(o.seed, uint64_t(2 * subject)));
    d.identity.resize(size_t(K));
    for (double& a : d.identity) a = std::clamp(rid.normal(), -3.0, 3.0);
    Rng rex(mix(o.seed, uint64_t(2 * i + 1) + (uint64_t(1) << 40)));
    d.expression.assign(size_t(J), 0.0);
    for (double& b : d.expression) {
      const bool active = rex.uniform() < o.activeProbability;
      const double w = rex.uniform();
      if (active) b = w;
    }
    char buf[64];
    std::snprintf(buf, sizeof buf, "s%04ld", subject);
    subjects[size_t(i)] = buf;
    std::snprintf(buf, sizeof buf, "s%04ld_e%02ld", subject, within);
    names[size_t(i)] = buf;
    io::Mesh mesh;
    mesh.vertices = m.evaluate(d.identity, d.expression);
    io::writePly((fs::path(o.out) / "scans" / (names[size_t(i)] + ".ply")).string(), mesh);
    const long finished = ++done;
    if (finished % 500 == 0 || finished == total)
      std::fprintf(stderr, tty ? "\rsynth ict: %ld / %ld meshes" : "synth ict: %ld / %ld meshes\n", finished, total);
  });
  if (tty) std::fprintf(stderr, "\n");
  io::Mesh canonical;
  canonical.vertices = m.neutral;
  canonical.faces = m.faces;
  io::writePly((fs::path(o.out) / "neutral.ply").string(), canonical);

  nlohmann::ordered_json man;
  man["units"] = m.units;
  man["topologies"] = {{"face", {{"canonical", "neutral.ply"}}}};
  man["generator"] = {{"name", "ict-bench"},
                      {"seed", o.seed},
                      {"identity_modes", K},
                      {"expression_modes", J},
                      {"active_probability", o.activeProbability},
                      {"per_subject", o.perSubject},
                      {"face_model", fs::path(modelPath).filename().string()}};
  nlohmann::ordered_json scans = nlohmann::ordered_json::array();
  for (long i = 0; i < total; ++i) {
    nlohmann::ordered_json s;
    s["path"] = "scans/" + names[size_t(i)] + ".ply";
    s["subject"] = subjects[size_t(i)];
    s["expression"] = names[size_t(i)].substr(6);
    s["topology"] = "face";
    s["split"] = i < o.count ? "train" : "val";
    nlohmann::ordered_json bw = nlohmann::ordered_json::object();
    for (Index j = 0; j < J; ++j)
      if (draws[size_t(i)].expression[size_t(j)] != 0)
        bw[m.expressionNames[size_t(j)]] = draws[size_t(i)].expression[size_t(j)];
    s["blendweights"] = bw;
    s["identity_coefficients"] = draws[size_t(i)].identity;
    scans.push_back(s);
  }
  man["scans"] = scans;
  io::AtomicFile f((fs::path(o.out) / "manifest.json").string());
  f.write(man.dump(1) + "\n");
  f.commit();
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::fprintf(stderr, "synth ict: %ld train + %ld val meshes (%ld + %ld subjects) in %s, %.1f s\n", o.count, val,
               trainSubjects, (val + o.perSubject - 1) / o.perSubject, o.out.c_str(), secs);
}

}  // namespace st::pipeline
