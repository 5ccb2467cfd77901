#include "pipeline/data/prepare.h"

#include <tbb/parallel_pipeline.h>
#include <tbb/task_arena.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <utility>

#include "geometry/projection.h"
#include "io/dataset_store.h"
#include "io/embree/scene.h"
#include "io/manifest.h"
#include "io/mesh_io.h"
#include "io/ply.h"
#include "model/errors.h"
#include "model/init.h"

namespace st::pipeline {

namespace {

namespace fs = std::filesystem;

/// Removes a half-built store folder unless released.
struct TempDirGuard {
  std::string path;
  bool keep = false;
  ~TempDirGuard() {
    if (!keep) {
      std::error_code ec;
      fs::remove_all(path, ec);
    }
  }
};

struct Progress {
  const Report& report;
  const char* what;
  size_t total;
  std::atomic<size_t> done{0};
  std::chrono::steady_clock::time_point t0 = std::chrono::steady_clock::now();
  void tick() {
    const size_t n = ++done;
    if (n % 250 && n != total) return;
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    report.show(n == total, "prepare: %s %zu / %zu scans (%.0f scans/s)", what, n, total, double(n) / std::max(s, 1e-9));
  }
};

/// Runs produce(i) for i in [0, n) in parallel and consume(i, data) in index
/// order, with at most `inFlight` items between them. Only indices travel
/// through the TBB pipeline; the data waits in `slots`, so an exception that
/// cancels the pipeline frees everything (TBB does not destroy in-flight items).
template <class Produce, class Consume>
void streamScans(size_t n, size_t inFlight, Produce&& produce, Consume&& consume) {
  std::vector<Mat<float>> slots(n);
  std::atomic<size_t> next{0};
  tbb::parallel_pipeline(
      inFlight, tbb::make_filter<void, size_t>(tbb::filter_mode::serial_in_order, [&](tbb::flow_control& fc) -> size_t {
                  const size_t i = next++;
                  if (i >= n) fc.stop();
                  return i;
                }) & tbb::make_filter<size_t, size_t>(tbb::filter_mode::parallel, [&](size_t i) {
                  if (i < n) slots[i] = produce(i);
                  return i;
                }) & tbb::make_filter<size_t, void>(tbb::filter_mode::serial_in_order, [&](size_t i) {
                  if (i >= n) return;
                  consume(i, slots[i]);
                  slots[i] = Mat<float>();
                }));
}

}  // namespace

void runPrepare(const PrepareOptions& o) {
  if (o.canonical != "mean" && o.canonical != "manifest")
    throw ParameterError("{canonical} must be 'mean' or 'manifest' (got '" + o.canonical + "')");
  const io::Manifest man = io::readManifest(o.manifest, true);
  const auto t0 = std::chrono::steady_clock::now();

  // Topologies: the manifest's, or one shared by every scan.
  std::vector<io::StoreTopology> tops;
  std::vector<std::string> topCanonicalFile;
  for (const auto& t : man.topologies) {
    tops.push_back({t.name, 0, {}, {}});
    topCanonicalFile.push_back(t.canonical);
  }
  if (tops.empty()) {
    tops.push_back({"default", 0, {}, {}});
    topCanonicalFile.push_back("");
  }
  const int firstTopology = man.scans[0].topology.empty() ? 0 : man.topologyIndex(man.scans[0].topology);
  std::vector<int> scanTopology;
  for (const auto& s : man.scans)
    scanTopology.push_back(s.topology.empty() ? firstTopology : man.topologyIndex(s.topology));
  // Vertex count and faces of each topology: its canonical mesh, else its first scan.
  std::vector<io::Mesh> reference(tops.size());
  for (size_t t = 0; t < tops.size(); ++t) {
    std::string src = topCanonicalFile[t];
    if (src.empty())
      for (size_t i = 0; i < man.scans.size() && src.empty(); ++i)
        if (scanTopology[i] == int(t)) src = man.scans[i].resolved;
    if (src.empty()) continue;  // a topology no scan uses
    reference[t] = io::readMesh(src);
    tops[t].vertices = reference[t].vertices.rows();
    if (reference[t].faces.rows() == 0)
      throw FormatError(src + ": topology '" + tops[t].name + "' needs faces (give a canonical mesh with faces)");
  }

  // Pass 1: validate every scan, sum the training scans.
  std::vector<Eigen::MatrixXd> sums(tops.size());
  std::vector<long> trainCount(tops.size(), 0);
  for (size_t t = 0; t < tops.size(); ++t) sums[t] = Eigen::MatrixXd::Zero(tops[t].vertices, 3);
  Progress p1{o.report, "checking", man.scans.size()};
  const size_t inFlight = size_t(2 * tbb::this_task_arena::max_concurrency());
  streamScans(
      man.scans.size(), inFlight,
      [&](size_t i) {
        const auto& s = man.scans[i];
        io::Mesh m = io::readMesh(s.resolved);
        const size_t t = size_t(scanTopology[i]);
        if (m.vertices.rows() != tops[t].vertices)
          throw FormatError(s.resolved + ": " + std::to_string(m.vertices.rows()) + " vertices, topology '" +
                            tops[t].name + "' has " + std::to_string(tops[t].vertices) + " (" + man.file + ")");
        return s.split == "train" ? std::move(m.vertices) : Mat<float>();
      },
      // in manifest order, so that the sums (and the canonical) do not depend on scheduling
      [&](size_t i, const Mat<float>& v) {
        if (v.size()) {
          const size_t t = size_t(scanTopology[i]);
          sums[t] += v.cast<double>();
          ++trainCount[t];
        }
        p1.tick();
      });

  // Canonical surfaces.
  for (size_t t = 0; t < tops.size(); ++t) {
    tops[t].canonical.faces = reference[t].faces;
    if (o.canonical == "mean" && trainCount[t] > 0) {
      tops[t].canonical.vertices = (sums[t] / double(trainCount[t])).cast<float>();
    } else if (!topCanonicalFile[t].empty()) {
      tops[t].canonical.vertices = reference[t].vertices;
    } else if (tops[t].vertices > 0) {
      throw ValueError(man.file + ": topology '" + tops[t].name +
                       "' has no training scans to average and no canonical mesh");
    }
    Rng rng(o.seed * 0x9E3779B97F4A7C15ull + t + 1);
    tops[t].permutation.resize(size_t(tops[t].vertices));
    for (Index i = 0; i < tops[t].vertices; ++i) tops[t].permutation[size_t(i)] = int32_t(i);
    shuffle(tops[t].permutation, rng);
  }
  const size_t main = size_t(firstTopology);
  io::StoreNormalisation norm;
  {
    const Mat<float>& c = tops[main].canonical.vertices;
    const Eigen::RowVector3f lo = c.colwise().minCoeff(), hi = c.colwise().maxCoeff();
    for (int k = 0; k < 3; ++k) norm.positionCenter[k] = 0.5 * (double(lo[k]) + double(hi[k]));
    norm.positionScale = std::max(0.5 * double((hi - lo).maxCoeff()), 1e-12);
  }
  // Other topologies live on the main canonical surface: their canonical
  // positions are projected onto it (as map-topology does), so that every
  // topology decodes from one shared canonical space.
  std::vector<double> projection(tops.size(), 0.0);
  if (tops.size() > 1) {
    io::embree::Device device;
    const io::embree::TriangleScene scene(device, tops[main].canonical.vertices, tops[main].canonical.faces);
    for (size_t t = 0; t < tops.size(); ++t) {
      if (t == main || tops[t].vertices == 0) continue;
      const geometry::SurfaceProjection p = geometry::projectOntoSurface(scene, tops[t].canonical.vertices);
      projection[t] = p.max;
      tops[t].canonical.vertices = p.positions(tops[t].canonical.vertices);
      if (projection[t] > geometry::kProjectionLimit * norm.positionScale)
        throw ValueError(man.file + ": topology '" + tops[t].name + "' lies up to " + std::to_string(projection[t]) +
                         " " + man.units + " from the canonical surface of '" + tops[main].name +
                         "': are its scans aligned with the others?");
      o.report.say("prepare: topology '%s' projected onto '%s' (max distance %.4g %s)", tops[t].name.c_str(),
                   tops[main].name.c_str(), projection[t], man.units.c_str());
    }
  }

  // Pass 2: offsets in permuted order, streamed into the store.
  const std::string tmp = o.out + ".tmp." + std::to_string(::getpid());
  TempDirGuard guard{tmp};
  std::error_code ec;
  fs::create_directories(tmp, ec);
  if (ec) throw IoError(tmp + ": cannot create folder (" + ec.message() + ")");
  std::vector<io::StoreScan> scans(man.scans.size());
  std::FILE* data = std::fopen((fs::path(tmp) / "offsets.f32").c_str(), "wb");
  if (!data) throw IoError(tmp + "/offsets.f32: cannot create file");
  std::unique_ptr<std::FILE, int (*)(std::FILE*)> closer(data, std::fclose);
  uint64_t written = 0;
  double sumSq = 0;
  long sumN = 0;
  Progress p2{o.report, "writing", man.scans.size()};
  streamScans(
      man.scans.size(), inFlight,
      [&](size_t i) {
        const size_t t = size_t(scanTopology[i]);
        const io::Mesh m = io::readMesh(man.scans[i].resolved);
        if (m.vertices.rows() != tops[t].vertices)
          throw FormatError(man.scans[i].resolved + ": changed during prepare");
        Mat<float> rows(tops[t].vertices, 3);
        for (Index r = 0; r < tops[t].vertices; ++r) {
          const int32_t v = tops[t].permutation[size_t(r)];
          rows.row(r) = m.vertices.row(v) - tops[t].canonical.vertices.row(v);
        }
        return rows;
      },
      [&](size_t i, const Mat<float>& rows) {
        const auto& s = man.scans[i];
        io::StoreScan& d = scans[i];
        d.path = s.path;
        d.subject = s.subject;
        d.expression = s.expression;
        d.split = s.split;
        d.topology = scanTopology[i];
        d.blendweights = s.blendweights;
        d.identityCoefficients = s.identityCoefficients;
        d.offset = written;
        const size_t bytes = size_t(rows.size()) * sizeof(float);
        d.checksum = io::fnv1a64(rows.data(), bytes);
        if (std::fwrite(rows.data(), 1, bytes, data) != bytes) throw IoError(tmp + "/offsets.f32: write failed");
        written += bytes;
        if (s.split == "train") {
          sumSq += rows.cast<double>().squaredNorm();
          sumN += long(rows.size());
        }
        p2.tick();
      });
  if (std::fflush(data) != 0) throw IoError(tmp + "/offsets.f32: write failed");
  norm.offsetScale = sumN > 0 && sumSq > 0 ? std::sqrt(sumSq / double(sumN)) : 1.0;
  for (size_t t = 0; t < tops.size(); ++t) {
    io::writePly(io::storeCanonicalFile(tmp, t), tops[t].canonical);
    io::AtomicFile f(io::storePermutationFile(tmp, t));
    f.write(tops[t].permutation.data(), tops[t].permutation.size() * sizeof(int32_t));
    f.commit();
  }
  io::writeStoreHeader(tmp, man.units, o.seed, norm, tops, scans, written);

  // Into place: replace an earlier store, never anything else.
  if (fs::exists(o.out)) {
    if (!fs::exists(fs::path(o.out) / "store.json"))
      throw IoError(o.out + ": exists and is not a dataset store; refusing to replace it");
    const std::string old = o.out + ".old." + std::to_string(::getpid());
    fs::rename(o.out, old, ec);
    if (ec) throw IoError(o.out + ": cannot move the old store aside (" + ec.message() + ")");
    fs::rename(tmp, o.out, ec);
    if (ec) {
      fs::rename(old, o.out);
      throw IoError(o.out + ": cannot move the new store into place (" + ec.message() + ")");
    }
    fs::remove_all(old, ec);
  } else {
    fs::rename(tmp, o.out, ec);
    if (ec) throw IoError(o.out + ": cannot move the new store into place (" + ec.message() + ")");
  }
  guard.keep = true;
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  o.report.say("prepare: %zu scans, %zu topolog%s, %.1f MB of offsets -> %s in %.1f s (offset_scale %.4g %s)",
               scans.size(), tops.size(), tops.size() == 1 ? "y" : "ies", double(written) / 1e6, o.out.c_str(), secs,
               norm.offsetScale, man.units.c_str());
}

}  // namespace st::pipeline
