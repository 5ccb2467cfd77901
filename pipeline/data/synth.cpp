#include "pipeline/data/synth.h"

#include <tbb/parallel_for.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <unordered_map>

#include "geometry/normals.h"
#include "geometry/subdivision.h"
#include "io/atomic_file.h"
#include "io/linear_model.h"
#include "io/ply.h"
#include "model/errors.h"
#include "model/init.h"
#include "pipeline/data/bundled.h"

namespace st::pipeline {

namespace {

/// The generator's stream seeds: the first draw where model/init.h's mixSeed takes the
/// second. Kept as it is: the generated benchmarks (ICT-bench is `synth ict --seed 7`)
/// are defined by its output.
uint64_t mix(uint64_t a, uint64_t b) {
  Rng r(a * 0x9E3779B97F4A7C15ull ^ (b + 0x632BE59BD9B4E019ull));
  return r.next();
}

struct Draw {
  std::vector<double> identity, expression;
};

/// The linear face model, and DIR/scans created.
io::LinearShapeModel openModelAndOutput(const std::string& faceModel, const std::string& out) {
  io::LinearShapeModel m = io::readLinearShapeModel(faceModel.empty() ? bundledFaceModel() : faceModel);
  std::error_code ec;
  std::filesystem::create_directories(std::filesystem::path(out) / "scans", ec);
  if (ec) throw IoError(out + ": cannot create the output folder (" + ec.message() + ")");
  return m;
}

/// DATA.md's identity draw: N(0, 1) per mode, clipped to [-3, 3].
std::vector<double> drawIdentity(Rng& rng, Index modes) {
  std::vector<double> a(static_cast<size_t>(modes));
  for (double& x : a) x = std::clamp(rng.normal(), -3.0, 3.0);
  return a;
}

/// DATA.md's expression draw: each blendshape active with probability p at weight U(0, 1).
std::vector<double> drawExpression(Rng& rng, Index modes, double p) {
  std::vector<double> b(static_cast<size_t>(modes), 0.0);
  for (double& x : b) {
    const bool active = rng.uniform() < p;
    const double w = rng.uniform();  // drawn either way: the stream does not depend on p's outcome
    if (active) x = w;
  }
  return b;
}

/// A manifest scan entry with the true coefficients.
nlohmann::ordered_json scanEntry(const std::string& path, const std::string& subject, const std::string& expression,
                                 const std::string& topology, const std::string& split, const io::LinearShapeModel& m,
                                 const Draw& d) {
  nlohmann::ordered_json s;
  s["path"] = path;
  s["subject"] = subject;
  s["expression"] = expression;
  s["topology"] = topology;
  s["split"] = split;
  nlohmann::ordered_json bw = nlohmann::ordered_json::object();
  for (size_t j = 0; j < d.expression.size(); ++j)
    if (d.expression[j] != 0) bw[m.expressionNames[j]] = d.expression[j];
  s["blendweights"] = bw;
  s["identity_coefficients"] = d.identity;
  return s;
}

void writeManifest(const std::string& out, const nlohmann::ordered_json& man) {
  io::AtomicFile f((std::filesystem::path(out) / "manifest.json").string());
  f.write(man.dump(1) + "\n");
  f.commit();
}

}  // namespace

void runSynthIct(const SynthIctOptions& o) {
  if (o.count < 1) throw ParameterError("{count} must be at least 1");
  if (o.perSubject < 1) throw ParameterError("{perSubject} must be at least 1");
  const long val = o.valCount < 0 ? std::max(1L, o.count / 10) : o.valCount;
  const std::string modelPath = o.faceModel.empty() ? bundledFaceModel() : o.faceModel;
  const io::LinearShapeModel m = openModelAndOutput(o.faceModel, o.out);
  namespace fs = std::filesystem;

  const auto t0 = std::chrono::steady_clock::now();
  const long total = o.count + val;
  const long trainSubjects = (o.count + o.perSubject - 1) / o.perSubject;
  const Index K = m.identity.rows(), J = m.expression.rows();
  const size_t n = static_cast<size_t>(total);
  std::vector<Draw> draws(n);
  std::vector<std::string> names(n), subjects(n);
  std::atomic<long> done{0};
  tbb::parallel_for(long(0), total, [&](long i) {
    const bool isVal = i >= o.count;
    const long subject = isVal ? trainSubjects + (i - o.count) / o.perSubject : i / o.perSubject;
    const long within = isVal ? (i - o.count) % o.perSubject : i % o.perSubject;
    Draw& d = draws[size_t(i)];
    Rng rid(mix(o.seed, uint64_t(2 * subject)));
    d.identity = drawIdentity(rid, K);
    Rng rex(mix(o.seed, uint64_t(2 * i + 1) + (uint64_t(1) << 40)));
    d.expression = drawExpression(rex, J, o.activeProbability);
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
      o.report.show(finished == total, "synth ict: %ld / %ld meshes", finished, total);
  });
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
  for (long i = 0; i < total; ++i)
    scans.push_back(scanEntry("scans/" + names[size_t(i)] + ".ply", subjects[size_t(i)], names[size_t(i)].substr(6),
                              "face", i < o.count ? "train" : "val", m, draws[size_t(i)]));
  man["scans"] = scans;
  writeManifest(o.out, man);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  o.report.say("synth ict: %ld train + %ld val meshes (%ld + %ld subjects) in %s, %.1f s", o.count, val,
               trainSubjects, (val + o.perSubject - 1) / o.perSubject, o.out.c_str(), secs);
}

}  // namespace st::pipeline

// ------------------------------------------------------------------ dense actor
namespace st::pipeline {

namespace {

/// Value noise in [-1, 1] on the integer lattice, smoothly interpolated.
float valueNoise(float x, float y, float z, uint64_t seed) {
  const float fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
  const int64_t ix = int64_t(fx), iy = int64_t(fy), iz = int64_t(fz);
  auto smooth = [](float t) { return t * t * t * (t * (t * 6 - 15) + 10); };
  const float u = smooth(x - fx), v = smooth(y - fy), w = smooth(z - fz);
  auto lattice = [&](int64_t a, int64_t b, int64_t c) {
    uint64_t h = seed ^ (uint64_t(a) * 0x9E3779B97F4A7C15ull) ^ (uint64_t(b) * 0xC2B2AE3D27D4EB4Full) ^
                 (uint64_t(c) * 0x165667B19E3779F9ull);
    h = (h ^ (h >> 31)) * 0xBF58476D1CE4E5B9ull;
    h ^= h >> 29;
    return float(double(h >> 11) * (2.0 / 9007199254740992.0) - 1.0);
  };
  float r = 0;
  for (int c = 0; c < 8; ++c) {
    const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
    r += (dx ? u : 1 - u) * (dy ? v : 1 - v) * (dz ? w : 1 - w) * lattice(ix + dx, iy + dy, iz + dz);
  }
  return r;
}

float smoothstep(float a, float b, float x) {
  const float t = std::clamp((x - a) / (b - a), 0.0f, 1.0f);
  return t * t * (3 - 2 * t);
}

struct Detail {
  float forehead = 0, squintL = 0, squintR = 0;  ///< wrinkle drivers in [0, 1]
  uint64_t seed = 0;
  /// Displacement along the normal (mm) at canonical position p.
  float at(const float* p) const {
    const float x = p[0], y = p[1], z = p[2];
    float d = 0;
    const float f0 = 1.0f / 0.8f;  // pores: 0.8 mm base wavelength, 3 octaves
    for (int o = 0; o < 3; ++o) {
      const float s = f0 * float(1 << o);
      d += 0.09f * std::pow(0.5f, float(o)) * valueNoise(x * s, y * s, z * s, seed + uint64_t(o));
    }
    if (forehead > 0 && z > 50) {  // horizontal lines 9 mm apart above the brows
      const float mask = smoothstep(58, 68, y) * (1 - smoothstep(98, 112, y)) * (1 - smoothstep(40, 58, std::abs(x)));
      if (mask > 0) {
        const float wobble = 1.5f * valueNoise(x * 0.05f, 0, 0, seed + 11);
        const float crease = std::pow(1 - std::abs(std::sin(3.14159265f * (y + wobble) / 9.0f)), 6.0f);
        d -= 0.8f * forehead * mask * crease;
      }
    }
    for (int side = 0; side < 2; ++side) {  // crow's feet at the outer eye corners
      const float w = side ? squintR : squintL;
      const float sx = side ? -x : x;
      if (w <= 0 || sx < 40 || z < 50) continue;
      const float dx = sx - 49, dy = y - 37, r = std::sqrt(dx * dx + dy * dy);
      const float mask = smoothstep(3, 7, r) * (1 - smoothstep(16, 24, r)) * smoothstep(-4, 2, dx);
      if (mask <= 0) continue;
      const float theta = std::atan2(dy, dx);
      const float crease = std::pow(1 - std::abs(std::sin(theta * 6.0f)), 8.0f);
      d -= 0.5f * w * mask * crease;
    }
    return d;
  }
};

}  // namespace


void runSynthDenseActor(const SynthDenseActorOptions& o) {
  if (o.scans < 1) throw ParameterError("{scans} must be at least 1");
  if (o.vertices < 1 || o.vertices > 50000000) throw ParameterError("{vertices} must be in 1..50000000");
  const io::LinearShapeModel m = openModelAndOutput(o.faceModel, o.out);
  namespace fs = std::filesystem;
  const auto t0 = std::chrono::steady_clock::now();
  const geometry::Subdivision sub(m.faces, m.neutral.rows(), o.vertices);
  const Mat<float> canonical = sub.apply(m.neutral);
  const Mat<float> normals = geometry::vertexNormals(canonical, sub.faces);
  const Index K = m.identity.rows(), J = m.expression.rows();
  Rng rid(mix(o.seed, 0xA11CE));
  const std::vector<double> identity = drawIdentity(rid, K);
  auto index = [&](const char* name) {
    const auto it = std::find(m.expressionNames.begin(), m.expressionNames.end(), name);
    return it == m.expressionNames.end() ? -1 : int(it - m.expressionNames.begin());
  };
  const int brows[4] = {index("browInnerUp_L"), index("browInnerUp_R"), index("browOuterUp_L"), index("browOuterUp_R")};
  const int squintL = index("eyeSquint_L"), squintR = index("eyeSquint_R");
  std::vector<std::vector<double>> weights(static_cast<size_t>(o.scans));
  std::atomic<long> done{0};
  tbb::parallel_for(long(0), o.scans, [&](long s) {
    Rng rex(mix(o.seed, uint64_t(s) + 1));
    std::vector<double>& b = weights[size_t(s)];
    b = drawExpression(rex, J, 0.1);
    Detail det;
    det.seed = mix(o.seed, 0xD37A11);
    for (int i : brows)
      if (i >= 0) det.forehead = std::max(det.forehead, float(b[size_t(i)]));
    if (squintL >= 0) det.squintL = float(b[size_t(squintL)]);
    if (squintR >= 0) det.squintR = float(b[size_t(squintR)]);
    io::Mesh mesh;
    mesh.vertices = sub.apply(m.evaluate(identity, b));
    for (Index i = 0; i < mesh.vertices.rows(); ++i)
      mesh.vertices.row(i) += det.at(canonical.row(i).data()) * normals.row(i);
    char name[64];
    std::snprintf(name, sizeof name, "dense_%02ld.ply", s);
    io::writePly((fs::path(o.out) / "scans" / name).string(), mesh);
    const long n = ++done;
    o.report.show(n == o.scans, "synth dense-actor: %ld / %ld scans", n, o.scans);
  });
  io::Mesh rest;
  rest.vertices = canonical;
  rest.faces = sub.faces;
  io::writePly((fs::path(o.out) / "neutral.ply").string(), rest);
  nlohmann::ordered_json man;
  man["units"] = m.units;
  man["topologies"] = {{"face-dense", {{"canonical", "neutral.ply"}}}};
  man["generator"] = {
      {"name", "dense-actor"},
      {"seed", o.seed},
      {"subdivision_levels", sub.levels.size()},
      {"vertices", sub.vertices},
      {"detail", "synthetic: pores (value noise) + forehead lines + crow's feet, along canonical normals"}};
  nlohmann::ordered_json scans = nlohmann::ordered_json::array();
  for (long s = 0; s < o.scans; ++s) {
    char name[64];
    std::snprintf(name, sizeof name, "dense_%02ld", s);
    scans.push_back(scanEntry(std::string("scans/") + name + ".ply", "actor", name, "face-dense", "train", m,
                              Draw{identity, weights[size_t(s)]}));
  }
  man["scans"] = scans;
  writeManifest(o.out, man);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  o.report.say("synth dense-actor: %ld scans of %ld vertices / %ld triangles (%zu subdivision levels) in %s, %.1f s",
               o.scans, long(sub.vertices), long(sub.faces.rows()), sub.levels.size(), o.out.c_str(), secs);
}

}  // namespace st::pipeline
