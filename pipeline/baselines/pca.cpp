#include "pipeline/baselines/baselines.h"

#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/QR>
#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <type_traits>

#include "io/dataset_store.h"
#include "io/embree/scene.h"
#include "io/safetensors.h"
#include "model/errors.h"
#include "model/init.h"
#include "model/memory.h"

namespace st::pipeline {

namespace {

using MatX = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic>;

/// f(r0, m, x) over a batch's rows in fixed blocks of kBlockRows, in parallel, x the
/// block's rows in double (m x dim); returns f's values in block order (when f returns
/// one), so that a sum of them is the same for any thread count. Blocks keep the double
/// copies small: a copy of the whole batch is 2 x 64 MB, whose fresh pages cost more
/// than the products.
constexpr Index kBlockRows = 32;
template <class F>
auto overRowBlocks(const Mat<float>& b, F&& f) {
  const size_t blocks = size_t((b.rows() + kBlockRows - 1) / kBlockRows);
  auto each = [&](size_t k, auto&& use) {
    const Index r0 = Index(k) * kBlockRows, m = std::min(kBlockRows, b.rows() - r0);
    const MatX x = b.middleRows(r0, m).cast<double>();
    use(r0, m, x);
  };
  if constexpr (std::is_void_v<std::invoke_result_t<F&, Index, Index, const MatX&>>) {
    tbb::parallel_for(size_t(0), blocks, [&](size_t k) { each(k, f); });
  } else {
    std::vector<double> out(blocks, 0.0);
    tbb::parallel_for(size_t(0), blocks, [&](size_t k) {
      each(k, [&](Index r0, Index m, const MatX& x) { out[k] = f(r0, m, x); });
    });
    return out;
  }
}

/// The training scans of topology 0, streamed from the store in batches of
/// rows (scan-major, centred by `mean` when given), for the passes of the SVD.
class ScanStream {
 public:
  ScanStream(const io::DatasetStore& store, std::vector<size_t> scans, Index rows)
      : store_(store), scans_(std::move(scans)), rows_(rows) {
    const size_t perScan = size_t(3 * rows) * sizeof(float);
    batch_ = std::max<size_t>(1, (size_t(64) << 20) / std::max<size_t>(perScan, 1));
  }
  /// The rows of the data: the scans, and with mirror() each scan's image after it.
  size_t size() const { return entries(); }
  Index dim() const { return 3 * rows_; }
  /// Directions (dim x s, orthonormal columns) projected out of every centred scan from now on.
  void deflate(Eigen::MatrixXd directions) { deflate_ = std::move(directions); }
  /// A weight per row (vertex) that every centred, deflated scan is multiplied by (empty: none).
  void weigh(Eigen::VectorXd rowWeights) { weights_ = std::move(rowWeights); }
  /// PcaOptions::mirror: every scan is followed by its mirror image (rows in store order:
  /// row r takes rows source[r][k] with weights weight[r][k], the axis component negated);
  /// the image of a centred scan is the mirror of its centred offsets. nullptr: none.
  struct RowMirror {
    std::vector<std::array<Index, 3>> source;
    std::vector<std::array<float, 3>> weight;
    int axis = 0;
  };
  void mirror(const RowMirror* m) { mirror_ = m; }
  size_t entries() const { return scans_.size() * (mirror_ ? 2 : 1); }
  /// Every row at once (entries() x dim, float), centred by `mean`, deflated and weighted as set.
  Mat<float> gather(const Eigen::VectorXd& mean) const {
    Mat<float> all(Index(entries()), dim());
    adviseHugePages(all.data(), size_t(all.size()) * sizeof(float));
    forEachBatch(&mean, [&](const Mat<float>& b, size_t first) { all.middleRows(Index(first), b.rows()) = b; });
    return all;
  }
  /// The deflation and weights as a factor on the right of the centred rows A:
  /// A' = A (I - D D^T) W. The range finder's products take it on their small operand
  /// (A' Z = A (factor(Z)), A'^T Y = factorTransposed(A^T Y)) and stream A plain: two
  /// products of k columns instead of a deflation and a weighting of every row in every pass.
  MatX factor(const MatX& Z) const {  // (I - D D^T) W Z
    MatX out = Z;
    weighRows(out);
    if (deflate_.cols() > 0) out -= deflate_ * (deflate_.transpose() * out);
    return out;
  }
  MatX factorTransposed(const MatX& Z) const {  // W (I - D D^T) Z
    MatX out = Z;
    if (deflate_.cols() > 0) out -= deflate_ * (deflate_.transpose() * out);
    weighRows(out);
    return out;
  }
  /// f(batch (b x dim, float), index of its first scan), over all scans in order; with
  /// plain, centred (and mirrored) but not deflated or weighted (factor() applies those).
  template <class F>
  void forEachBatch(const Eigen::VectorXd* mean, F&& f, bool plain = false) const {
    // with mirror images a batch holds whole (scan, image) pairs: each scan is read once
    const size_t total = entries(), per = mirror_ ? 2 : 1, step = std::max(per, batch_ / per * per);
    Mat<float> last;
    for (size_t first = 0; first < total; first += step) {
      const size_t n = std::min(step, total - first);
      // full batches reuse one buffer for every pass (a fresh 64 MB buffer faults its pages in again)
      Mat<float>& b = n == step ? buffer_ : last;
      if (b.rows() != Index(n) || b.cols() != dim()) b.resize(Index(n), dim());
      tbb::parallel_for(size_t(0), n / per, [&](size_t k) {
        const Index i = Index(k * per);
        store_.readRows(scans_[(first + size_t(i)) / per], 0, rows_, b.row(i).data());
        if (mean) b.row(i) -= mean->transpose().cast<float>();
        if (mirror_)  // the image of the scan's centred offsets
          for (Index r = 0; r < rows_; ++r) {
            const auto& src = mirror_->source[size_t(r)];
            const auto& w = mirror_->weight[size_t(r)];
            for (int c = 0; c < 3; ++c) {
              const float v = w[0] * b(i, 3 * src[0] + c) + w[1] * b(i, 3 * src[1] + c) + w[2] * b(i, 3 * src[2] + c);
              b(i + 1, 3 * r + c) = c == mirror_->axis ? -v : v;
            }
          }
      });
      if (mean && !plain && deflate_.cols() > 0)  // x - (x D) D^T, each block written back in place
        overRowBlocks(b, [&](Index r0, Index m, const MatX& x) {
          const MatX c = x * deflate_;
          b.middleRows(r0, m) = (x - c * deflate_.transpose()).cast<float>();
        });
      if (mean && !plain && weights_.size() > 0)
        tbb::parallel_for(Index(0), b.rows(), [&](Index e) {
          for (Index v = 0; v < rows_; ++v) b.row(e).segment(3 * v, 3) *= float(weights_[v]);
        });
      f(b, first);
    }
  }

 private:
  void weighRows(MatX& Z) const {  // row 3 v + c times vertex v's weight
    if (weights_.size() == 0) return;
    for (Index r = 0; r < Z.rows(); ++r) Z.row(r) *= weights_[r / 3];
  }
  const io::DatasetStore& store_;
  std::vector<size_t> scans_;
  Index rows_;
  size_t batch_ = 1;
  Eigen::MatrixXd deflate_;
  Eigen::VectorXd weights_;
  const RowMirror* mirror_ = nullptr;
  mutable Mat<float> buffer_;
};

/// PcaOptions::similarity's directions in store row order (dim x 6, orthonormal columns).
MatX similarityDirections(const Mat<float>& canonicalRows) {
  const Index V = canonicalRows.rows();
  const Eigen::RowVector3d centre = canonicalRows.cast<double>().colwise().mean();
  MatX S = MatX::Zero(3 * V, 6);
  for (Index r = 0; r < V; ++r)
    for (int c = 0; c < 3; ++c) {
      S(3 * r + c, c) = 1;                                            // translation along axis c
      S(3 * r + c, 3 + c) = double(canonicalRows(r, c)) - centre[c];  // scaling of axis c
    }
  Eigen::HouseholderQR<MatX> qr(S);
  return qr.householderQ() * MatX::Identity(3 * V, 6);
}

/// Orthonormal basis of the columns of Y (thin Householder QR).
MatX orthonormal(const MatX& Y) {
  Eigen::HouseholderQR<MatX> qr(Y);
  return qr.householderQ() * MatX::Identity(Y.rows(), Y.cols());
}

/// Z (dim x k) = A^T Y (A: the centred scans, n x dim, deflated and weighted by the stream's
/// factor; Y: n x k), in parallel over row blocks of Z.
MatX timesTransposed(const ScanStream& s, const Eigen::VectorXd& mean, const MatX& Y) {
  MatX Z = MatX::Zero(s.dim(), Y.cols());
  s.forEachBatch(&mean, [&](const Mat<float>& b, size_t first) {
    const MatX Yb = Y.middleRows(Index(first), b.rows());
    tbb::parallel_for(tbb::blocked_range<Index>(0, s.dim(), 2048), [&](const tbb::blocked_range<Index>& r) {
      Z.middleRows(r.begin(), Index(r.size())).noalias() +=
          b.middleCols(r.begin(), Index(r.size())).cast<double>().transpose() * Yb;
    });
  }, true);
  return s.factorTransposed(Z);
}

/// Y (n x k) = A Z (Z: dim x k; A deflated and weighted by the stream's factor, which is
/// applied to Z). Products of 64 rows by 2,048 columns of A at a time: Z is read once per
/// 64 rows (a product per row read all of it, 20 MB for ICT-bench's 64 + 10 columns, for
/// every scan). The blocks are fixed, so every element's sum is the same for any thread
/// count.
MatX times(const ScanStream& s, const Eigen::VectorXd& mean, const MatX& Zin) {
  constexpr Index kRows = 64, kCols = 2048;
  const MatX Z = s.factor(Zin);  // the plain rows times the factored Z
  MatX Y(Index(s.size()), Z.cols());
  s.forEachBatch(&mean, [&](const Mat<float>& b, size_t first) {
    tbb::parallel_for(Index(0), (b.rows() + kRows - 1) / kRows, [&](Index blk) {
      const Index r0 = blk * kRows, m = std::min(kRows, b.rows() - r0);
      auto y = Y.middleRows(Index(first) + r0, m);
      y.setZero();
      MatX a;
      for (Index c0 = 0; c0 < b.cols(); c0 += kCols) {
        const Index nc = std::min(kCols, b.cols() - c0);
        a = b.block(r0, c0, m, nc).cast<double>();
        y.noalias() += a * Z.middleRows(c0, nc);
      }
    });
  }, true);
  return Y;
}

}  // namespace

namespace {

struct Principal {
  MatX directions;        ///< dim x K, orthonormal columns (descending variance)
  std::vector<double> s;  ///< K singular values of the stream's (centred, deflated, weighted) data
};

/// The top K principal directions of the stream's data by randomized SVD (Halko et al.).
Principal principal(const ScanStream& stream, const Eigen::VectorXd& mean, Index K, const PcaOptions& o,
                    uint64_t salt) {
  const Index n = Index(stream.size()), d = stream.dim();
  const Index k = std::min<Index>(K + o.oversampling, std::min(n, d));
  // the range finder: Y = A Omega, then power iterations Y = A (A^T Y), re-orthonormalised
  Rng rng(uint64_t(o.seed) * 0x9E3779B97F4A7C15ull + 0x9ca + salt);
  MatX omega(d, k);
  for (Index i = 0; i < omega.size(); ++i) omega.data()[i] = rng.normal();
  MatX Y = times(stream, mean, omega);
  for (long q = 0; q < o.powerIterations; ++q)
    Y = times(stream, mean, orthonormal(timesTransposed(stream, mean, orthonormal(Y))));
  const MatX Q = orthonormal(Y);                                 // n x k
  const MatX Bt = timesTransposed(stream, mean, Q);              // dim x k = (Q^T A)^T
  Eigen::SelfAdjointEigenSolver<MatX> eig(Bt.transpose() * Bt);  // B B^T = U S^2 U^T (ascending)
  Principal p;
  p.directions.resize(d, K);
  for (Index j = 0; j < K; ++j) {
    const Index col = k - 1 - j;  // descending
    const double sv = std::sqrt(std::max(0.0, eig.eigenvalues()[col]));
    p.s.push_back(sv);
    // right singular vector v = B^T u / s
    p.directions.col(j) = sv > 0 ? Eigen::VectorXd(Bt * eig.eigenvectors().col(col) / sv) : Eigen::VectorXd::Zero(d);
  }
  return p;
}

/// The top K principal directions of A's rows (n x dim, in memory), each column of A
/// multiplied by its vertex's weight (empty: none), exactly: the eigenvectors u of the
/// n x n Gram matrix G = A W^2 A^T, then v = W A^T u / s. It takes 2 products where the
/// range finder takes 2 + 2 x its power iterations, and no orthonormalisation of
/// dim-long columns; principal() with a sketch of n or more columns spans the same rows.
/// The directions, each times scale(s) of its singular value s, are written into the rows
/// of `out` (K x dim, a block of the caller's mode matrix: no dim x K matrix of its own,
/// which on a dense scan is hundreds of MB of fresh pages per region); the singular values
/// are returned.
/// The products run over fixed blocks of columns (G's added in block order), so the
/// result is the same for any thread count.
template <class Scale>
std::vector<double> exactPrincipal(const Mat<float>& A, const Eigen::VectorXd& vertexWeight, Index K,
                                   Eigen::Ref<Mat<float>> out, Scale&& scale) {
  constexpr Index kCols = 2048;
  const Index n = A.rows(), d = A.cols(), blocks = (d + kCols - 1) / kCols;
  auto columns = [&](Index blk) {  // the block's columns of W A^T (nc x n, double), A's rows read in order
    const Index c0 = blk * kCols, nc = std::min(kCols, d - c0);
    MatX x(nc, n);
    for (Index i = 0; i < n; ++i) {
      const float* a = A.row(i).data() + c0;
      double* to = x.col(i).data();
      if (vertexWeight.size() > 0)
        for (Index c = 0; c < nc; ++c) to[c] = double(a[c]) * vertexWeight[(c0 + c) / 3];
      else
        for (Index c = 0; c < nc; ++c) to[c] = double(a[c]);
    }
    return x;
  };
  std::vector<MatX> part(static_cast<size_t>(blocks));
  tbb::parallel_for(Index(0), blocks, [&](Index blk) {
    const MatX x = columns(blk);
    MatX& g = part[size_t(blk)];
    g = MatX::Zero(n, n);
    g.selfadjointView<Eigen::Lower>().rankUpdate(x.transpose());
  });
  MatX G = MatX::Zero(n, n);
  for (const MatX& g : part) G += g;
  G = G.selfadjointView<Eigen::Lower>();
  const Eigen::SelfAdjointEigenSolver<MatX> eig(G);  // ascending
  std::vector<double> s;
  MatX U(n, K);  // u_j scale(s_j) / s_j, descending
  for (Index j = 0; j < K; ++j) {
    const Index col = n - 1 - j;
    const double sv = std::sqrt(std::max(0.0, eig.eigenvalues()[col]));
    s.push_back(sv);
    U.col(j) = sv > 0 ? Eigen::VectorXd(eig.eigenvectors().col(col) * (scale(sv) / sv)) : Eigen::VectorXd::Zero(n);
  }
  tbb::parallel_for(Index(0), blocks, [&](Index blk) {
    const Index c0 = blk * kCols;
    const MatX x = columns(blk);
    out.middleCols(c0, x.rows()) = (x * U).transpose().cast<float>();
  });
  return s;
}

/// PcaOptions::regions' partition of unity over the canonical rows (V x R): k-means of the
/// positions (seeded), then hard labels or Gaussian weights of width softness x scale.
Mat<double> regionWeights(const Mat<float>& P, long R, double softness, double scale, long seed) {
  const Index V = P.rows();
  const Mat<double> X = P.cast<double>();
  Mat<double> c(R, 3);
  Rng rng(uint64_t(seed) * 0x9E3779B97F4A7C15ull + 0x4e9);
  c.row(0) = X.row(Index(rng.next() % uint64_t(V)));
  Eigen::VectorXd best = (X.rowwise() - c.row(0)).rowwise().squaredNorm();
  for (long r = 1; r < R; ++r) {  // k-means++ seeding: the next centre drawn by squared distance
    const double u = rng.uniform() * best.sum();
    double acc = 0;
    Index pick = V - 1;
    for (Index v = 0; v < V; ++v)
      if ((acc += best[v]) >= u) {
        pick = v;
        break;
      }
    c.row(r) = X.row(pick);
    best = best.cwiseMin((X.rowwise() - c.row(r)).rowwise().squaredNorm());
  }
  std::vector<Index> label(size_t(V), -1);
  for (int it = 0; it < 50; ++it) {
    std::atomic<bool> moved{false};  // no label moved: the centres are those of the last round (a fixed point)
    tbb::parallel_for(tbb::blocked_range<Index>(0, V, 4096), [&](const tbb::blocked_range<Index>& range) {
      bool any = false;
      for (Index v = range.begin(); v < range.end(); ++v) {
        const double* x = X.row(v).data();  // rows of 3: the squared distance summed x, y, z
        Index arg = 0;
        double dmin = INFINITY;
        for (long r = 0; r < R; ++r) {
          const double* m = c.row(r).data();
          const double e0 = x[0] - m[0], e1 = x[1] - m[1], e2 = x[2] - m[2];
          double dd = e0 * e0;
          dd += e1 * e1;
          dd += e2 * e2;
          if (dd < dmin) dmin = dd, arg = r;
        }
        any = any || label[size_t(v)] != arg;
        label[size_t(v)] = arg;
      }
      if (any) moved = true;
    });
    if (!moved) break;
    Mat<double> sum = Mat<double>::Zero(R, 3);
    Eigen::VectorXd count = Eigen::VectorXd::Zero(R);
    for (Index v = 0; v < V; ++v) {  // in vertex order
      const Index l = label[size_t(v)];
      for (int k = 0; k < 3; ++k) sum(l, k) += X(v, k);
      count[l] += 1;
    }
    for (long r = 0; r < R; ++r)
      if (count[r] > 0) c.row(r) = sum.row(r) / count[r];
  }
  Mat<double> w = Mat<double>::Zero(V, R);
  tbb::parallel_for(Index(0), V, [&](Index v) {
    if (softness <= 0) {
      w(v, label[size_t(v)]) = 1;
      return;
    }
    const double sigma = softness * scale;
    double total = 0;
    for (long r = 0; r < R; ++r) total += w(v, r) = std::exp(-(X.row(v) - c.row(r)).squaredNorm() / (sigma * sigma));
    if (total > 0)
      w.row(v) /= total;
    else
      w(v, label[size_t(v)]) = 1;  // far from every centre: its own region
  });
  return w;
}

}  // namespace

MirrorSymmetry mirrorSymmetry(const io::Mesh& canonical) {
  const Mat<float>& P = canonical.vertices;
  if (P.rows() == 0 || canonical.faces.rows() == 0) throw ValueError("mirror symmetry: the canonical has no triangles");
  const Eigen::RowVector3f lo = P.colwise().minCoeff(), hi = P.colwise().maxCoeff();
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, P, canonical.faces);
  const Index N = P.rows();
  const double scale = std::max(0.5 * double((hi - lo).maxCoeff()), 1e-12);
  auto images = [&](int axis, Index first, Index count, Index step) {  // vertices first + k step, reflected
    Mat<float> Q(count, 3);
    for (Index k = 0; k < count; ++k) Q.row(k) = P.row(first + k * step);
    const float plane = 0.5f * (lo[axis] + hi[axis]);
    Q.col(axis) = (2 * plane - Q.col(axis).array()).matrix();
    return scene.closest(Q);
  };
  // The best axis has the least mean distance over all vertices (the lowest axis of a tie).
  // A mean is a sum of non-negative distances, so a partial sum past the best mean's rules
  // an axis out: the axes are tried in the order of a sample's mean (every 64th vertex),
  // each in chunks of vertices (a 32nd of them, at least 4,096) that stop there. On a
  // symmetric canonical the other two axes' far-off queries, most of the work, stop after
  // one chunk; the result is the same.
  constexpr Index kSample = 64;
  const Index chunk = std::max<Index>(4096, N / 32);
  std::array<std::pair<double, int>, 3> order;
  for (int axis = 0; axis < 3; ++axis) {
    double sum = 0;
    for (const io::embree::ClosestPoint& h : images(axis, 0, (N + kSample - 1) / kSample, kSample)) sum += h.distance;
    order[size_t(axis)] = {sum, axis};
  }
  std::sort(order.begin(), order.end());
  MirrorSymmetry best;
  best.scale = scale;
  bool found = false;
  for (const auto& [estimate, axis] : order) {
    (void)estimate;
    MirrorSymmetry m;
    m.axis = axis;
    m.plane = 0.5f * (lo[axis] + hi[axis]);
    m.scale = scale;
    m.image.resize(size_t(N));
    double sum = 0;
    bool out = false;
    for (Index c0 = 0; c0 < N && !out; c0 += chunk) {
      const std::vector<io::embree::ClosestPoint> hits = images(axis, c0, std::min(chunk, N - c0), 1);
      for (size_t k = 0; k < hits.size(); ++k) {
        const io::embree::ClosestPoint& h = hits[k];
        const auto f = canonical.faces.row(h.face);
        m.image[size_t(c0) + k] = {{Index(f[0]), Index(f[1]), Index(f[2])}, {h.bary[0], h.bary[1], h.bary[2]}};
        sum += h.distance;
        m.maxDistance = std::max(m.maxDistance, double(h.distance));
      }
      const double partial = sum / double(N);  // at most the whole mean
      out = found && (partial > best.meanDistance || (partial == best.meanDistance && axis > best.axis));
    }
    if (out) continue;
    m.meanDistance = sum / double(N);
    if (!found || m.meanDistance < best.meanDistance || (m.meanDistance == best.meanDistance && axis < best.axis))
      best = std::move(m), found = true;
  }
  return best;
}

Mat<float> mirrorOffsets(const MirrorSymmetry& m, const Mat<float>& offsets) {
  if (size_t(offsets.rows()) != m.image.size() || offsets.cols() != 3)
    throw ShapeError("mirror: " + std::to_string(offsets.rows()) + " offsets for " + std::to_string(m.image.size()) +
                     " vertices");
  Mat<float> out(offsets.rows(), 3);
  for (Index v = 0; v < offsets.rows(); ++v) {
    const SurfacePoint& p = m.image[size_t(v)];
    out.row(v) = p.weight[0] * offsets.row(p.corner[0]) + p.weight[1] * offsets.row(p.corner[1]) +
                 p.weight[2] * offsets.row(p.corner[2]);
    out(v, m.axis) = -out(v, m.axis);
  }
  return out;
}

namespace {

/// What the modes (the rows of M, modes x dim; Bm = M^T) leave of the stream's scans: the
/// squared residual of the least-squares projection of every scan onto them.
/// With p = Bm^T x and a = G^-1 p (G = Bm^T Bm + eps I), |x - Bm a|^2 = |x|^2 - a^T p - eps |a|^2.
/// Bm^T Bm and the batches' X Bm are products over fixed blocks of its rows, added in block
/// order (in parallel, and the same for any thread count).
double residualVariance(const ScanStream& stream, const Eigen::VectorXd& mean, const Mat<float>& M) {
  const Index d = stream.dim(), modeCount = M.rows();
  auto Bm = [&](Index c0, Index nc) { return MatX(M.middleCols(c0, nc).transpose().cast<double>()); };
  constexpr Index kCols = 3 * 1024;
  const Index blocks = (d + kCols - 1) / kCols;
  constexpr double eps = 1e-12;
  std::vector<MatX> part(static_cast<size_t>(blocks));
  tbb::parallel_for(Index(0), blocks, [&](Index k) {
    part[size_t(k)] = MatX::Zero(modeCount, modeCount);
    const MatX b = Bm(k * kCols, std::min(kCols, d - k * kCols));
    part[size_t(k)].selfadjointView<Eigen::Lower>().rankUpdate(b.transpose());
  });
  MatX BtB = MatX::Zero(modeCount, modeCount);
  for (const MatX& g : part) BtB += g;
  BtB = BtB.selfadjointView<Eigen::Lower>();
  const Eigen::LDLT<MatX> G(BtB + eps * MatX::Identity(modeCount, modeCount));
  double residual = 0;
  stream.forEachBatch(&mean, [&](const Mat<float>& b, size_t) {
    std::vector<MatX> xb(static_cast<size_t>(blocks));
    std::vector<Eigen::VectorXd> sq(static_cast<size_t>(blocks));
    tbb::parallel_for(Index(0), blocks, [&](Index k) {
      const Index c0 = k * kCols, nc = std::min(kCols, d - c0);
      const MatX x = b.middleCols(c0, nc).cast<double>();
      xb[size_t(k)].noalias() = x * Bm(c0, nc);
      sq[size_t(k)] = x.rowwise().squaredNorm();
    });
    MatX P = MatX::Zero(b.rows(), modeCount);
    Eigen::VectorXd norms = Eigen::VectorXd::Zero(b.rows());
    for (Index k = 0; k < blocks; ++k) {
      P += xb[size_t(k)];
      norms += sq[size_t(k)];
    }
    const MatX a = G.solve(P.transpose());  // modes x rows
    for (Index i = 0; i < b.rows(); ++i)
      residual += std::max(0.0, norms[i] - a.col(i).dot(P.row(i).transpose()) - eps * a.col(i).squaredNorm());
  });
  return residual;
}

}  // namespace

PcaResult trainPca(const PcaOptions& o) {
  if (o.components < 1) throw ParameterError("{components} must be at least 1");
  if (o.oversampling < 0 || o.powerIterations < 0)
    throw ParameterError("{oversampling} and {powerIterations} must be >= 0");
  if (o.regions < 1) throw ParameterError("{regions} must be at least 1");
  if (!(o.regionSoftness >= 0) || !std::isfinite(o.regionSoftness))
    throw ParameterError("{regionSoftness} must be non-negative");
  const io::DatasetStore store(o.data);
  const io::StoreTopology& top = store.topologies()[0];
  std::vector<size_t> train = o.scans;
  if (train.empty()) {
    for (size_t s = 0; s < store.scans().size(); ++s)
      if (store.scans()[s].split == "train" && store.scans()[s].topology == 0) train.push_back(s);
  } else {
    for (size_t s : train)
      if (s >= store.scans().size() || store.scans()[s].topology != 0)
        throw ValueError(o.data + ": PCA takes scans of the first topology");
  }
  if (train.size() < 2) throw ValueError(o.data + ": PCA needs at least 2 training scans of the first topology");
  ScanStream stream(store, train, top.vertices);
  const Index n = Index(train.size()), d = stream.dim();
  // PcaOptions::mirror: the canonical's symmetry in store row order
  ScanStream::RowMirror rowMirror;
  if (o.mirror) {
    const MirrorSymmetry own = o.symmetry ? MirrorSymmetry() : mirrorSymmetry(top.canonical);
    const MirrorSymmetry& sym = o.symmetry ? *o.symmetry : own;
    if (sym.image.size() != size_t(top.canonical.vertices.rows()))
      throw ShapeError(o.data + ": {mirror}: the symmetry given is not of the store's canonical");
    if (!sym.symmetric())
      throw ParameterError(o.data + ": {mirror} needs a mirror-symmetric canonical; the best plane (axis " +
                           std::string(1, char('x' + sym.axis)) + ") maps its vertices " +
                           std::to_string(sym.meanDistance) + " " + store.units() +
                           " from its surface on average, at most " + std::to_string(sym.maxDistance));
    const std::vector<int32_t>& rowOf = top.rowOf;
    rowMirror.axis = sym.axis;
    rowMirror.source.resize(size_t(top.vertices));
    rowMirror.weight.resize(size_t(top.vertices));
    for (Index r = 0; r < top.vertices; ++r) {
      const SurfacePoint& p = sym.image[size_t(top.permutation[size_t(r)])];
      for (int k = 0; k < 3; ++k) {
        rowMirror.source[size_t(r)][size_t(k)] = rowOf[size_t(p.corner[k])];
        rowMirror.weight[size_t(r)][size_t(k)] = p.weight[k];
      }
    }
  }
  const Index S = o.similarity ? 6 : 0;
  if (o.similarity && o.components <= S)
    throw ParameterError("{similarity} needs more than 6 components (6 are the similarity directions)");
  if (o.regions > o.components - S)
    throw ParameterError("{regions} " + std::to_string(o.regions) + " needs at least one component per region");
  // PcaOptions::cache: the mean and the rows of an earlier call on these scans
  PcaCache::Rows* kept = nullptr;
  if (o.cache && S == 0)
    for (PcaCache::Rows& k : o.cache->rows)
      if (k.data == o.data && k.scans == train && k.mirror == o.mirror) kept = &k;
  // the mean offset
  Eigen::VectorXd mean = Eigen::VectorXd::Zero(d);
  if (kept) {
    mean = kept->mean;
  } else {
    stream.forEachBatch(nullptr,
                        [&](const Mat<float>& b, size_t) { mean += b.cast<double>().colwise().sum().transpose(); });
    mean /= double(n);
  }
  // the mirror images join the data after the mean (of the scans themselves)
  if (o.mirror) stream.mirror(&rowMirror);
  const Index rows = Index(stream.size());  // the data's rows: the scans, and their images
  const Index span = o.mirror ? 2 * (n - 1) : n - 1;
  PcaResult r;
  r.scans = train.size();
  io::LinearShapeModel& m = r.model;
  const Index V = top.vertices;
  const Mat<float> canonical = store.canonicalRows(0);
  m.neutral.resize(V, 3);
  m.expression.resize(0, 3 * V);
  m.faces = top.canonical.faces;
  m.units = store.units();
  for (Index rr = 0; rr < V; ++rr)
    for (int c = 0; c < 3; ++c) m.neutral(top.permutation[size_t(rr)], c) = canonical(rr, c) + float(mean[3 * rr + c]);
  // the modes in store row order (rows of M, scaled to the data's standard deviation along
  // them), then permuted in place into the model's vertex order: M becomes m.identity
  const Index rest = o.components - S;
  auto shareOf = [&](long reg) {
    const Index share = rest / o.regions + (reg < rest % o.regions ? 1 : 0);
    return std::min<Index>(share, std::min<Index>(span, d));
  };
  Index modeCount = S;
  for (long reg = 0; reg < o.regions; ++reg) modeCount += shareOf(reg);
  Mat<float> M;  // float: the model's precision (half the memory of double)
  if (o.cache && o.cache->identity.size() == d * modeCount) M = std::move(o.cache->identity);
  M.resize(modeCount, d);  // (the cache's buffer: the same size, kept); every element written below
  adviseHugePages(M.data(), size_t(M.size()) * sizeof(float));
  auto addMode = [&](const Eigen::VectorXd& v, double sd, const std::string& name) {
    M.row(Index(m.identityNames.size())) = (v * sd).cast<float>().transpose();
    m.identityNames.push_back(name);
  };
  // the similarity directions first: the data's spread along them, then the rest without them
  if (S > 0) {
    const MatX similar = similarityDirections(canonical);
    Eigen::VectorXd sq = Eigen::VectorXd::Zero(S);
    stream.forEachBatch(&mean, [&](const Mat<float>& b, size_t) {
      MatX c(b.rows(), S);  // the batch's coordinates along the directions, by row blocks
      overRowBlocks(b, [&](Index r0, Index m, const MatX& x) { c.middleRows(r0, m).noalias() = x * similar; });
      sq += c.colwise().squaredNorm().transpose();
    });
    const char* names[6] = {"translate_x", "translate_y", "translate_z", "scale_x", "scale_y", "scale_z"};
    for (Index j = 0; j < S; ++j) addMode(similar.col(j), std::sqrt(sq[j] / double(rows - 1)), names[j]);
    stream.deflate(similar);
  }
  // then the principal modes of each region (one region: of the whole surface)
  Mat<double> own;
  const Mat<double>* weights = &own;
  if (o.regions > 1) {
    PcaCache::Regions* c = o.cache ? &o.cache->regions : nullptr;
    if (c && c->data == o.data && c->regions == o.regions && c->softness == o.regionSoftness && c->seed == o.seed) {
      weights = &c->weights;
    } else {
      own = regionWeights(canonical, o.regions, o.regionSoftness, store.normalisation().positionScale, o.seed);
      if (c) {
        *c = {o.data, o.regions, o.regionSoftness, o.seed, std::move(own)};
        weights = &c->weights;
      }
    }
  }
  // The range finder holds sketches of K + oversampling columns in double. When the rows
  // themselves take no more memory (in float: up to twice as many rows as the sketch has
  // columns; a per-actor set of a few dozen scans), the exact decomposition of the rows in
  // memory costs a fraction of the range finder's passes, and it is exact.
  r.exact = !o.forceRangeFinder && rows <= d;
  for (long reg = 0; reg < o.regions; ++reg) r.exact = r.exact && rows <= 2 * (shareOf(reg) + o.oversampling);
  Mat<float> gathered;
  if (r.exact && !kept) gathered = stream.gather(mean);
  if (r.exact && !kept && o.cache && S == 0) {  // kept for the next calls (the last two sets of rows)
    o.cache->rows.push_back({o.data, train, o.mirror, mean, std::move(gathered)});
    if (o.cache->rows.size() > 2) o.cache->rows.pop_front();
    kept = &o.cache->rows.back();
  }
  const Mat<float>& all = kept ? kept->all : gathered;
  for (long reg = 0; reg < o.regions; ++reg) {
    const Index K = shareOf(reg);
    const Eigen::VectorXd regionWeight = o.regions > 1 ? Eigen::VectorXd(weights->col(reg)) : Eigen::VectorXd();
    auto name = [&](Index j) {
      std::string n = o.regions > 1 ? std::string("r").append(std::to_string(reg)) : std::string();
      return n.append("pc").append(std::to_string(j));
    };
    const Index first = Index(m.identityNames.size());
    if (r.exact) {  // the modes straight into M's rows, scaled to the data's standard deviation
      const std::vector<double> sv = exactPrincipal(all, regionWeight, K, M.middleRows(first, K),
                                                    [&](double s) { return s / std::sqrt(double(rows - 1)); });
      for (Index j = 0; j < K; ++j) {
        r.singularValues.push_back(sv[size_t(j)]);
        m.identityNames.push_back(name(j));
      }
      continue;
    }
    stream.weigh(regionWeight);
    const Principal p = principal(stream, mean, K, o, uint64_t(reg));
    for (Index j = 0; j < K; ++j) {
      r.singularValues.push_back(p.s[size_t(j)]);
      addMode(p.directions.col(j), p.s[size_t(j)] / std::sqrt(double(rows - 1)), name(j));
    }
  }
  if (o.explained) {  // in store row order
    double total = 0;  // of the scans themselves
    stream.deflate(Eigen::MatrixXd());
    stream.weigh(Eigen::VectorXd());
    stream.mirror(nullptr);
    stream.forEachBatch(&mean, [&](const Mat<float>& b, size_t) { total += b.cast<double>().squaredNorm(); });
    r.explainedFraction = total > 0 ? std::max(0.0, 1 - residualVariance(stream, mean, M) / total) : 0;
  }
  // each mode to vertex order in place, from a copy of it in a buffer per thread (a second
  // modes x dim matrix would be another half GB of a dense actor's memory)
  tbb::enumerable_thread_specific<std::vector<float>> copies;
  tbb::parallel_for(Index(0), modeCount, [&](Index j) {  // a mode per task: its copy read in order
    std::vector<float>& from = copies.local();
    float* to = M.row(j).data();
    from.assign(to, to + d);
    for (Index rr = 0; rr < V; ++rr)
      for (int c = 0; c < 3; ++c) to[3 * top.permutation[size_t(rr)] + c] = from[size_t(3 * rr + c)];
  });
  m.identity = std::move(M);
  return r;
}

double linearFitError(const io::DatasetStore& store, const io::LinearShapeModel& m, const std::vector<size_t>& scans,
                      PcaCache* cache) {
  const io::StoreTopology& top = store.topologies()[0];
  const Index V = top.vertices, K = m.identity.rows(), d = 3 * V;
  if (m.neutral.rows() != V || m.identity.cols() != 3 * V)
    throw ShapeError("linear fit error: the model does not match the store's " + std::to_string(V) + " vertices");
  if (scans.empty()) throw ValueError("linear fit error: no scans");
  for (size_t s : scans)
    if (store.scans()[s].topology != 0) throw ValueError("linear fit error: a scan of another topology");
  // Products over fixed blocks of whole vertices' columns of the modes U (K x 3V), each
  // block's part added in block order: the same for any thread count, U read twice per
  // batch of scans (U R, then what the fit leaves; a product per scan read all of it: 750 MB
  // for a dense actor's basis), its normal matrix formed in the first batch's first pass.
  constexpr Index kCols = 3 * 1024;
  const Index blocks = (d + kCols - 1) / kCols;
  auto modes = [&](Index b) { return MatX(m.identity.middleCols(b * kCols, std::min(kCols, d - b * kCols)).cast<double>()); };
  // one factorisation for every scan: all vertices are seen, so G is the same (the ridge of
  // linearReconstructAt); its blocks' parts are formed in the first batch's pass over U
  std::vector<MatX> part(static_cast<size_t>(blocks));
  Eigen::LDLT<MatX> solver;
  const Mat<float> canonical = store.canonicalRows(0);
  constexpr size_t kScans = 16;
  double total = 0;
  MatX own;
  MatX& R = cache ? cache->fitRows : own;  // target - neutral, in vertex order, a column per scan
  for (size_t s0 = 0; s0 < scans.size(); s0 += kScans) {
    const Index S = Index(std::min(kScans, scans.size() - s0));
    R.resize(d, S);  // every element written below
    adviseHugePages(R.data(), size_t(R.size()) * sizeof(double));
    tbb::parallel_for(Index(0), S, [&](Index i) {
      Mat<float> rows(V, 3);
      store.readRows(scans[s0 + size_t(i)], 0, V, rows.data());
      for (Index rr = 0; rr < V; ++rr) {
        const Index v = top.permutation[size_t(rr)];
        for (int c = 0; c < 3; ++c)
          R(3 * v + c, i) = double(canonical(rr, c)) + double(rows(rr, c)) - double(m.neutral(v, c));
      }
    });
    std::vector<MatX> ur(static_cast<size_t>(blocks));
    const bool first = s0 == 0;
    tbb::parallel_for(Index(0), blocks, [&](Index b) {
      const Index c0 = b * kCols, nc = std::min(kCols, d - c0);
      const MatX u = modes(b);
      if (first) {
        part[size_t(b)] = MatX::Zero(K, K);
        part[size_t(b)].selfadjointView<Eigen::Lower>().rankUpdate(u);
      }
      ur[size_t(b)].noalias() = u * R.middleRows(c0, nc);
    });
    if (first) {
      MatX G = MatX::Zero(K, K);
      for (const MatX& g : part) G += g;
      G = G.selfadjointView<Eigen::Lower>();
      G.diagonal().array() += 1e-6 * std::max(G.trace() / double(std::max<Index>(K, 1)), 1e-30);
      solver.compute(G);
    }
    MatX UR = MatX::Zero(K, S);
    for (const MatX& p : ur) UR += p;
    const MatX A = solver.solve(UR);  // K x S coefficients
    std::vector<Eigen::VectorXd> err(static_cast<size_t>(blocks));  // per block: each scan's sum of distances
    tbb::parallel_for(Index(0), blocks, [&](Index b) {
      const Index c0 = b * kCols, nc = std::min(kCols, d - c0);
      const MatX left = R.middleRows(c0, nc) - modes(b).transpose() * A;
      Eigen::VectorXd& e = err[size_t(b)];
      e = Eigen::VectorXd::Zero(S);
      for (Index i = 0; i < S; ++i)
        for (Index v = 0; v < nc; v += 3) e[i] += left.col(i).segment<3>(v).norm();
    });
    Eigen::VectorXd perScan = Eigen::VectorXd::Zero(S);
    for (const Eigen::VectorXd& e : err) perScan += e;
    for (Index i = 0; i < S; ++i) total += perScan[i] / double(V);
  }
  return total / double(scans.size());
}

void runBaselinePca(const PcaOptions& o) {
  if (o.out.empty()) throw ParameterError("{out} is required");
  const auto t0 = std::chrono::steady_clock::now();
  const PcaResult r = trainPca(o);
  writeLinearShapeModel(o.out, r.model);
  const std::string how = r.exact ? std::string("exactly (from the scans' Gram matrix: they are few)")
                                   : format("by randomized SVD (oversampling %ld, %ld power iterations)",
                                            o.oversampling, o.powerIterations);
  o.report.say("baseline pca: %zu training scans%s, %ld components (%.2f %% of the variance) %s -> %s (%.1f s)",
               r.scans, o.mirror ? " and their mirror images" : "", long(r.model.identity.rows()),
               100 * r.explainedFraction, how.c_str(), o.out.c_str(),
               std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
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
  const bool transformer =
      j.contains("__metadata__") && j["__metadata__"].is_object() && j["__metadata__"].contains("shape_transformer");
  return !transformer && j.contains("neutral");
}

}  // namespace st::pipeline
