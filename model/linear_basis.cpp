#include "model/linear_basis.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <Eigen/Cholesky>

#include "model/errors.h"

namespace st {

namespace {

template <class T>
void checkPoints(const LinearBasis<T>& b, const std::vector<SurfacePoint>& points) {
  b.validate();
  const Index V = b.vertices();
  for (const SurfacePoint& p : points)
    for (Index c : p.corner)
      if (c < 0 || c >= V)
        throw ShapeError("linear basis: a point's corner " + std::to_string(c) + " is not one of its " +
                         std::to_string(V) + " vertices");
}

void checkCodes(const std::vector<int32_t>& codeOf, size_t points, Index codes) {
  if (codeOf.empty()) return;
  if (codeOf.size() != points)
    throw ShapeError("linear basis: " + std::to_string(codeOf.size()) + " code indices for " + std::to_string(points) +
                     " points");
  for (int32_t k : codeOf)
    if (k < 0 || k >= codes) throw ShapeError("linear basis: code index " + std::to_string(k) + " out of range");
}

}  // namespace

template <class T>
void LinearBasis<T>::validate() const {
  if (mean.rows() < 1 || mean.cols() != 3)
    throw ShapeError("linear basis: the mean must be V x 3 (got " + std::to_string(mean.rows()) + " x " +
                     std::to_string(mean.cols()) + ")");
  if (modes.rows() != 3 * mean.rows() || modes.cols() < 1)
    throw ShapeError("linear basis: the modes must be " + std::to_string(3 * mean.rows()) + " x L (got " +
                     std::to_string(modes.rows()) + " x " + std::to_string(modes.cols()) + ")");
}

namespace {
/// Channel c of mean(p) + B(p) a, the one expression of linearOffsets and subtractLinearOffsets.
template <class T, class Row>
inline T offsetAt(const LinearBasis<T>& b, const SurfacePoint& p, int c, const Row& a) {
  T o = 0;
  for (int k = 0; k < 3; ++k) {
    if (p.weight[k] == 0) continue;
    const Index v = p.corner[k];
    o += T(p.weight[k]) * (b.mean(v, c) + b.modes.row(3 * v + c).dot(a));
  }
  return o;
}
}  // namespace

template <class T>
Mat<T> linearOffsets(const LinearBasis<T>& b, const std::vector<SurfacePoint>& points, const Mat<T>& coefficients,
                     const std::vector<int32_t>& codeOf) {
  checkPoints(b, points);
  if (coefficients.cols() != b.size() || coefficients.rows() < 1)
    throw ShapeError("linear basis: coefficients must be K x " + std::to_string(b.size()) + " (got " +
                     std::to_string(coefficients.rows()) + " x " + std::to_string(coefficients.cols()) + ")");
  checkCodes(codeOf, points.size(), coefficients.rows());
  const Index N = Index(points.size());
  Mat<T> out(N, 3);
  tbb::parallel_for(tbb::blocked_range<Index>(0, N, 1024), [&](const tbb::blocked_range<Index>& r) {
    for (Index i = r.begin(); i < r.end(); ++i) {
      const SurfacePoint& p = points[size_t(i)];
      const auto a = coefficients.row(codeOf.empty() ? 0 : codeOf[size_t(i)]);
      for (int c = 0; c < 3; ++c) out(i, c) = offsetAt(b, p, c, a);
    }
  });
  return out;
}

template <class T>
void subtractLinearOffsets(const LinearBasis<T>& b, const std::vector<SurfacePoint>& points,
                           const std::vector<RowVec<T>>& coefficients, const std::vector<Mat<T>*>& rows) {
  checkPoints(b, points);
  if (coefficients.size() != rows.size())
    throw ShapeError("linear basis: " + std::to_string(coefficients.size()) + " coefficient rows for " +
                     std::to_string(rows.size()) + " offset sets");
  for (size_t s = 0; s < rows.size(); ++s) {
    if (coefficients[s].size() != b.size())
      throw ShapeError("linear basis: coefficients must be 1 x " + std::to_string(b.size()));
    if (rows[s]->rows() != Index(points.size()) || rows[s]->cols() != 3)
      throw ShapeError("linear basis: " + std::to_string(rows[s]->rows()) + " offsets for " +
                       std::to_string(points.size()) + " points");
  }
  for (size_t i = 0; i < points.size(); ++i)
    for (int c = 0; c < 3; ++c)
      for (size_t s = 0; s < rows.size(); ++s) (*rows[s])(Index(i), c) -= offsetAt(b, points[i], c, coefficients[s]);
}

template <class T>
void linearOffsetsBackward(const LinearBasis<T>& b, const std::vector<SurfacePoint>& points, const Mat<T>& dOffsets,
                           const std::vector<int32_t>& codeOf, Mat<T>& dCoefficients) {
  checkPoints(b, points);
  if (dOffsets.rows() != Index(points.size()) || dOffsets.cols() != 3)
    throw ShapeError("linear basis: the offset gradient must be " + std::to_string(points.size()) + " x 3");
  Index K = 1;
  for (int32_t k : codeOf) K = std::max<Index>(K, Index(k) + 1);
  if (dCoefficients.size() == 0) dCoefficients = Mat<T>::Zero(K, b.size());
  if (dCoefficients.cols() != b.size()) throw ShapeError("linear basis: the coefficient gradient is not L wide");
  checkCodes(codeOf, points.size(), dCoefficients.rows());
  // serial over points: a code's row collects many points, in a fixed order
  for (size_t i = 0; i < points.size(); ++i) {
    const SurfacePoint& p = points[i];
    auto d = dCoefficients.row(codeOf.empty() ? 0 : codeOf[i]);
    for (int k = 0; k < 3; ++k) {
      if (p.weight[k] == 0) continue;
      d.noalias() += T(p.weight[k]) * dOffsets.row(Index(i)) * b.modes.middleRows(3 * p.corner[k], 3);
    }
  }
}

namespace {
/// The basis at point p: cols (3 x L) = sum_k w_k B(corner_k).
template <class T>
void basisAt(const LinearBasis<T>& b, const SurfacePoint& p, Eigen::MatrixXd& cols) {
  cols.setZero();
  for (int k = 0; k < 3; ++k) {
    if (p.weight[k] == 0) continue;
    cols.noalias() += double(p.weight[k]) * b.modes.middleRows(3 * p.corner[k], 3).template cast<double>();
  }
}

/// The basis at points [p0, p0 + n) as rows of C (3n x L: point i's 3 rows at 3 i). A run
/// of points at consecutive vertices (weights 1, 0, 0: vertexPoints) is one block copy of the
/// modes' rows, the same values basisAt gives them.
template <class T>
void basisRows(const LinearBasis<T>& b, const std::vector<SurfacePoint>& points, size_t p0, Index n,
               Eigen::MatrixXd& C) {
  C.resize(3 * n, b.size());
  Eigen::MatrixXd cols(3, b.size());
  auto atVertex = [&](Index i) {
    const SurfacePoint& p = points[p0 + size_t(i)];
    return p.weight[0] == 1 && p.weight[1] == 0 && p.weight[2] == 0;
  };
  for (Index i = 0; i < n;) {
    if (!atVertex(i)) {
      basisAt(b, points[p0 + size_t(i)], cols);
      C.middleRows(3 * i, 3) = cols;
      ++i;
      continue;
    }
    const Index v0 = points[p0 + size_t(i)].corner[0];
    Index m = 1;
    while (i + m < n && atVertex(i + m) && points[p0 + size_t(i + m)].corner[0] == v0 + m) ++m;
    C.middleRows(3 * i, 3 * m) = b.modes.middleRows(3 * v0, 3 * m).template cast<double>();
    i += m;
  }
}

/// LinearFit's points are taken in fixed blocks of this many, each block's sums added in
/// block order: the same for any thread count.
constexpr Index kFitBlock = 256;
}  // namespace

template <class T>
LinearFit<T>::LinearFit(const LinearBasis<T>& b, std::vector<SurfacePoint> points)
    : basis_(&b), points_(std::move(points)) {
  checkPoints(b, points_);
  if (points_.empty()) throw ShapeError("linear basis: no points to fit the coefficients to");
  const Index L = b.size(), P = Index(points_.size()), blocks = (P + kFitBlock - 1) / kFitBlock;
  // sum_i B(p_i)^T B(p_i) as a product per block (C_b^T C_b), in parallel
  std::vector<Eigen::MatrixXd> part(static_cast<size_t>(blocks));
  tbb::parallel_for(Index(0), blocks, [&](Index k) {
    Eigen::MatrixXd C;
    basisRows(b, points_, size_t(k * kFitBlock), std::min(kFitBlock, P - k * kFitBlock), C);
    part[size_t(k)] = Eigen::MatrixXd::Zero(L, L);
    part[size_t(k)].template selfadjointView<Eigen::Lower>().rankUpdate(C.transpose());
  });
  Eigen::MatrixXd G = Eigen::MatrixXd::Zero(L, L);
  for (const Eigen::MatrixXd& g : part) G += g;
  G = G.template selfadjointView<Eigen::Lower>();
  const double ridge = 1e-6 * std::max(G.trace() / double(L), 1e-30);
  G.diagonal().array() += ridge;
  normal_.compute(G);
}

template <class T>
RowVec<T> LinearFit<T>::operator()(const Mat<T>& offsets) const {
  return (*this)(std::vector<const Mat<T>*>{&offsets})[0];
}

template <class T>
std::vector<RowVec<T>> LinearFit<T>::operator()(const std::vector<const Mat<T>*>& offsets) const {
  for (const Mat<T>* o : offsets)
    if (o->rows() != Index(points_.size()) || o->cols() != 3)
      throw ShapeError("linear basis: " + std::to_string(o->rows()) + " offsets for " + std::to_string(points_.size()) +
                       " points");
  const LinearBasis<T>& b = *basis_;
  const Index P = Index(points_.size());
  std::vector<Eigen::VectorXd> rhs(offsets.size(), Eigen::VectorXd::Zero(b.size()));
  Eigen::VectorXd r;
  Eigen::MatrixXd C;
  for (Index p0 = 0; p0 < P; p0 += kFitBlock) {  // C_b^T r_b per block, for every set in turn
    const Index n = std::min(kFitBlock, P - p0);
    basisRows(b, points_, size_t(p0), n, C);
    r.resize(3 * n);
    for (size_t s = 0; s < offsets.size(); ++s) {
      for (Index i = 0; i < n; ++i) {
        const SurfacePoint& p = points_[size_t(p0 + i)];
        Eigen::Vector3d ri = offsets[s]->row(p0 + i).template cast<double>().transpose();
        for (int k = 0; k < 3; ++k)
          if (p.weight[k] != 0) ri -= double(p.weight[k]) * b.mean.row(p.corner[k]).template cast<double>().transpose();
        r.segment<3>(3 * i) = ri;
      }
      rhs[s].noalias() += C.transpose() * r;
    }
  }
  std::vector<RowVec<T>> out;
  out.reserve(offsets.size());
  for (const Eigen::VectorXd& q : rhs) out.push_back(normal_.solve(q).transpose().template cast<T>());
  return out;
}

template <class T>
RowVec<T> fitLinearCoefficients(const LinearBasis<T>& b, const std::vector<SurfacePoint>& points,
                                const Mat<T>& offsets) {
  checkPoints(b, points);
  if (points.empty()) throw ShapeError("linear basis: no points to fit the coefficients to");
  if (offsets.rows() != Index(points.size()) || offsets.cols() != 3)
    throw ShapeError("linear basis: " + std::to_string(offsets.rows()) + " offsets for " +
                     std::to_string(points.size()) + " points");
  return LinearFit<T>(b, points)(offsets);
}

template <class T>
const LinearFit<T>& LinearFitCache<T>::at(const LinearBasis<T>& basis, const std::vector<SurfacePoint>& points) {
  auto same = [&] {
    const std::vector<SurfacePoint>& kept = fit_->points();
    if (kept.size() != points.size()) return false;
    for (size_t i = 0; i < kept.size(); ++i)
      for (int k = 0; k < 3; ++k)
        if (kept[i].corner[k] != points[i].corner[k] || kept[i].weight[k] != points[i].weight[k]) return false;
    return true;
  };
  if (!fit_ || basis_ != &basis || !same()) {
    fit_ = std::make_unique<LinearFit<T>>(basis, points);
    basis_ = &basis;
  }
  return *fit_;
}

std::vector<SurfacePoint> vertexPoints(Index vertices) {
  std::vector<SurfacePoint> p;
  p.reserve(size_t(vertices));
  for (Index v = 0; v < vertices; ++v) p.push_back(SurfacePoint::atVertex(v));
  return p;
}

#define ST_LINEAR_INSTANTIATE(T)                                                                                    \
  template struct LinearBasis<T>;                                                                                   \
  template Mat<T> linearOffsets(const LinearBasis<T>&, const std::vector<SurfacePoint>&, const Mat<T>&,             \
                                const std::vector<int32_t>&);                                                       \
  template void subtractLinearOffsets(const LinearBasis<T>&, const std::vector<SurfacePoint>&,                      \
                                      const std::vector<RowVec<T>>&, const std::vector<Mat<T>*>&);                  \
  template void linearOffsetsBackward(const LinearBasis<T>&, const std::vector<SurfacePoint>&, const Mat<T>&,       \
                                      const std::vector<int32_t>&, Mat<T>&);                                        \
  template RowVec<T> fitLinearCoefficients(const LinearBasis<T>&, const std::vector<SurfacePoint>&, const Mat<T>&); \
  template class LinearFit<T>;                                                                                      \
  template class LinearFitCache<T>;
ST_LINEAR_INSTANTIATE(float)
ST_LINEAR_INSTANTIATE(double)
#undef ST_LINEAR_INSTANTIATE

}  // namespace st
