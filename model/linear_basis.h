// The linear basis of a format-2 model (MODEL-SPEC.md, "Linear basis"): with
// linear_code_size L > 0 the decoder's offset at a canonical point p is
//
//     offset(p) = mean(p) + sum_{k < L} a_k B_k(p) + the network's offset(z, p),   a = z[0, L)
//
// where mean and the modes B_k are given at the canonical vertices and
// interpolated barycentrically on the canonical triangles. On the encoder side
// a is the ridge least-squares fit of the input offsets at the input points
// (the same fit the PCA baseline makes), and the network's encoder sees what
// the basis leaves (the residual offsets).
//
// Shapes: V canonical vertices, L modes, N points, K codes.
#pragma once
#include <Eigen/Cholesky>
#include <algorithm>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "model/memory.h"
#include "model/surface_point.h"
#include "model/tensor.h"

namespace st {

template <class T>
struct LinearBasis {
  /// V x 3: the linear part's offset at a = 0, model units (zero when the canonical is the training mean).
  Mat<T> mean;
  /// 3V x L: row 3 v + c holds coordinate c of every mode at vertex v, model units per unit coefficient.
  Mat<T> modes;

  Index vertices() const { return mean.rows(); }
  Index size() const { return modes.cols(); }
  /// The modes as the weight file stores them: L x 3V (mode-major, then vertex, then coordinate).
  Mat<T> modeMajor() const {
    Mat<T> out(modes.cols(), modes.rows());
    modeMajorInto(out.data());
    return out;
  }
  /// modeMajor() written to `to` (L x 3V floats, row-major), in blocks of 256 rows of the modes.
  void modeMajorInto(T* to) const {
    Eigen::Map<Mat<T>> out(to, modes.cols(), modes.rows());
    adviseHugePages(to, size_t(out.size()) * sizeof(T));
    constexpr Index kBlock = 256;
    for (Index r0 = 0; r0 < modes.rows(); r0 += kBlock) {
      const Index n = std::min(kBlock, modes.rows() - r0);
      out.middleCols(r0, n) = modes.middleRows(r0, n).transpose();
    }
  }
  /// From the file's layout (L x 3V), transposed in blocks of 256 columns (a dense basis'
  /// 3V is millions: a column-by-column transpose misses the cache on every element).
  template <class D>
  static LinearBasis fromModeMajor(Mat<T> mean, const Eigen::MatrixBase<D>& modeMajor) {
    LinearBasis b{std::move(mean), Mat<T>(modeMajor.cols(), modeMajor.rows())};
    adviseHugePages(b.modes.data(), size_t(b.modes.size()) * sizeof(T));
    constexpr Index kBlock = 256;
    for (Index c0 = 0; c0 < modeMajor.cols(); c0 += kBlock) {
      const Index n = std::min(kBlock, modeMajor.cols() - c0);
      b.modes.middleRows(c0, n) = modeMajor.middleCols(c0, n).transpose();
    }
    return b;
  }
  template <class U>
  LinearBasis<U> cast() const {
    return LinearBasis<U>{mean.template cast<U>(), modes.template cast<U>()};
  }
  /// Throws ShapeError unless mean is V x 3 and modes is 3V x L with V >= 1, L >= 1.
  void validate() const;
};

/// Rows i = mean(p_i) + B(p_i) a, with a the row codeOf[i] of `coefficients`
/// (K x L; codeOf empty: every point takes row 0). N x 3.
/// ShapeError for a corner outside [0, V), a code index outside [0, K) or a
/// coefficient row that is not L wide.
template <class T>
Mat<T> linearOffsets(const LinearBasis<T>& basis, const std::vector<SurfacePoint>& points, const Mat<T>& coefficients,
                     const std::vector<int32_t>& codeOf = {});

/// linearOffsets for several coefficient rows at the same points, subtracted from the
/// offset sets in place (rows_s -= linearOffsets(basis, points, coefficients_s)), the same
/// bits per element; each point's rows of the basis are read once for all the sets. Runs on
/// the calling thread. ShapeError as linearOffsets, or when the counts differ.
template <class T>
void subtractLinearOffsets(const LinearBasis<T>& basis, const std::vector<SurfacePoint>& points,
                           const std::vector<RowVec<T>>& coefficients, const std::vector<Mat<T>*>& rows);

/// The backward pass of linearOffsets: adds d/d(coefficients) = sum_i B(p_i)^T dOffsets_i
/// (into row codeOf[i]) to dCoefficients (K x L, resized and zeroed when empty).
template <class T>
void linearOffsetsBackward(const LinearBasis<T>& basis, const std::vector<SurfacePoint>& points, const Mat<T>& dOffsets,
                           const std::vector<int32_t>& codeOf, Mat<T>& dCoefficients);

/// The coefficients (1 x L) that minimise sum_i |offsets_i - mean(p_i) - B(p_i) a|^2 + lambda |a|^2,
/// lambda = 1e-6 x the mean diagonal of sum_i B(p_i)^T B(p_i) (the PCA baseline's ridge:
/// negligible with many points, and it keeps a sparse input well posed). Solved in double.
/// ShapeError when points and offsets differ in count or there are none.
template <class T>
RowVec<T> fitLinearCoefficients(const LinearBasis<T>& basis, const std::vector<SurfacePoint>& points,
                                const Mat<T>& offsets);

/// fitLinearCoefficients for many offset sets at the same points: the normal matrix
/// sum_i B(p_i)^T B(p_i) and its factorisation are made once (they do not depend on the
/// offsets), each fit then costs the right-hand side, about 3 L flops per point instead of
/// 3 L^2. The sums run over fixed blocks of 256 points, as products, added in block
/// order (the normal matrix's blocks in parallel), so the coefficients are the same for
/// any thread count, and fitLinearCoefficients' bit for bit (it is this object used once).
/// The basis must outlive the object; fits may run concurrently.
template <class T>
class LinearFit {
 public:
  /// ShapeError for a corner outside the basis or no points.
  LinearFit(const LinearBasis<T>& basis, std::vector<SurfacePoint> points);
  /// ShapeError when offsets is not one row of 3 per point.
  RowVec<T> operator()(const Mat<T>& offsets) const;
  /// The fits of several offset sets, each the same bits as its own call: each block of the
  /// basis' rows is built once and used for every set while it is in cache (a fit alone
  /// builds every block for itself, a pass over the whole basis per fit). Runs on the
  /// calling thread; the caller runs batches concurrently.
  std::vector<RowVec<T>> operator()(const std::vector<const Mat<T>*>& offsets) const;
  const std::vector<SurfacePoint>& points() const { return points_; }

 private:
  const LinearBasis<T>* basis_;
  std::vector<SurfacePoint> points_;
  Eigen::LDLT<Eigen::MatrixXd> normal_;  ///< of the ridged normal matrix
};

/// A LinearFit kept for the next fit with the same basis at the same points: the normal
/// matrix is a pass over the whole basis (seconds on a dense scan), the fit itself one pass
/// over the points' rows of it. An evaluation fits every vertex of each of its scans.
template <class T>
class LinearFitCache {
 public:
  /// The fit at these points, built on the first call or when the basis or the points differ.
  const LinearFit<T>& at(const LinearBasis<T>& basis, const std::vector<SurfacePoint>& points);

 private:
  const LinearBasis<T>* basis_ = nullptr;
  std::unique_ptr<LinearFit<T>> fit_;
};

/// The canonical vertices as surface points (0 .. V - 1).
std::vector<SurfacePoint> vertexPoints(Index vertices);

}  // namespace st
