#include "pipeline/eval/evaluate.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <map>
#include <memory>
#include <numeric>
#include <optional>
#include <nlohmann/json.hpp>

#include "geometry/subdivision.h"
#include "geometry/surface_samples.h"
#include "io/atomic_file.h"
#include "io/linear_model.h"
#include "io/manifest.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "io/ply.h"
#include "io/png.h"
#include "model/errors.h"
#include "model/init.h"
#include "model/network.h"
#include "pipeline/apps/applications.h"
#include "pipeline/apps/model_codes.h"
#include "pipeline/apps/model_input.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/data/bundled.h"
#include "pipeline/data/synth.h"
#include "pipeline/eval/statistics.h"
#include "pipeline/eval/surface_eval.h"

namespace st::pipeline {

namespace {

/// The canonical positions under "scale=S", "rotate=DEG" or "noise=A" (see evaluate.h).
Mat<float> perturbedCanonical(const io::Model& m, const std::string& spec) {
  const auto eq = spec.find('=');
  const std::string kind = spec.substr(0, eq);
  char* end = nullptr;
  const double x = eq == std::string::npos ? 0 : std::strtod(spec.c_str() + eq + 1, &end);
  if (eq == std::string::npos || !end || *end || !std::isfinite(x) ||
      (kind != "scale" && kind != "rotate" && kind != "noise"))
    throw ParameterError("{perturb}: cannot read '" + spec + "' (scale=S, rotate=DEG or noise=A)");
  if (kind == "scale" && !(x > 0)) throw ParameterError("{perturb}: the scale must be positive");
  const ModelConfig& c = m.config();
  const double* centre = c.positionCenter.data();  // plain doubles: GCC 12 warns on AVX-512 loads of 3-vectors
  Mat<float> v = m.canonical.vertices;
  const double pi = 3.14159265358979323846;
  for (Index i = 0; i < v.rows(); ++i) {
    const double d[3] = {v(i, 0) - centre[0], v(i, 1) - centre[1], v(i, 2) - centre[2]};
    if (kind == "scale") {
      for (int k = 0; k < 3; ++k) v(i, k) = float(centre[k] + x * d[k]);
    } else if (kind == "rotate") {  // about the vertical (y) axis
      const double a = x * pi / 180, ca = std::cos(a), sa = std::sin(a);
      v(i, 0) = float(centre[0] + ca * d[0] + sa * d[2]);
      v(i, 2) = float(centre[2] - sa * d[0] + ca * d[2]);
    } else {  // smooth: a few sinusoids with wavelengths of about the model's size
      const double s = 2 * pi / (2 * c.positionScale);
      const double px = d[0] * s, py = d[1] * s, pz = d[2] * s;
      v(i, 0) += float(x * std::sin(1.3 * py + 0.7 * pz + 0.5));
      v(i, 1) += float(x * std::sin(1.1 * pz + 0.9 * px + 1.7));
      v(i, 2) += float(x * std::sin(0.8 * px + 1.2 * py + 2.9));
    }
  }
  return v;
}

}  // namespace

namespace {

/// One model kind's reconstruction of a scan, as evaluate measures it: the offsets at
/// every canonical vertex (rows left NaN are not measured), from the input the options
/// select, with the points it saw and its fitting time summed over the scans.
struct Reconstructor {
  virtual ~Reconstructor() = default;
  /// scan: in model units, the canonical topology; index: the scan's position (a seed).
  virtual Mat<float> offsets(const io::Mesh& scan, size_t index, const std::string& path) = 0;
  double tokens = 0, fitSeconds = 0;
};

/// A linear model (baseline pca): least squares at the points it sees.
struct LinearReconstructor : Reconstructor {
  const io::LinearShapeModel& model;
  const Mat<float>& canonical;
  const std::vector<SurfacePoint>& points;
  LinearReconstructor(const io::LinearShapeModel& m, const Mat<float>& c, const std::vector<SurfacePoint>& p)
      : model(m), canonical(c), points(p) {}
  Mat<float> offsets(const io::Mesh& scan, size_t, const std::string&) override {
    tokens += double(points.size());
    return linearReconstructAt(model, scan.vertices, points) - canonical;
  }
};

/// The implicit MLP (baseline implicit): its code fitted at the points it sees, then every vertex decoded.
struct ImplicitReconstructor : Reconstructor {
  const ImplicitModel& model;
  const Mat<float>& canonical;
  const std::vector<SurfacePoint>& points;
  const Mat<float> positions;  // the points' canonical positions, the network's input
  long iterations;
  ImplicitReconstructor(const ImplicitModel& m, const Mat<float>& c, const std::vector<SurfacePoint>& p, long it)
      : model(m), canonical(c), points(p), positions(interpolateAt(c, p)), iterations(it) {}
  Mat<float> offsets(const io::Mesh& scan, size_t index, const std::string&) override {
    const Mat<float> O = interpolateAt(Mat<float>(scan.vertices - canonical), points);
    tokens += double(points.size());
    ImplicitFitOptions fo;
    if (iterations > 0) fo.iterations = iterations;
    fo.seed = uint64_t(index);
    const auto f0 = std::chrono::steady_clock::now();
    const RowVec<float> z = fitImplicitCode(model, positions, O, fo);
    fitSeconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - f0).count();
    return implicitDecode(model.net, canonical, z);
  }
};

/// A shape transformer: encoded from the selected input (then fitted, with --fit), decoded
/// at every vertex, in groups (--context-size), or probe by probe in its neighbourhood
/// (--context-radius).
struct TransformerReconstructor : Reconstructor {
  const io::Model& m;
  const EncoderSelection& sel;
  const EvaluateOptions& o;
  const std::vector<std::pair<Index, std::vector<Index>>>& neighbourhoods;
  ChunkOptions chunk;
  const std::vector<SurfacePoint> canonicalAt;  // a format-2 model's basis is read at every vertex
  Workspace<float> ws;
  LinearFitCache<float> linearFit;  // its factorisation, for every scan fitted at the same vertices
  TransformerReconstructor(const io::Model& model, const EncoderSelection& s, const EvaluateOptions& options,
                           const std::vector<std::pair<Index, std::vector<Index>>>& n, const ChunkOptions& c)
      : m(model), sel(s), o(options), neighbourhoods(n), chunk(c), canonicalAt(vertexPoints(model.canonical.vertices.rows())) {}
  Mat<float> offsets(const io::Mesh& mesh, size_t i, const std::string& path) override {
    const Index V = m.canonical.vertices.rows();
    const PointSet in = selectEncoderInput(m, mesh.vertices, sel, path);
    tokens += double(in.positions.rows());
    const PointSet fitIn = m.linear ? linearFitInput(m, mesh.vertices, sel) : PointSet{};
    RowVec<float> z = encodeCode(m, in, m.linear ? &fitIn : nullptr, chunk, &ws, &linearFit);
    if (o.fitIterations > 0) {
      FitOptions fo;
      fo.iterations = o.fitIterations;
      fo.points = 0;  // every vertex
      fo.chunk = chunk;
      if (m.linear) {
        fo.linear = &*m.linear;
        fo.linearAt = canonicalAt;
      }
      const FitResult fit = fitCodes(m.params, z, m.canonical.vertices, mesh.vertices - m.canonical.vertices, fo);
      z = fit.codes.tables[0];
      fitSeconds += fit.seconds;
    }
    const DecoderCodes<float> codes = DecoderCodes<float>::global(z);
    if (o.contextRadius > 0) {  // each probe with only its neighbourhood as context; the rest are not measured
      Mat<float> off = Mat<float>::Constant(V, 3, std::numeric_limits<float>::quiet_NaN());
      for (const auto& [probe, near] : neighbourhoods) {
        Mat<float> P(Index(near.size()), 3);
        std::vector<SurfacePoint> nearAt;
        Index at = 0;
        for (Index k = 0; k < Index(near.size()); ++k) {
          P.row(k) = m.canonical.vertices.row(near[size_t(k)]);
          nearAt.push_back(SurfacePoint::atVertex(near[size_t(k)]));
          if (near[size_t(k)] == probe) at = k;
        }
        off.row(probe) = decodeOffsets(m, codes, P, chunk, &ws, &nearAt).row(at);
      }
      return off;
    }
    if (o.contextSize > 0)
      return decodeInGroups(m.params, codes, m.canonical.vertices, o.contextSize, i, chunk) +
             linearPart(m, codes, canonicalAt);
    return decodeOffsets(m, codes, m.canonical.vertices, chunk, &ws, &canonicalAt);
  }
};

}  // namespace

namespace {

/// The checks that need no file, before any is read.
void checkEvaluateOptions(const EvaluateOptions& o) {
  if (o.split != "all" && o.split != "train" && o.split != "val" && o.split != "test")
    throw ParameterError("{split} must be train, val, test or all (not '" + o.split + "')");
  if (o.chunk < 1) throw ParameterError("{chunk} must be at least 1");
  if (!o.errorMap.empty() && !o.resample.empty())
    throw ParameterError("{errorMap} needs the canonical vertices (not {resample})");
  if (!o.errorMap.empty() && o.contextRadius > 0) throw ParameterError("{errorMap} needs every vertex (not {contextRadius})");
  if (o.contextRadius < 0 || o.probes < 1) throw ParameterError("{contextRadius} must be positive, {probes} at least 1");
  if (o.contextRadius > 0 && o.contextSize > 0) throw ParameterError("{contextRadius} and {contextSize} exclude each other");
  if (o.limit < 0 || o.fitIterations < 0 || o.contextSize < 0 || o.markers < 0 || o.points < 0)
    throw ParameterError("{limit}, {fitIterations}, {contextSize}, {markers} and {points} must be non-negative");
  if (o.markerSeed < 0 || o.pointsSeed < 0) throw ValueError("seeds must be non-negative");
}

/// The model evaluate measures: a transformer, or a linear baseline (baseline pca) or the
/// implicit MLP (baseline implicit), each with the canonical surface it is measured on.
struct EvaluatedModel {
  bool linear = false, implicit = false;
  io::Model m;  ///< a transformer; for a baseline its canonical only
  io::LinearShapeModel lin;
  std::optional<ImplicitModel> imp;
  double mm = 1;  ///< millimetres per model unit
  bool baseline() const { return linear || implicit; }
};

/// Reads o.model, after the checks of the options against its kind.
EvaluatedModel loadEvaluatedModel(const EvaluateOptions& o) {
  EvaluatedModel e;
  e.linear = isLinearModelFile(o.model);
  e.implicit = !e.linear && isImplicitModelFile(o.model);
  if (e.linear && (o.markers || o.points || o.fitIterations || o.contextSize))
    throw ParameterError(o.model + ": a linear model fits its coefficients to the (masked or landmark) vertices; "
                         "{markers}, {points}, {fitIterations} and {contextSize} are for transformers");
  if (e.implicit && (o.markers || o.points || o.contextSize))
    throw ParameterError(o.model + ": the implicit model fits its code to the (masked or landmark) vertices; "
                         "{markers}, {points} and {contextSize} are for transformers ({fitIterations} N sets its iterations)");
  if ((o.contextRadius > 0 || !o.perturb.empty()) && e.baseline())
    throw ParameterError("{contextRadius} and {perturb} are experiments on transformers");
  if (!o.resample.empty() && (e.baseline() || !o.mask.empty() || !o.landmarks.empty() || o.markers || o.points ||
                              o.fitIterations || o.contextSize || o.contextRadius > 0))
    throw ParameterError("{resample} takes a transformer and every new point (no other input or decoding option)");
  if (!o.encoderSet.empty() && !e.baseline())
    throw ParameterError("{encoderSet} is for the baselines (a transformer always sees its own encoder set)");
  if (!o.encoderSet.empty() && (!o.landmarks.empty() || o.markers || o.points || !o.resample.empty()))
    throw ParameterError("{encoderSet} replaces the vertices the baseline sees; it takes {mask} only (not {landmarks}, "
                         "{markers}, {points} or {resample})");
  if (e.linear) {
    e.lin = io::readLinearShapeModel(o.model);
    e.m.canonical.vertices = e.lin.neutral;
    e.m.canonical.faces = e.lin.faces;
    e.mm = millimetresPerUnit(e.lin.units);
  } else if (e.implicit) {
    e.imp = readImplicitModel(o.model);
    e.m.canonical = e.imp->canonical;
    e.mm = millimetresPerUnit(e.imp->net.config.units);
  } else {
    e.m = io::loadModel(o.model);
    e.mm = millimetresPerUnit(e.m.config().units);
    if (!o.perturb.empty()) e.m.canonical.vertices = perturbedCanonical(e.m, o.perturb);
  }
  return e;
}

/// --resample: the new points of a mesh of the canonical topology.
struct Resampling {
  std::optional<geometry::Subdivision> subdivision;
  std::optional<geometry::SurfaceSamples> samples;
  const io::Faces* faces = nullptr;
  explicit operator bool() const { return subdivision || samples; }
  Mat<float> apply(const Mat<float>& vertices) const {
    return subdivision ? subdivision->apply(vertices) : geometry::samplePositions(vertices, *faces, *samples);
  }
};

Resampling resamplingOf(const std::string& spec, const io::Mesh& canonical) {
  Resampling r;
  r.faces = &canonical.faces;
  if (spec.empty()) return r;
  if (spec == "subdivide") {
    r.subdivision = geometry::Subdivision::ofLevels(canonical.faces, canonical.vertices.rows(), 1);
  } else if (spec.rfind("poisson=", 0) == 0) {
    char* end = nullptr;
    const long n = std::strtol(spec.c_str() + 8, &end, 10);
    if (!end || *end || n < 1) throw ParameterError("{resample}: poisson=N needs a positive count");
    r.samples = geometry::poissonDiskSamples(canonical.vertices, canonical.faces, Index(n), 0x7e5a);
  } else {
    throw ParameterError("{resample} must be subdivide or poisson=N (not '" + spec + "')");
  }
  return r;
}

/// The manifest's scans of the split, at most o.limit of them evenly spread.
std::vector<const io::ManifestScan*> selectedScans(const io::Manifest& man, const EvaluateOptions& o) {
  std::vector<const io::ManifestScan*> scans;
  for (const io::ManifestScan& s : man.scans)
    if (o.split == "all" || s.split == o.split) scans.push_back(&s);
  if (scans.empty()) throw ValueError(o.manifest + ": no scans in split '" + o.split + "'");
  if (o.limit > 0 && size_t(o.limit) < scans.size()) {
    std::vector<const io::ManifestScan*> some;
    for (size_t i = 0; i < size_t(o.limit); ++i) some.push_back(scans[i * scans.size() / size_t(o.limit)]);
    scans = some;
  }
  return scans;
}

/// --context-radius: random probe vertices, each with the canonical vertices within the radius.
struct ContextProbes {
  std::vector<std::pair<Index, std::vector<Index>>> neighbourhoods;  ///< probe -> its context
  double meanPoints = 0;
};

ContextProbes contextProbes(const Mat<float>& canonical, double radius, long probes) {
  ContextProbes c;
  if (radius <= 0) return c;
  const Index V = canonical.rows();
  Rng rng(0x9b0be);
  std::vector<Index> order(static_cast<size_t>(V));
  std::iota(order.begin(), order.end(), Index(0));
  shuffle(order, rng);
  const double r2 = radius * radius;
  for (Index p = 0; p < std::min<Index>(Index(probes), V); ++p) {
    const Index probe = order[size_t(p)];
    std::vector<Index> near;
    for (Index v = 0; v < V; ++v)
      if ((canonical.row(v) - canonical.row(probe)).squaredNorm() <= r2) near.push_back(v);
    c.meanPoints += double(near.size());
    c.neighbourhoods.emplace_back(probe, std::move(near));
  }
  c.meanPoints /= double(c.neighbourhoods.size());
  return c;
}

/// Where a baseline is fitted: the seen vertices (masked, landmarks), or with --encoder-set
/// where a transformer's encoder looks (its samples, within the mask). Empty for a transformer.
std::vector<SurfacePoint> baselinePoints(const EvaluateOptions& o, const EvaluatedModel& e, const EncoderSelection& sel) {
  std::vector<SurfacePoint> points;
  const io::Mesh& canonical = e.m.canonical;
  const Index V = canonical.vertices.rows();
  if (!o.encoderSet.empty()) {
    const io::Model set = io::loadModel(o.encoderSet);
    if (set.canonical.vertices.rows() != V || set.canonical.faces.rows() != canonical.faces.rows() ||
        set.canonical.faces != canonical.faces)
      throw ShapeError(o.encoderSet + ": its canonical (" + std::to_string(set.canonical.vertices.rows()) +
                       " vertices, " + std::to_string(set.canonical.faces.rows()) +
                       " triangles) is not the topology of " + o.model + " (" + std::to_string(V) + " vertices, " +
                       std::to_string(canonical.faces.rows()) + " triangles)");
    return encoderPoints(set, sel.keep.empty() ? nullptr : &sel.keep, o.encoderSet);
  }
  if (!e.baseline()) return points;
  for (Index v : sel.vertices) points.push_back(SurfacePoint::atVertex(v));
  for (Index v = 0; sel.vertices.empty() && v < V; ++v)
    if (sel.keep.empty() || sel.keep[size_t(v)]) points.push_back(SurfacePoint::atVertex(v));
  return points;
}

/// The errors (mm) of every scan as they come: the overall statistics, a JSON row per scan,
/// the per-vertex sums, the worst scan, and with a mask the visible and hidden means.
struct ErrorTally {
  std::vector<float> errors;  ///< mm, every measured point of every scan
  std::vector<double> vertexSum;
  std::vector<float> worstScan;
  double worstMean = -1;
  std::string worstPath;
  nlohmann::json rows = nlohmann::json::array();
  double visibleSum = 0, hiddenSum = 0, visibleCount = 0, hiddenCount = 0;

  explicit ErrorTally(Index vertices) : vertexSum(static_cast<size_t>(vertices), 0.0) {}
  /// e: the scan's errors; perVertex: e holds every canonical vertex (keep: the mask, or empty).
  void add(const io::ManifestScan& s, const Eigen::VectorXf& e, bool perVertex, const std::vector<char>& keep) {
    for (Index v = 0; !keep.empty() && perVertex && v < e.size(); ++v) {
      (keep[size_t(v)] ? visibleSum : hiddenSum) += e[v];
      (keep[size_t(v)] ? visibleCount : hiddenCount) += 1;
    }
    double sum = 0, sq = 0, worst = 0;
    for (Index k = 0; k < e.size(); ++k) {
      sum += e[k];
      sq += double(e[k]) * e[k];
      worst = std::max(worst, double(e[k]));
    }
    errors.insert(errors.end(), e.data(), e.data() + e.size());
    const double n = double(e.size());
    for (Index v = 0; perVertex && v < e.size(); ++v) vertexSum[size_t(v)] += e[v];
    if (sum / n > worstMean) {
      worstMean = sum / n;
      worstScan.assign(e.data(), e.data() + e.size());
      worstPath = s.path;
    }
    std::vector<float> values(e.data(), e.data() + e.size());
    const auto at = [&](double q) { return quantile(values, q); };
    rows.push_back({{"path", s.path}, {"subject", s.subject}, {"expression", s.expression}, {"split", s.split},
                    {"mean_mm", sum / n}, {"median_mm", at(0.5)}, {"p95_mm", at(0.95)},
                    {"std_mm", std::sqrt(std::max(0.0, sq / n - (sum / n) * (sum / n)))},
                    {"rms_mm", std::sqrt(sq / n)}, {"max_mm", worst}});
  }
  /// The statistics over every error.
  void fill(EvaluateResult& r) const {
    r.vertices = errors.size();
    double sum = 0, sq = 0;
    for (float v : errors) {
      sum += v;
      sq += double(v) * v;
    }
    const double n = double(errors.size());
    r.meanMm = sum / n;
    r.stdMm = std::sqrt(std::max(0.0, sq / n - r.meanMm * r.meanMm));
    std::vector<float> values = errors;
    r.medianMm = quantile(values, 0.5);
    r.p95Mm = quantile(values, 0.95);
    r.maxMm = double(*std::max_element(errors.begin(), errors.end()));
    if (visibleCount > 0) r.visibleMeanMm = visibleSum / visibleCount;
    if (hiddenCount > 0) r.hiddenMeanMm = hiddenSum / hiddenCount;
  }
};

/// --error-map: PREFIX.mean and PREFIX.worst, each a coloured PLY and a PNG with a colour bar.
void writeErrorMaps(const EvaluateOptions& o, const io::Mesh& canonical, const ErrorTally& t, size_t scans) {
  const Index V = canonical.vertices.rows();
  std::vector<float> mean(static_cast<size_t>(V));
  for (Index v = 0; v < V; ++v) mean[size_t(v)] = float(t.vertexSum[size_t(v)] / double(scans));
  std::vector<float> values = mean;
  const double top = o.maxError > 0 ? o.maxError : std::max(quantile(values, 0.95), 1e-9);
  auto write = [&](const std::string& tag, const std::vector<float>& err, const std::string& what) {
    const std::vector<uint8_t> rgb = errorColours(err, top);
    const std::string ply = o.errorMap + "." + tag + ".ply", png = o.errorMap + "." + tag + ".png";
    io::writePly(ply, canonical, &rgb);
    ColourBar bar;
    bar.max = top;
    bar.missKey = false;
    const Image im = renderErrorMap(canonical, rgb, 1024, 768, bar);
    char range[160];
    std::snprintf(range, sizeof range, "0 .. %.4g mm (bottom .. top of the bar)", top);
    io::writePng(png, im.width, im.height, im.rgb, {{"Title", what}, {"Comment", range}});
    o.summary.say("evaluate: %s -> %s, %s (colour bar %s)", what.c_str(), ply.c_str(), png.c_str(), range);
  };
  write("mean", mean, "per-vertex error averaged over " + std::to_string(scans) + " scans");
  write("worst", t.worstScan, "per-vertex error of the worst scan, " + t.worstPath);
}

}  // namespace

EvaluateResult runEvaluate(const EvaluateOptions& o) {
  checkEvaluateOptions(o);
  EvaluatedModel em = loadEvaluatedModel(o);
  const io::Model& m = em.m;
  const io::Manifest man = io::readManifest(o.manifest);
  const Resampling resampling = resamplingOf(o.resample, m.canonical);  // topology transfer
  const double toModel = millimetresPerUnit(man.units) / em.mm;  // manifest units -> model units
  const std::vector<const io::ManifestScan*> scans = selectedScans(man, o);
  const Index V = m.canonical.vertices.rows();
  const ContextProbes context = contextProbes(m.canonical.vertices, o.contextRadius, o.probes);
  const EncoderSelection sel =
      encoderSelection(o.mask, o.landmarks, o.markers, o.markerSeed, o.points, o.pointsSeed, V);
  const std::vector<SurfacePoint> fitAt = baselinePoints(o, em, sel);
  ChunkOptions chunk;
  chunk.chunk = o.chunk;
  std::unique_ptr<Reconstructor> reconstruct;
  if (em.linear)
    reconstruct = std::make_unique<LinearReconstructor>(em.lin, m.canonical.vertices, fitAt);
  else if (em.implicit)
    reconstruct = std::make_unique<ImplicitReconstructor>(*em.imp, m.canonical.vertices, fitAt, o.fitIterations);
  else
    reconstruct = std::make_unique<TransformerReconstructor>(m, sel, o, context.neighbourhoods, chunk);
  const float mm = float(em.mm);
  double tokens = 0;
  Workspace<float> ws;
  ErrorTally tally(V);
  const auto t0 = std::chrono::steady_clock::now();
  for (size_t i = 0; i < scans.size(); ++i) {
    const io::ManifestScan& s = *scans[i];
    io::Mesh mesh = io::readMesh(s.resolved);
    mesh.vertices *= float(toModel);
    if (mesh.vertices.rows() != V)
      throw ShapeError(s.resolved + ": " + std::to_string(mesh.vertices.rows()) + " vertices, the model's canonical has " +
                       std::to_string(V));
    Eigen::VectorXf e;  // this scan's errors (mm): at every vertex, or at the probes or the new points
    if (resampling) {  // another topology: encode all its points, decode them, measure there
      const Mat<float> Pc = resampling.apply(m.canonical.vertices), Pt = resampling.apply(mesh.vertices);
      tokens += double(Pc.rows());
      PointSet in{Pc, Mat<float>(Pt - Pc), {}};
      if (m.linear) in.at = canonicalLocations(m, Pc, nullptr, s.resolved + ": resampled point");
      const RowVec<float> z = encodeCode(m, in, nullptr, chunk, &ws);
      const Mat<float> d = decodeOffsets(m, DecoderCodes<float>::global(z), Pc, chunk, &ws, &in.at);
      if (!d.allFinite()) throw ValueError(o.model + ": non-finite offsets decoding " + s.resolved);
      e = (Pc + d - Pt).rowwise().norm() * mm;
    } else if (o.contextRadius > 0) {
      const Mat<float> off = reconstruct->offsets(mesh, i, s.resolved);
      e.resize(Index(context.neighbourhoods.size()));
      Index k = 0;
      for (const auto& [probe, near] : context.neighbourhoods) {
        if (!off.row(probe).allFinite()) throw ValueError(o.model + ": non-finite offsets decoding " + s.resolved);
        e[k++] = (m.canonical.vertices.row(probe) + off.row(probe) - mesh.vertices.row(probe)).norm() * mm;
      }
    } else {
      const Mat<float> off = reconstruct->offsets(mesh, i, s.resolved);
      if (!off.allFinite()) throw ValueError(o.model + ": non-finite offsets decoding " + s.resolved);
      e = (m.canonical.vertices + off - mesh.vertices).rowwise().norm() * mm;
    }
    tally.add(s, e, o.contextRadius <= 0 && !resampling, sel.keep);
    if ((i + 1) % 50 == 0 || i + 1 == scans.size()) {
      const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      o.report.say("evaluate: %zu/%zu scans (%.1f scans/s)", i + 1, scans.size(), double(i + 1) / el);
    }
  }
  EvaluateResult r;
  r.scans = scans.size();
  tally.fill(r);
  tokens += reconstruct->tokens;
  r.encoderPoints = tokens / double(scans.size());
  r.fitSecondsPerScan = reconstruct->fitSeconds / double(scans.size());
  o.summary.say("evaluate: %zu scans (%s), %zu vertices: mean %.4f mm, median %.4f mm, std %.4f mm, p95 %.4f mm, "
              "max %.4f mm; %.0f encoder points",
              r.scans, o.split.c_str(), r.vertices, r.meanMm, r.medianMm, r.stdMm, r.p95Mm, r.maxMm, r.encoderPoints);
  if (tally.visibleCount > 0)
    o.summary.say("evaluate: masked-in (visible) vertices mean %.4f mm, the others (completed) %.4f mm",
                r.visibleMeanMm, r.hiddenMeanMm);
  if (o.fitIterations > 0 || em.implicit)
    o.summary.say("evaluate: %sfit of %ld iterations: %.2f s per scan", em.implicit ? "implicit model: code " : "",
                o.fitIterations > 0 ? o.fitIterations : ImplicitFitOptions{}.iterations, r.fitSecondsPerScan);
  if (o.contextRadius > 0)
    o.summary.say("evaluate: spatial context of radius %.4g %s: %zu probes per scan, %.0f context points each on "
                "average", o.contextRadius, m.config().units.c_str(), context.neighbourhoods.size(), context.meanPoints);
  if (!o.perturb.empty()) o.summary.say("evaluate: canonical perturbed by %s", o.perturb.c_str());
  if (!o.encoderSet.empty())
    o.summary.say("evaluate: the baseline fitted at the %zu encoder points of %s", fitAt.size(),
                o.encoderSet.c_str());
  if (!o.resample.empty())
    o.summary.say("evaluate: scans resampled (%s) to %.0f points each, encoded and decoded there", o.resample.c_str(),
                tokens / double(scans.size()));
  if (!o.errorMap.empty()) writeErrorMaps(o, m.canonical, tally, scans.size());
  if (!o.json.empty()) {
    nlohmann::json out{{"model", o.model},        {"manifest", o.manifest}, {"split", o.split},
                       {"scans", r.scans},        {"vertices", r.vertices}, {"mean_mm", r.meanMm},
                       {"median_mm", r.medianMm}, {"std_mm", r.stdMm},      {"p95_mm", r.p95Mm},
                       {"max_mm", r.maxMm},       {"encoder_points", r.encoderPoints},
                       {"per_scan", tally.rows}};
    if (tally.visibleCount > 0) {
      out["visible_mean_mm"] = r.visibleMeanMm;
      out["hidden_mean_mm"] = r.hiddenMeanMm;
    }
    if (o.fitIterations > 0 || em.implicit) out["fit_seconds_per_scan"] = r.fitSecondsPerScan;
    if (o.contextSize > 0) out["context_size"] = o.contextSize;
    if (o.contextRadius > 0) {
      out["context_radius"] = o.contextRadius;
      out["probes"] = context.neighbourhoods.size();
      out["context_points"] = context.meanPoints;
    }
    if (!o.perturb.empty()) out["perturb"] = o.perturb;
    if (!o.resample.empty()) out["resample"] = o.resample;
    if (!o.encoderSet.empty()) out["encoder_set"] = o.encoderSet;
    const std::string text = out.dump(1) + "\n";
    io::AtomicFile f(o.json);
    f.write(text.data(), text.size());
    f.commit();
  }
  return r;
}

namespace {

/// The generator of a synth manifest (the face model) as the swap check uses it.
struct SwapGenerator {
  std::string path;
  io::LinearShapeModel face;
  std::vector<char> still;  ///< the vertices that no blendshape moves
  double stillCount = 0;
  double toModel = 1;       ///< face model units -> model units

  /// A scan's blend weights in the face model's order.
  std::vector<double> blend(const io::ManifestScan& s, const std::string& manifest) const {
    std::vector<double> b(face.expressionNames.size(), 0.0);
    for (const auto& [name, value] : s.blendweights) {
      const auto it = std::find(face.expressionNames.begin(), face.expressionNames.end(), name);
      if (it == face.expressionNames.end())
        throw ValueError(manifest + ": blend weight '" + name + "' of " + s.path + " is not in " + path);
      b[size_t(it - face.expressionNames.begin())] = value;
    }
    return b;
  }
  /// The generator's mesh for identity coefficients `identity` and scan `expression`'s blend weights (model units).
  Mat<float> mesh(const std::vector<double>& identity, const io::ManifestScan& expression,
                  const std::string& manifest) const {
    return face.evaluate(identity, blend(expression, manifest)) * float(toModel);
  }
};

SwapGenerator swapGenerator(const EvaluateOptions& o, const io::Model& m, double modelMm) {
  SwapGenerator g;
  g.path = o.faceModel.empty() ? bundledFaceModel() : o.faceModel;
  g.face = io::readLinearShapeModel(g.path);
  if (g.face.neutral.rows() != m.canonical.vertices.rows())
    throw ShapeError(g.path + ": " + std::to_string(g.face.neutral.rows()) + " vertices, the model's canonical has " +
                     std::to_string(m.canonical.vertices.rows()));
  g.toModel = millimetresPerUnit(g.face.units) / modelMm;
  const Index V = g.face.neutral.rows();
  g.still.assign(size_t(V), 1);
  for (Index j = 0; j < g.face.expression.rows(); ++j)
    for (Index v = 0; v < V; ++v)
      for (int k = 0; k < 3; ++k)
        if (g.face.expression(j, 3 * v + k) != 0.0f) g.still[size_t(v)] = 0;
  g.stillCount = double(std::count(g.still.begin(), g.still.end(), char(1)));
  return g;
}

/// A scan's blend weights in the model's expression order.
RowVec<float> modelBlendweights(const io::Model& m, const io::ManifestScan& s, const std::string& manifest) {
  RowVec<float> e = RowVec<float>::Zero(m.config().expressionInputs);
  for (const auto& [name, value] : s.blendweights) {
    const auto it = std::find(m.expressionNames.begin(), m.expressionNames.end(), name);
    if (it == m.expressionNames.end())
      throw ValueError(manifest + ": blend weight '" + name + "' of " + s.path + " is not one of the model's");
    e[Index(it - m.expressionNames.begin())] = float(value);
  }
  return e;
}

/// The swap check's inputs: the model, the manifest's scans (model units) and the engine's buffers.
struct SwapContext {
  const EvaluateOptions& o;
  const io::Model& m;
  const io::Manifest& man;
  double modelMm = 1;
  int identitySize = 0;
  ChunkOptions chunk;
  Workspace<float> ws;

  io::Mesh readScan(const io::ManifestScan& s) const {
    io::Mesh mesh = io::readMesh(s.resolved);
    mesh.vertices *= float(millimetresPerUnit(man.units) / modelMm);
    return mesh;
  }
  static std::string subjectOf(const io::ManifestScan& s) { return s.subject.empty() ? s.resolved : s.subject; }
  bool inSplit(const io::ManifestScan& s) const { return o.split == "all" || s.split == o.split; }
  RowVec<float> encodeScan(const io::Mesh& mesh, const std::string& path) {
    const PointSet in = selectEncoderInput(m, mesh.vertices, EncoderSelection{}, path);
    return encode(m.params, in.positions, in.offsets, chunk, &ws);
  }
  RowVec<float> code(const RowVec<float>& identity, const io::ManifestScan& s) const {
    return disentangledCode(m.params, identity, modelBlendweights(m, s, o.manifest));
  }
};

/// --pool-identity: the mean identity part over each subject's scans in the split (not only --limit's).
std::map<std::string, std::pair<RowVec<float>, size_t>> pooledIdentities(SwapContext& x) {
  std::map<std::string, std::pair<RowVec<float>, size_t>> pooled;
  for (const io::ManifestScan& s : x.man.scans) {
    if (!x.inSplit(s)) continue;
    const RowVec<float> id = x.encodeScan(x.readScan(s), s.resolved).head(x.identitySize);
    auto [it, fresh] = pooled.try_emplace(SwapContext::subjectOf(s), id, size_t(1));
    if (!fresh) {
      it->second.first += id;
      ++it->second.second;
    }
  }
  for (auto& [subject, sum] : pooled) sum.first /= float(sum.second);
  return pooled;
}

/// --fit N: A's identity refined on A's vertices (or with --fit-subject jointly on every scan of
/// A's subject in the split, each at its own blend weights), the expression held; returns the
/// codes, with the fit's time and the scans fitted added to `seconds` and `subjectScans`.
DecoderCodes<float> fitIdentity(SwapContext& x, const io::ManifestScan& a, const io::Mesh& mesh,
                                const RowVec<float>& identity, DecoderCodes<float> codes, double& seconds,
                                double& subjectScans) {
  const EvaluateOptions& o = x.o;
  const io::Model& m = x.m;
  FitOptions fo;
  fo.iterations = o.fitIterations;
  fo.points = 0;  // every vertex
  fo.chunk = x.chunk;
  fo.fixedTail = m.config().codeSize - x.identitySize;
  fo.localPrior = o.localPrior;
  FitResult fit;
  if (o.fitSubject) {  // A first
    std::vector<Mat<float>> targets{mesh.vertices - m.canonical.vertices};
    std::vector<RowVec<float>> tails{codes.tables[0].row(0).tail(fo.fixedTail)};
    for (const io::ManifestScan& s : x.man.scans) {
      if (!x.inSplit(s) || &s == &a || SwapContext::subjectOf(s) != SwapContext::subjectOf(a)) continue;
      if (s.blendweights.empty())
        throw ParameterError(o.manifest + ": " + s.path + " has no blend weights ({fitSubject} fits at them)");
      targets.push_back(x.readScan(s).vertices - m.canonical.vertices);
      tails.push_back(x.code(identity, s).tail(fo.fixedTail));
    }
    subjectScans += double(targets.size());
    fit = fitCodesJointly(m.params, codes.tables[0].row(0), m.canonical.vertices, targets, tails, fo, nullptr,
                          o.fitPerVertex);
  } else {
    fit = fitCodes(m.params, codes.tables[0].row(0), m.canonical.vertices, mesh.vertices - m.canonical.vertices, fo,
                   nullptr, o.fitPerVertex);
  }
  seconds += fit.seconds;
  return std::move(fit.codes);
}

/// What the swap check measures, pair by pair.
struct SwapTally {
  std::vector<float> errors, transferErrors, heldErrors;
  double staticSum = 0, shiftSum = 0, ownSum = 0, changeSum = 0, transferEncodedSum = 0, poolSum = 0;
  double heldStaticSum = 0, heldTransferSum = 0, fitSeconds = 0, subjectScans = 0;
};

/// One pair: A decoded with B's expression against the generator's (identity A, expression B).
void measurePair(SwapContext& x, const SwapGenerator& g, const Eigen::VectorXf& holdW,
                 const std::map<std::string, std::pair<RowVec<float>, size_t>>& pooled, const io::ManifestScan& a,
                 const io::ManifestScan& b, SwapTally& t) {
  const EvaluateOptions& o = x.o;
  const io::Model& m = x.m;
  const int Cid = x.identitySize, Cexp = m.config().codeSize - Cid;
  const double mm = x.modelMm;
  const Mat<float>& canonical = m.canonical.vertices;
  const io::Mesh mesh = x.readScan(a);
  // the generator must reproduce scan A from its own coefficients, or the check means nothing
  const Mat<float> own = g.mesh(a.identityCoefficients, a, o.manifest);
  if (own.rows() != mesh.vertices.rows() || (own - mesh.vertices).cwiseAbs().maxCoeff() > 1e-3f / float(mm))
    throw ValueError(a.resolved + ": the manifest's coefficients do not reproduce this scan with " + g.path);
  const RowVec<float> z = x.encodeScan(mesh, a.resolved);
  const RowVec<float> id0 = o.poolIdentity ? pooled.at(SwapContext::subjectOf(a)).first : RowVec<float>(z.head(Cid));
  t.poolSum += o.poolIdentity ? double(pooled.at(SwapContext::subjectOf(a)).second) : 1.0;
  // A's codes with A's expression: one global code, or (--fit-per-vertex) one per vertex
  DecoderCodes<float> codesA = DecoderCodes<float>::global(x.code(id0, a));
  if (o.fitIterations > 0) codesA = fitIdentity(x, a, mesh, id0, std::move(codesA), t.fitSeconds, t.subjectScans);
  // the same codes with another expression part
  auto withExpression = [&](RowVec<float> expression) {
    DecoderCodes<float> c = codesA;
    for (Mat<float>& table : c.tables) table.rightCols(expression.size()).rowwise() = expression;
    return c;
  };
  const Mat<float> swapped =
      canonical + decode(m.params, withExpression(x.code(id0, b).tail(Cexp)), canonical, x.chunk, &x.ws);
  const Mat<float> kept = canonical + decode(m.params, codesA, canonical, x.chunk, &x.ws);
  const Mat<float> truth = g.mesh(a.identityCoefficients, b, o.manifest);
  const Eigen::VectorXf e = (swapped - truth).rowwise().norm() * float(mm);
  t.errors.insert(t.errors.end(), e.data(), e.data() + e.size());
  const Eigen::VectorXf et = (mesh.vertices + (swapped - kept) - truth).rowwise().norm() * float(mm);
  t.transferErrors.insert(t.transferErrors.end(), et.data(), et.data() + et.size());
  {  // A's weights unknown: its own decode from the encoder's expression estimate
    const Mat<float> keptEncoded = canonical + decode(m.params, withExpression(z.tail(Cexp)), canonical, x.chunk, &x.ws);
    t.transferEncodedSum += double((mesh.vertices + (swapped - keptEncoded) - truth).rowwise().norm().mean()) * mm;
  }
  t.ownSum += double((kept - mesh.vertices).rowwise().norm().mean()) * mm;
  t.changeSum += double((truth - mesh.vertices).rowwise().norm().mean()) * mm;
  Eigen::RowVector3d shift = Eigen::RowVector3d::Zero();  // the static vertices' common translation
  const Index V = canonical.rows();
  for (Index v = 0; v < V; ++v)
    if (g.still[size_t(v)]) {
      t.staticSum += double((swapped.row(v) - kept.row(v)).norm()) * mm;
      shift += (swapped.row(v) - kept.row(v)).cast<double>();
    }
  if (g.stillCount > 0) t.shiftSum += (shift / g.stillCount).norm() * mm;
  if (holdW.size()) {
    const Mat<float> held = holdStatic(kept, swapped, holdW);
    const Eigen::VectorXf eh = (held - truth).rowwise().norm() * float(mm);
    t.heldErrors.insert(t.heldErrors.end(), eh.data(), eh.data() + eh.size());
    t.heldTransferSum += double((mesh.vertices + (held - kept) - truth).rowwise().norm().mean()) * mm;
    for (Index v = 0; v < V; ++v)
      if (g.still[size_t(v)]) t.heldStaticSum += double((held.row(v) - kept.row(v)).norm()) * mm;
  }
}

/// The result lines of the swap check (on options.summary).
void reportSwap(const EvaluateOptions& o, const SwapResult& r, double subjectScans, double threshold,
                const std::string& units) {
  char pooledText[96];
  std::snprintf(pooledText, sizeof pooledText, "identity of A pooled over its subject's scans (%.1f on average)",
                r.pooledScans);
  char subjectText[96];
  std::snprintf(subjectText, sizeof subjectText, ", jointly to its subject's %.1f scans on average", subjectScans);
  char priorText[48];
  std::snprintf(priorText, sizeof priorText, ", local prior %g", o.localPrior);
  const std::string fitted = "fitted to A (" + std::to_string(o.fitIterations) + " iterations" +
                             (o.fitPerVertex ? ", then per vertex" : "") +
                             (o.localPrior > 0 ? priorText : "") + (o.fitSubject ? subjectText : "") + ")";
  const std::string how = o.poolIdentity ? std::string(pooledText) + (o.fitIterations > 0 ? ", then " + fitted : "")
                          : o.fitIterations > 0 ? "identity " + fitted
                                                : "identity of A";
  o.summary.say("evaluate: expression swap, %zu pairs (%s): %s + blend weights of B vs the generator's "
              "(identity A, expression B): mean %.4f mm, median %.4f mm, p95 %.4f mm",
              r.pairs, o.split.c_str(), how.c_str(), r.meanMm, r.medianMm, r.p95Mm);
  o.summary.say("evaluate: A itself (its identity + its own blend weights) is decoded within %.4f mm of its scan",
              r.ownMeanMm);
  o.summary.say("evaluate: transferred onto A's scan (A + the decoded change from A's blend weights to B's): mean %.4f "
              "mm, median %.4f mm, p95 %.4f mm (the generator moves A by %.4f mm on average)",
              r.transferMeanMm, r.transferMedianMm, r.transferP95Mm, r.changeMeanMm);
  o.summary.say("evaluate: the same with A's blend weights unknown (A's own decode from the encoder's expression "
              "part): mean %.4f mm",
              r.transferEncodedMeanMm);
  if (o.fitIterations > 0) o.summary.say("evaluate: the identity fit took %.2f s per scan", r.fitSecondsPerScan);
  o.summary.say("evaluate: the %zu vertices no blendshape moves moved %.4f mm on average under the swap (their "
              "common translation: %.4f mm)",
              r.staticVertices, r.staticMoveMm, r.staticShiftMm);
  if (r.held)
    o.summary.say("evaluate: held to the model's expression support (--hold-static, threshold %.4g %s): swap mean "
                "%.4f mm, median %.4f mm, p95 %.4f mm; transfer onto A's scan %.4f mm; the static vertices moved "
                "%.4f mm",
                threshold, units.c_str(), r.heldMeanMm, r.heldMedianMm, r.heldP95Mm, r.heldTransferMeanMm,
                r.heldStaticMoveMm);
}

void writeSwapJson(const EvaluateOptions& o, const SwapResult& r, double subjectScans, double threshold) {
  nlohmann::json j{{"model", o.model},
                   {"manifest", o.manifest},
                   {"split", o.split},
                   {"pairs", r.pairs},
                   {"swap_mean_mm", r.meanMm},
                   {"swap_median_mm", r.medianMm},
                   {"swap_p95_mm", r.p95Mm},
                   {"static_vertices", r.staticVertices},
                   {"static_move_mm", r.staticMoveMm},
                   {"static_shift_mm", r.staticShiftMm},
                   {"own_mean_mm", r.ownMeanMm},
                   {"transfer_mean_mm", r.transferMeanMm},
                   {"transfer_median_mm", r.transferMedianMm},
                   {"transfer_p95_mm", r.transferP95Mm},
                   {"transfer_encoded_mean_mm", r.transferEncodedMeanMm},
                   {"pooled_scans", r.pooledScans},
                   {"change_mean_mm", r.changeMeanMm},
                   {"fit_iterations", o.fitIterations},
                   {"fit_per_vertex", o.fitPerVertex},
                   {"local_prior", o.localPrior},
                   {"fit_subject_scans", o.fitSubject ? subjectScans : 1.0}};
  if (o.fitIterations > 0) j["fit_seconds_per_scan"] = r.fitSecondsPerScan;
  if (r.held) {
    j["held_swap_mean_mm"] = r.heldMeanMm;
    j["held_swap_median_mm"] = r.heldMedianMm;
    j["held_swap_p95_mm"] = r.heldP95Mm;
    j["held_static_move_mm"] = r.heldStaticMoveMm;
    j["held_transfer_mean_mm"] = r.heldTransferMeanMm;
    j["static_threshold"] = threshold;
  }
  const std::string text = j.dump(1) + "\n";
  io::AtomicFile f(o.json);
  f.write(text.data(), text.size());
  f.commit();
}

}  // namespace

SwapResult runExpressionSwap(const EvaluateOptions& o) {
  checkEvaluateOptions(o);
  if (!o.mask.empty() || !o.landmarks.empty() || o.markers || o.points || o.contextSize || !o.encoderSet.empty())
    throw ParameterError("{swapExpressions} takes the whole encoder set (no {mask}, {landmarks}, {markers}, {points}, "
                     "{contextSize} or {encoderSet})");
  const io::Model m = io::loadModel(o.model);
  if (!m.config().disentangled())
    throw ParameterError(o.model + ": {swapExpressions} needs a disentangled model (train {disentangle})");
  const io::Manifest man = io::readManifest(o.manifest);
  SwapContext x{o, m, man, millimetresPerUnit(m.config().units), m.config().identityCodeSize, {}, {}};
  x.chunk.chunk = o.chunk;
  const SwapGenerator g = swapGenerator(o, m, x.modelMm);
  const std::vector<const io::ManifestScan*> scans = selectedScans(man, o);
  if (scans.size() < 2) throw ParameterError(o.manifest + ": {swapExpressions} needs at least two scans in the split");
  for (const io::ManifestScan* s : scans)
    if (s->identityCoefficients.empty())
      throw ValueError(o.manifest + ": " + s->path + " has no identity_coefficients (synth ict writes them)");
  // --hold-static's weights at the canonical vertices, when the model has an expression support
  const double threshold = o.staticThreshold > 0 ? o.staticThreshold : defaultStaticThreshold(m);
  if (o.staticThreshold > 0 && m.expressionSupport.empty())
    throw ParameterError(o.model + ": {staticThreshold}: the model has no expression support (expression-support adds one)");
  const Eigen::VectorXf holdW = m.expressionSupport.empty()
                                    ? Eigen::VectorXf()
                                    : holdWeights(m, m.canonical.vertices, &m.canonical.faces, threshold, o.model);
  const auto pooled = o.poolIdentity ? pooledIdentities(x) : std::map<std::string, std::pair<RowVec<float>, size_t>>{};
  SwapTally t;
  for (size_t i = 0; i < scans.size(); ++i)  // B: half-way round the split (in synth's order another subject)
    measurePair(x, g, holdW, pooled, *scans[i], *scans[(i + scans.size() / 2) % scans.size()], t);
  SwapResult r;
  r.pairs = scans.size();
  const double n = double(scans.size());
  const auto summarise = [](std::vector<float>& v, double& mean, double& median, double& p95) {
    double sum = 0;
    for (float e : v) sum += e;
    mean = sum / double(v.size());
    median = quantile(v, 0.5);
    p95 = quantile(v, 0.95);
  };
  summarise(t.errors, r.meanMm, r.medianMm, r.p95Mm);
  summarise(t.transferErrors, r.transferMeanMm, r.transferMedianMm, r.transferP95Mm);
  if (holdW.size()) {
    r.held = true;
    summarise(t.heldErrors, r.heldMeanMm, r.heldMedianMm, r.heldP95Mm);
    r.heldStaticMoveMm = g.stillCount > 0 ? t.heldStaticSum / (g.stillCount * n) : 0;
    r.heldTransferMeanMm = t.heldTransferSum / n;
  }
  r.staticVertices = size_t(g.stillCount);
  r.staticMoveMm = g.stillCount > 0 ? t.staticSum / (g.stillCount * n) : 0;
  r.staticShiftMm = t.shiftSum / n;
  r.ownMeanMm = t.ownSum / n;
  r.changeMeanMm = t.changeSum / n;
  r.transferEncodedMeanMm = t.transferEncodedSum / n;
  r.fitSecondsPerScan = t.fitSeconds / n;
  r.pooledScans = t.poolSum / n;
  reportSwap(o, r, t.subjectScans / n, threshold, m.config().units);
  if (!o.json.empty()) writeSwapJson(o, r, t.subjectScans / n, threshold);
  return r;
}

}  // namespace st::pipeline
