#include "pipeline/baselines.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/QR>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <nlohmann/json.hpp>

#include "io/dataset_store.h"
#include "io/safetensors.h"
#include "model/errors.h"
#include "model/init.h"

namespace st::pipeline {

namespace {

using MatX = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic>;

/// The training scans of topology 0, streamed from the store in batches of
/// rows (scan-major, centred by `mean` when given), for the passes of the SVD.
class ScanStream {
 public:
  ScanStream(const io::DatasetStore& store, std::vector<size_t> scans, Index rows)
      : store_(store), scans_(std::move(scans)), rows_(rows) {
    const size_t perScan = size_t(3 * rows) * sizeof(float);
    batch_ = std::max<size_t>(1, (size_t(64) << 20) / std::max<size_t>(perScan, 1));
  }
  size_t size() const { return scans_.size(); }
  Index dim() const { return 3 * rows_; }
  /// f(batch (b x dim, float), index of its first scan), over all scans in order.
  template <class F>
  void forEachBatch(const Eigen::VectorXd* mean, F&& f) const {
    Mat<float> b;
    for (size_t first = 0; first < scans_.size(); first += batch_) {
      const size_t n = std::min(batch_, scans_.size() - first);
      b.resize(Index(n), dim());
      tbb::parallel_for(size_t(0), n, [&](size_t i) {
        store_.readRows(scans_[first + i], 0, rows_, b.row(Index(i)).data());
        if (mean) b.row(Index(i)) -= mean->transpose().cast<float>();
      });
      f(b, first);
    }
  }

 private:
  const io::DatasetStore& store_;
  std::vector<size_t> scans_;
  Index rows_;
  size_t batch_ = 1;
};

/// Orthonormal basis of the columns of Y (thin Householder QR).
MatX orthonormal(const MatX& Y) {
  Eigen::HouseholderQR<MatX> qr(Y);
  return qr.householderQ() * MatX::Identity(Y.rows(), Y.cols());
}

/// Z (dim x k) = A^T Y (A: the centred scans, n x dim; Y: n x k), in parallel over row blocks of Z.
MatX timesTransposed(const ScanStream& s, const Eigen::VectorXd& mean, const MatX& Y) {
  MatX Z = MatX::Zero(s.dim(), Y.cols());
  s.forEachBatch(&mean, [&](const Mat<float>& b, size_t first) {
    const MatX Yb = Y.middleRows(Index(first), b.rows());
    tbb::parallel_for(tbb::blocked_range<Index>(0, s.dim(), 2048), [&](const tbb::blocked_range<Index>& r) {
      Z.middleRows(r.begin(), Index(r.size())).noalias() +=
          b.middleCols(r.begin(), Index(r.size())).cast<double>().transpose() * Yb;
    });
  });
  return Z;
}

/// Y (n x k) = A Z (Z: dim x k).
MatX times(const ScanStream& s, const Eigen::VectorXd& mean, const MatX& Z) {
  MatX Y(Index(s.size()), Z.cols());
  s.forEachBatch(&mean, [&](const Mat<float>& b, size_t first) {
    tbb::parallel_for(Index(0), b.rows(), [&](Index i) {
      Y.row(Index(first) + i) = b.row(i).cast<double>() * Z;
    });
  });
  return Y;
}

}  // namespace

PcaResult trainPca(const PcaOptions& o) {
  if (o.components < 1) throw ValueError("--components must be at least 1");
  if (o.oversampling < 0 || o.powerIterations < 0) throw ValueError("--oversampling and --power-iterations must be >= 0");
  const io::DatasetStore store(o.data);
  const io::StoreTopology& top = store.topologies()[0];
  std::vector<size_t> train;
  for (size_t s = 0; s < store.scans().size(); ++s)
    if (store.scans()[s].split == "train" && store.scans()[s].topology == 0) train.push_back(s);
  if (train.size() < 2) throw ValueError(o.data + ": PCA needs at least 2 training scans of the first topology");
  const ScanStream stream(store, train, top.vertices);
  const Index n = Index(train.size()), d = stream.dim();
  const Index K = std::min<Index>(o.components, std::min<Index>(n - 1, d));
  const Index k = std::min<Index>(K + o.oversampling, std::min(n, d));
  // pass 1: the mean offset; pass 2: the total variance
  Eigen::VectorXd mean = Eigen::VectorXd::Zero(d);
  stream.forEachBatch(nullptr, [&](const Mat<float>& b, size_t) {
    mean += b.cast<double>().colwise().sum().transpose();
  });
  mean /= double(n);
  double total = 0;
  stream.forEachBatch(&mean, [&](const Mat<float>& b, size_t) { total += b.cast<double>().squaredNorm(); });
  // the range finder: Y = A Omega, then power iterations Y = A (A^T Y), re-orthonormalised
  Rng rng(uint64_t(o.seed) * 0x9E3779B97F4A7C15ull + 0x9ca);
  MatX omega(d, k);
  for (Index i = 0; i < omega.size(); ++i) omega.data()[i] = rng.normal();
  MatX Y = times(stream, mean, omega);
  for (long q = 0; q < o.powerIterations; ++q) Y = times(stream, mean, orthonormal(timesTransposed(stream, mean, orthonormal(Y))));
  const MatX Q = orthonormal(Y);                              // n x k
  const MatX Bt = timesTransposed(stream, mean, Q);           // dim x k = (Q^T A)^T
  Eigen::SelfAdjointEigenSolver<MatX> eig(Bt.transpose() * Bt);  // B B^T = U S^2 U^T (ascending)
  PcaResult r;
  r.scans = train.size();
  io::LinearShapeModel& m = r.model;
  const Index V = top.vertices;
  const Mat<float> canonical = store.canonicalRows(0);
  m.neutral.resize(V, 3);
  m.identity.resize(K, 3 * V);
  m.expression.resize(0, 3 * V);
  m.faces = top.canonical.faces;
  m.units = store.units();
  for (Index rr = 0; rr < V; ++rr)
    for (int c = 0; c < 3; ++c)
      m.neutral(top.permutation[size_t(rr)], c) = canonical(rr, c) + float(mean[3 * rr + c]);
  double explained = 0;
  for (Index j = 0; j < K; ++j) {
    const Index col = k - 1 - j;  // descending
    const double s2 = std::max(0.0, eig.eigenvalues()[col]), s = std::sqrt(s2);
    r.singularValues.push_back(s);
    explained += s2;
    // right singular vector v = B^T u / s, scaled by the standard deviation s / sqrt(n - 1)
    const Eigen::VectorXd v = s > 0 ? Eigen::VectorXd(Bt * eig.eigenvectors().col(col) / s) : Eigen::VectorXd::Zero(d);
    const double sd = s / std::sqrt(double(n - 1));
    for (Index rr = 0; rr < V; ++rr)
      for (int c = 0; c < 3; ++c) m.identity(j, 3 * top.permutation[size_t(rr)] + c) = float(v[3 * rr + c] * sd);
    m.identityNames.push_back("pc" + std::to_string(j));
  }
  r.explainedFraction = total > 0 ? explained / total : 0;
  return r;
}

void runBaselinePca(const PcaOptions& o) {
  if (o.out.empty()) throw ValueError("--out is required");
  const auto t0 = std::chrono::steady_clock::now();
  const PcaResult r = trainPca(o);
  writeLinearShapeModel(o.out, r.model);
  std::fprintf(stderr,
               "baseline pca: %zu training scans, %ld components (%.2f %% of the variance) by randomized SVD "
               "(oversampling %ld, %ld power iterations) -> %s (%.1f s)\n",
               r.scans, long(r.model.identity.rows()), 100 * r.explainedFraction, o.oversampling, o.powerIterations,
               o.out.c_str(), std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
}

Mat<float> linearReconstruct(const io::LinearShapeModel& m, const Mat<float>& target, const std::vector<char>& keep) {
  const Index V = m.neutral.rows();
  if (!keep.empty() && Index(keep.size()) != V) throw ShapeError("linear model: the mask does not match the vertices");
  std::vector<SurfacePoint> points;
  for (Index v = 0; v < V; ++v)
    if (keep.empty() || keep[size_t(v)]) points.push_back(SurfacePoint::atVertex(v));
  return linearReconstructAt(m, target, points);
}

Mat<float> linearReconstructAt(const io::LinearShapeModel& m, const Mat<float>& target,
                               const std::vector<SurfacePoint>& points) {
  const Index V = m.neutral.rows(), K = m.identity.rows() + m.expression.rows();
  if (target.rows() != V || target.cols() != 3)
    throw ShapeError("linear model: the target has " + std::to_string(target.rows()) + " vertices, the model " +
                     std::to_string(V));
  for (const SurfacePoint& p : points)
    for (Index c : p.corner)
      if (c < 0 || c >= V) throw ShapeError("linear model: a surface point's corner is not one of its vertices");
  MatX U(K, 3 * V);
  U.topRows(m.identity.rows()) = m.identity.cast<double>();
  U.bottomRows(m.expression.rows()) = m.expression.cast<double>();
  MatX G = MatX::Zero(K, K);
  Eigen::VectorXd rhs = Eigen::VectorXd::Zero(K);
  MatX cols(K, 3);
  for (const SurfacePoint& p : points) {
    cols.setZero();
    Eigen::Vector3d r = Eigen::Vector3d::Zero();
    for (int k = 0; k < 3; ++k) {
      if (p.weight[k] == 0) continue;
      cols.noalias() += double(p.weight[k]) * U.middleCols(3 * p.corner[k], 3);
      r += double(p.weight[k]) * (target.row(p.corner[k]) - m.neutral.row(p.corner[k])).cast<double>().transpose();
    }
    G.noalias() += cols * cols.transpose();
    rhs.noalias() += cols * r;
  }
  // a ridge of 1e-6 of the mean diagonal (coefficients are ~N(0, 1)): harmless on full data, keeps sparse input posed
  const double ridge = 1e-6 * std::max(G.trace() / double(std::max<Index>(K, 1)), 1e-30);
  G.diagonal().array() += ridge;
  const Eigen::VectorXd a = G.ldlt().solve(rhs);
  Mat<float> out = m.neutral;
  const Eigen::RowVectorXd flat = a.transpose() * U;
  for (Index v = 0; v < V; ++v)
    for (int c = 0; c < 3; ++c) out(v, c) += float(flat[3 * v + c]);
  return out;
}

void writeLinearShapeModel(const std::string& path, const io::LinearShapeModel& m) {
  io::SafetensorsFile f;
  const int64_t V = m.neutral.rows();
  f.add("neutral", io::DType::F32, {V, 3}, m.neutral.data());
  f.add("faces", io::DType::I32, {m.faces.rows(), 3}, m.faces.data());
  f.add("identity", io::DType::F32, {m.identity.rows(), V, 3}, m.identity.data());
  f.add("expression", io::DType::F32, {m.expression.rows(), V, 3}, m.expression.data());
  f.metadata["units"] = m.units;
  f.metadata["identity_names"] = nlohmann::json(m.identityNames).dump();
  f.metadata["expression_names"] = nlohmann::json(m.expressionNames).dump();
  io::writeSafetensors(path, f);
}

bool isLinearModelFile(const std::string& path) {
  // the header only (the caller loads the file next): anything unreadable is "not linear",
  // and the transformer loader then names the problem
  const nlohmann::json j = nlohmann::json::parse(io::readSafetensorsHeaderText(path), nullptr, false);
  if (!j.is_object()) return false;
  const bool transformer = j.contains("__metadata__") && j["__metadata__"].is_object() &&
                           j["__metadata__"].contains("shape_transformer");
  return !transformer && j.contains("neutral");
}

}  // namespace st::pipeline
