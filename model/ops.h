// Kernels: free functions on Eigen views, forward next to backward, templated
// on the scalar so tests run them in double. No allocation policy, no I/O.
//
// Gradient convention: parameter gradients (dW, db, dgamma, ...) are
// ACCUMULATED (+=) so that tiles of one token set add up; gradients of
// activations (dX) are OVERWRITTEN.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#if defined(__SSE2__)
#include <immintrin.h>
#endif

#include "model/gemm.h"
#include "model/tensor.h"

namespace st::ops {

// ---------------------------------------------------------------- reductions
/// dst += sum over rows of M, row by row in order. (Eigen's vectorised
/// colwise().sum() on row-major blocks was seen to vary between calls for
/// widths that are not a multiple of the packet size; this loop does not.)
template <class D, class M>
void addColumnSums(D&& dst, const Eigen::MatrixBase<M>& m) {
  for (Index i = 0; i < m.rows(); ++i) dst += m.row(i);
}
/// dst += sum over rows of A .* B.
template <class D, class MA, class MB>
void addColumnDots(D&& dst, const Eigen::MatrixBase<MA>& a, const Eigen::MatrixBase<MB>& b) {
  for (Index i = 0; i < a.rows(); ++i) dst += a.row(i).cwiseProduct(b.row(i));
}

// ---------------------------------------------------------------- copies
/// dst = src, with non-temporal stores (which bypass the caches) where they apply:
/// float, AVX-512, dst rows 64-byte aligned and a multiple of 16 wide; else a plain
/// copy. For data not read again soon. The values are src's either way; another
/// thread may read dst only after this thread's streamFence().
template <class T>
void copyStreaming(MatRef<T> dst, CMatRef<T> src) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    const bool aligned = dst.cols() % 16 == 0 && dst.outerStride() % 16 == 0 &&
                         reinterpret_cast<std::uintptr_t>(dst.data()) % 64 == 0;
    if (aligned) {
      for (Index i = 0; i < dst.rows(); ++i) {
        float* d = dst.data() + i * dst.outerStride();
        const float* s = src.data() + i * src.outerStride();
        for (Index j = 0; j < dst.cols(); j += 16) _mm512_stream_ps(d + j, _mm512_loadu_ps(s + j));
      }
      return;
    }
  }
#endif
  dst = src;
}
/// Orders this thread's streaming stores before its later stores (and so before a
/// task barrier that another thread waits on).
inline void streamFence() {
#if defined(__SSE2__)
  _mm_sfence();
#endif
}

// ---------------------------------------------------------------- Linear
// In float, where gemm::available() and the product's output width is a multiple
// of 16, the products run on gemm.h's kernel (no packing, no zeroing of the
// destination, the bias added as the result is stored); else on Eigen.
namespace detail {
/// A thread's scratch buffers for the kernel's operands (transposed, scaled or
/// realigned small matrices; grown, never shrunk): slot 0 for linearForward, 1-2 for
/// the attention, 3 for linearBackwardInput. 64-byte aligned (Eigen's heap alignment
/// with AVX-512), so that the kernel's row loads of B do not straddle cache lines.
inline float* scratch(int slot, size_t n) {
  thread_local Eigen::VectorXf buf[4];
  if (size_t(buf[slot].size()) < n) buf[slot].resize(Index(n));
  return buf[slot].data();
}
/// Whether rows of ld floats from p all start on 64-byte boundaries.
inline bool rowsAligned(const float* p, Index ld) {
  return reinterpret_cast<std::uintptr_t>(p) % 64 == 0 && ld % 16 == 0;
}
/// Whether the attention's per-head products (dh wide: apply, backward, dQ and dK) run on the kernel.
template <class T>
bool headsOnKernel(Index dh) {
  return std::is_same_v<T, float> && gemm::available() && dh % 16 == 0;
}
}  // namespace detail

/// Y = X W^T + b.  X: n x in, W: out x in, b: 1 x out, Y: n x out.
template <class T, class DX, class DW, class DB>
void linearForward(const Eigen::MatrixBase<DX>& X, const Eigen::MatrixBase<DW>& W, const Eigen::MatrixBase<DB>& b,
                   MatRef<T> Y) {
  if constexpr (std::is_same_v<T, float>) {
    if (gemm::available() && Y.cols() % 16 == 0) {
      const CMatRef<float> x(X), w(W);
      const Eigen::Ref<const RowVec<float>> bias(b);
      float* wt = detail::scratch(0, size_t(w.size()));  // in x out: rows of B are contiguous
      gemm::transpose(w.data(), w.rows(), w.cols(), w.outerStride(), wt, w.rows());
      gemm::product(x.rows(), Y.cols(), x.cols(), x.data(), x.outerStride(), 1, wt, w.rows(), Y.data(),
                    Y.outerStride(), bias.data(), false);
      return;
    }
  }
  Y.noalias() = X * W.transpose();
  Y.rowwise() += b;
}

/// dW += dY^T X (the weight's part of linearBackwardParams, where the bias gradient
/// is summed by the pass that wrote dY).
template <class T, class DX, class DY>
void linearBackwardWeight(const Eigen::MatrixBase<DX>& X, const Eigen::MatrixBase<DY>& dY, MatMap<T> dW) {
  if constexpr (std::is_same_v<T, float>) {
    if (gemm::available() && dW.cols() % 16 == 0) {
      const CMatRef<float> x(X), dy(dY);
      gemm::product(dW.rows(), dW.cols(), x.rows(), dy.data(), 1, dy.outerStride(), x.data(), x.outerStride(),
                    dW.data(), dW.outerStride(), nullptr, true);
      return;
    }
  }
  dW.noalias() += dY.transpose() * X;
}

/// dW += dY^T X, db += colsum(dY).
template <class T, class DX, class DY>
void linearBackwardParams(const Eigen::MatrixBase<DX>& X, const Eigen::MatrixBase<DY>& dY, MatMap<T> dW, VecMap<T> db) {
  linearBackwardWeight<T>(X, dY, dW);
  addColumnSums(db, dY);
}

/// dX = dY W.
template <class T, class DY, class DW>
void linearBackwardInput(const Eigen::MatrixBase<DY>& dY, const Eigen::MatrixBase<DW>& W, MatRef<T> dX) {
  if constexpr (std::is_same_v<T, float>) {
    if (gemm::available() && dX.cols() % 16 == 0) {
      const CMatRef<float> dy(dY), w(W);
      // W is B, read by rows per k: a weight inside the parameter buffer may start
      // anywhere, and a copy costs less than the straddling loads
      const float* b = w.data();
      Index ldb = w.outerStride();
      if (!detail::rowsAligned(b, ldb)) {
        float* copy = detail::scratch(3, size_t(w.size()));
        Eigen::Map<Mat<float>>(copy, w.rows(), w.cols()) = w;
        b = copy;
        ldb = w.cols();
      }
      gemm::product(dX.rows(), dX.cols(), dy.cols(), dy.data(), dy.outerStride(), 1, b, ldb, dX.data(),
                    dX.outerStride(), nullptr, false);
      return;
    }
  }
  dX.noalias() = dY * W;
}

// ---------------------------------------------------------------- row-wise kernels
namespace detail {
/// Whether the row-wise passes (LayerNorm, GELU) run on the AVX-512 loops below:
/// float, gemm::available() (one switch for all of the engine's own kernels) and
/// rows a multiple of 16 wide.
template <class T>
bool rowsOnKernel(Index w) {
  return std::is_same_v<T, float> && gemm::available() && w % 16 == 0;
}
#if defined(__AVX512F__)
/// layerNormForward on n rows of w floats (w % 16 == 0) in one sweep per row: the
/// mean, the centred sum of squares, then xhat and y written together. Y may be X.
inline void layerNormRows(const float* X, Index ldx, Index n, Index w, const float* gamma, const float* beta,
                          float eps, float* Xh, Index ldh, float* rstd, float* Y, Index ldy) {
  const float inv = 1.0f / float(w);
  for (Index i = 0; i < n; ++i) {
    const float* x = X + i * ldx;
    __m512 s = _mm512_loadu_ps(x);
    for (Index j = 16; j < w; j += 16) s = _mm512_add_ps(s, _mm512_loadu_ps(x + j));
    const __m512 mean = _mm512_set1_ps(_mm512_reduce_add_ps(s) * inv);
    __m512 q = _mm512_setzero_ps();
    for (Index j = 0; j < w; j += 16) {
      const __m512 c = _mm512_sub_ps(_mm512_loadu_ps(x + j), mean);
      q = _mm512_fmadd_ps(c, c, q);
    }
    const float r = 1.0f / std::sqrt(_mm512_reduce_add_ps(q) * inv + eps);
    rstd[i] = r;
    const __m512 rv = _mm512_set1_ps(r);
    float* xh = Xh + i * ldh;
    float* y = Y + i * ldy;
    for (Index j = 0; j < w; j += 16) {
      const __m512 h = _mm512_mul_ps(_mm512_sub_ps(_mm512_loadu_ps(x + j), mean), rv);
      _mm512_storeu_ps(xh + j, h);
      _mm512_storeu_ps(y + j, _mm512_fmadd_ps(h, _mm512_loadu_ps(gamma + j), _mm512_loadu_ps(beta + j)));
    }
  }
}
/// layerNormBackward on n rows of w floats (w % 16 == 0), one sweep per row: dgamma
/// and dbeta take each row's terms in row order (as addColumnDots / addColumnSums),
/// the row's two means, then dX. dX may be dY.
inline void layerNormBackwardRows(const float* Xh, Index ldh, Index n, Index w, const float* rstd,
                                  const float* gamma, const float* dY, Index ldd, float* dgamma, float* dbeta,
                                  float* dX, Index ldx) {
  const float inv = 1.0f / float(w);
  for (Index i = 0; i < n; ++i) {
    const float* xh = Xh + i * ldh;
    const float* dy = dY + i * ldd;
    __m512 sg = _mm512_setzero_ps(), sgx = _mm512_setzero_ps();
    for (Index j = 0; j < w; j += 16) {
      const __m512 d = _mm512_loadu_ps(dy + j), h = _mm512_loadu_ps(xh + j);
      _mm512_storeu_ps(dgamma + j, _mm512_fmadd_ps(d, h, _mm512_loadu_ps(dgamma + j)));
      _mm512_storeu_ps(dbeta + j, _mm512_add_ps(_mm512_loadu_ps(dbeta + j), d));
      const __m512 g = _mm512_mul_ps(d, _mm512_loadu_ps(gamma + j));
      sg = _mm512_add_ps(sg, g);
      sgx = _mm512_fmadd_ps(g, h, sgx);
    }
    const __m512 mg = _mm512_set1_ps(_mm512_reduce_add_ps(sg) * inv);
    const __m512 mgx = _mm512_set1_ps(_mm512_reduce_add_ps(sgx) * inv);
    const __m512 r = _mm512_set1_ps(rstd[i]);
    float* dx = dX + i * ldx;
    for (Index j = 0; j < w; j += 16) {
      const __m512 g = _mm512_mul_ps(_mm512_loadu_ps(dy + j), _mm512_loadu_ps(gamma + j));
      const __m512 c = _mm512_fnmadd_ps(_mm512_loadu_ps(xh + j), mgx, _mm512_sub_ps(g, mg));
      _mm512_storeu_ps(dx + j, _mm512_mul_ps(c, r));
    }
  }
}
/// GELU's gate s = 1 / (1 + exp(-2u)) of 16 floats: exp(-2u) = 2^z, z = -2u log2(e),
/// as 2^round(z) times a degree-6 polynomial in the remainder (relative error 1.1e-7
/// on [-1/2, 1/2]); z clamped below at -120 (s = 1 in float), s = 0 from z = 120 on.
inline __m512 geluGate(__m512 x) {
  const __m512 t = _mm512_fmadd_ps(_mm512_mul_ps(x, x), _mm512_set1_ps(0.044715f), _mm512_set1_ps(1.0f));
  __m512 z = _mm512_mul_ps(_mm512_mul_ps(x, _mm512_set1_ps(-2.0f * 0.7978845608028654f * 1.4426950408889634f)), t);
  const __mmask16 open = _mm512_cmp_ps_mask(z, _mm512_set1_ps(120.0f), _CMP_LT_OQ);  // false for NaN: y = x s stays NaN
  z = _mm512_min_ps(_mm512_max_ps(z, _mm512_set1_ps(-120.0f)), _mm512_set1_ps(120.0f));
  const __m512 k = _mm512_roundscale_ps(z, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const __m512 f = _mm512_sub_ps(z, k);
  __m512 p = _mm512_set1_ps(0.00015394070942420512f);
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.0013408152153715491f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.009618324227631092f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.05550302192568779f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.24022647738456726f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.6931472420692444f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
  const __m512 one = _mm512_set1_ps(1.0f);
  return _mm512_maskz_div_ps(open, one, _mm512_add_ps(_mm512_scalef_ps(p, k), one));
}
/// GELU's derivative s + 2 x s (1 - s) du/dx of 16 floats x with their gate s.
inline __m512 geluSlope(__m512 x, __m512 s) {
  const __m512 one = _mm512_set1_ps(1.0f), c2 = _mm512_set1_ps(2.0f * 0.7978845608028654f),
               c6 = _mm512_set1_ps(6.0f * 0.044715f * 0.7978845608028654f);
  // beyond |x| = 1e4, s (1 - s) is 0 in float: the clamp keeps 2 du/dx finite there
  const __m512 xc = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-1e4f)), _mm512_set1_ps(1e4f));
  const __m512 k = _mm512_fmadd_ps(_mm512_mul_ps(xc, xc), c6, c2);  // 2 du/dx
  return _mm512_fmadd_ps(_mm512_mul_ps(_mm512_mul_ps(xc, s), _mm512_sub_ps(one, s)), k, s);
}
/// GELU of n rows of w floats (w % 16 == 0); the derivatives into G unless it is null. Y may be X.
inline void geluRows(const float* X, Index ldx, Index n, Index w, float* Y, Index ldy, float* G, Index ldg) {
  for (Index i = 0; i < n; ++i)
    for (Index j = 0; j < w; j += 16) {
      const __m512 x = _mm512_loadu_ps(X + i * ldx + j);
      const __m512 s = geluGate(x);
      if (G) _mm512_storeu_ps(G + i * ldg + j, geluSlope(x, s));
      _mm512_storeu_ps(Y + i * ldy + j, _mm512_mul_ps(x, s));
    }
}
/// dX = dY gelu'(X) on n rows of w floats (w % 16 == 0), with the derivatives G
/// (geluRows'; X is not read then) or, G null, computing them; db (if not null) += the
/// rows of dX, in row order. dX may be dY.
inline void geluBackwardRows(const float* X, Index ldx, const float* G, Index ldg, const float* dY, Index ldd,
                             Index n, Index w, float* dX, Index ldo, float* db = nullptr) {
  for (Index i = 0; i < n; ++i)
    for (Index j = 0; j < w; j += 16) {
      __m512 g;
      if (G) {
        g = _mm512_loadu_ps(G + i * ldg + j);
      } else {
        const __m512 x = _mm512_loadu_ps(X + i * ldx + j);
        g = geluSlope(x, geluGate(x));
      }
      const __m512 dx = _mm512_mul_ps(_mm512_loadu_ps(dY + i * ldd + j), g);
      _mm512_storeu_ps(dX + i * ldo + j, dx);
      if (db) _mm512_storeu_ps(db + j, _mm512_add_ps(_mm512_loadu_ps(db + j), dx));
    }
}
/// scaleRowsBackward on n rows of w floats (w % 16 == 0): per row, dgamma += d u and
/// db += d gamma (each if not null, in row order), D = d gamma. D may be d.
inline void scaleRowsBackwardRows(const float* d, Index ldd, const float* u, Index ldu, const float* gamma, Index n,
                                  Index w, float* dgamma, float* D, Index ldo, float* db) {
  for (Index i = 0; i < n; ++i)
    for (Index j = 0; j < w; j += 16) {
      const __m512 x = _mm512_loadu_ps(d + i * ldd + j);
      if (dgamma)
        _mm512_storeu_ps(dgamma + j, _mm512_fmadd_ps(x, _mm512_loadu_ps(u + i * ldu + j), _mm512_loadu_ps(dgamma + j)));
      const __m512 y = _mm512_mul_ps(x, _mm512_loadu_ps(gamma + j));
      _mm512_storeu_ps(D + i * ldo + j, y);
      if (db) _mm512_storeu_ps(db + j, _mm512_add_ps(_mm512_loadu_ps(db + j), y));
    }
}
#endif
}  // namespace detail

// ---------------------------------------------------------------- GELU (tanh form)
template <class T>
constexpr T kGeluC = T(0.7978845608028654);  // sqrt(2/pi)
template <class T>
constexpr T kGeluA = T(0.044715);

// GELU(x) = 0.5 x (1 + tanh(u)), u = sqrt(2/pi) (x + 0.044715 x^3), written as
// x s with the gate s = (1 + tanh(u)) / 2 = 1 / (1 + exp(-2u)); the derivative is
// s + 2 x s (1 - s) du/dx. The forms that keep what the backward pass needs (K: the
// derivative itself on the AVX-512 rows, else the gate s) give the one-pass forms'
// values bit for bit. Where detail::rowsOnKernel holds, s is
// 1 / (1 + 2^z) from an AVX-512 exp2 (within 2e-7 of s); else Eigen's tanh.

/// Y = GELU(X), elementwise; Y may alias X.
template <class T>
void geluForward(CMatRef<T> X, MatRef<T> Y) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(X.cols())) {
      detail::geluRows(X.data(), X.outerStride(), X.rows(), X.cols(), Y.data(), Y.outerStride(), nullptr, 0);
      return;
    }
  }
#endif
  auto x = X.array();
  Y.array() = x * (T(0.5) + T(0.5) * (kGeluC<T> * (x + kGeluA<T> * x * x * x)).tanh());
}

/// geluForward that also writes K (n x cols), what geluBackward's second form reads
/// instead of evaluating the gate again: on the AVX-512 rows the derivative gelu'(X)
/// (so that the backward does not read X either), else the gate s. Y's values are
/// geluForward's, bit for bit.
template <class T>
void geluForwardKeep(CMatRef<T> X, MatRef<T> Y, MatRef<T> S) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(X.cols())) {
      detail::geluRows(X.data(), X.outerStride(), X.rows(), X.cols(), Y.data(), Y.outerStride(), S.data(),
                       S.outerStride());
      return;
    }
  }
#endif
  auto x = X.array();
  S.array() = T(0.5) + T(0.5) * (kGeluC<T> * (x + kGeluA<T> * x * x * x)).tanh();
  Y.array() = x * S.array();
}

/// dX = dY * gelu'(X) where X is the pre-activation; dX may alias dY.
/// The gate is evaluated once per element, into a row buffer (written as one
/// expression, Eigen evaluated it for each of its uses: 3.4x the time).
template <class T>
void geluBackward(CMatRef<T> X, CMatRef<T> dY, MatRef<T> dX) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(X.cols())) {
      detail::geluBackwardRows(X.data(), X.outerStride(), nullptr, 0, dY.data(), dY.outerStride(), X.rows(),
                               X.cols(), dX.data(), dX.outerStride());
      return;
    }
  }
#endif
  const auto rows = [&](auto& t) {
    for (Index i = 0; i < X.rows(); ++i) {
      auto x = X.row(i).array();
      t.array() = T(0.5) + T(0.5) * (kGeluC<T> * (x + kGeluA<T> * x * x * x)).tanh();
      auto s = t.array();
      auto xc = x.max(T(-1e4)).min(T(1e4));  // beyond |x| = 1e4 s (1 - s) is 0: keeps du/dx finite
      dX.row(i).array() =
          dY.row(i).array() * (s + xc * s * (T(1) - s) * (T(2) * kGeluC<T>) * (T(1) + T(3) * kGeluA<T> * xc * xc));
    }
  };
  if (X.cols() <= 4096) {
    Eigen::Matrix<T, 1, Eigen::Dynamic, Eigen::RowMajor, 1, 4096> t(X.cols());
    rows(t);
  } else {
    RowVec<T> t(X.cols());
    rows(t);
  }
}
/// geluBackward with the K that geluForwardKeep wrote for X (same values, bit for bit).
template <class T>
void geluBackward(CMatRef<T> X, CMatRef<T> S, CMatRef<T> dY, MatRef<T> dX) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(X.cols())) {
      detail::geluBackwardRows(X.data(), X.outerStride(), S.data(), S.outerStride(), dY.data(), dY.outerStride(),
                               X.rows(), X.cols(), dX.data(), dX.outerStride());
      return;
    }
  }
#endif
  auto xc = X.array().max(T(-1e4)).min(T(1e4));  // as in the one-pass form
  auto s = S.array();
  dX.array() = dY.array() * (s + xc * s * (T(1) - s) * (T(2) * kGeluC<T>) * (T(1) + T(3) * kGeluA<T> * xc * xc));
}
/// geluBackward with geluForwardKeep's K for X (S), or computing it where S is null, that also adds
/// the rows of dX to db (if not null: the following layer's bias gradient) in the
/// same sweep.
template <class T>
void geluBackwardSums(CMatRef<T> X, const CMatRef<T>* S, CMatRef<T> dY, MatRef<T> dX, VecMap<T>* db) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(X.cols())) {
      detail::geluBackwardRows(X.data(), X.outerStride(), S ? S->data() : nullptr, S ? S->outerStride() : 0,
                               dY.data(), dY.outerStride(), X.rows(), X.cols(), dX.data(), dX.outerStride(),
                               db ? db->data() : nullptr);
      return;
    }
  }
#endif
  if (S)
    geluBackward<T>(X, *S, dY, dX);
  else
    geluBackward<T>(X, dY, dX);
  if (db) addColumnSums(*db, dX);
}

/// The backward of y = d-scaled rows, x -> gamma .* x, together with what its
/// neighbours need: D = d .* gamma (per row), dgamma += colsum(d .* u) where u is
/// what gamma scaled, db += colsum(D) (the bias gradient of the layer that wrote u);
/// dgamma and db may be null. D may be d.
template <class T, class DG>
void scaleRowsBackward(CMatRef<T> d, CMatRef<T> u, const Eigen::MatrixBase<DG>& gamma, VecMap<T>* dgamma,
                       MatRef<T> D, VecMap<T>* db) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(d.cols())) {
      const Eigen::Ref<const RowVec<float>> g(gamma);
      detail::scaleRowsBackwardRows(d.data(), d.outerStride(), u.data(), u.outerStride(), g.data(), d.rows(),
                                    d.cols(), dgamma ? dgamma->data() : nullptr, D.data(), D.outerStride(),
                                    db ? db->data() : nullptr);
      return;
    }
  }
#endif
  if (dgamma) addColumnDots(*dgamma, d, u);
  D = d.array().rowwise() * gamma.array();
  if (db) addColumnSums(*db, D);
}

// ---------------------------------------------------------------- ReLU
template <class T>
void reluForward(CMatRef<T> X, MatRef<T> Y) {
  Y.array() = X.array().max(T(0));
}
/// dX = dY where X > 0, else 0 (X is the pre-activation); dX may alias dY.
template <class T>
void reluBackward(CMatRef<T> X, CMatRef<T> dY, MatRef<T> dX) {
  dX.array() = (X.array() > T(0)).select(dY.array(), T(0));
}

// ---------------------------------------------------------------- LayerNorm
/// Per row: xhat = (x - mean) / sqrt(var + eps) (biased var), y = gamma xhat + beta.
/// Saves xhat (n x w) and rstd (n) for the backward pass. Y may alias X.
template <class T, class DG, class DB>
void layerNormForward(CMatRef<T> X, const Eigen::MatrixBase<DG>& gamma, const Eigen::MatrixBase<DB>& beta, T eps,
                      MatRef<T> Xhat, Eigen::Ref<RowVec<T>> rstd, MatRef<T> Y) {
  const Index w = X.cols();
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(w)) {
      const Eigen::Ref<const RowVec<float>> g(gamma), b(beta);
      detail::layerNormRows(X.data(), X.outerStride(), X.rows(), w, g.data(), b.data(), eps, Xhat.data(),
                            Xhat.outerStride(), rstd.data(), Y.data(), Y.outerStride());
      return;
    }
  }
#endif
  for (Index i = 0; i < X.rows(); ++i) {
    const T mean = X.row(i).sum() / T(w);
    const T var = (X.row(i).array() - mean).square().sum() / T(w);
    const T r = T(1) / std::sqrt(var + eps);
    rstd[i] = r;
    Xhat.row(i) = (X.row(i).array() - mean) * r;
  }
  Y = (Xhat.array().rowwise() * gamma.array()).rowwise() + beta.array();
}

/// g = dY*gamma; dX = (g - mean(g) - xhat mean(g xhat)) * rstd;
/// dgamma += sum_rows dY xhat; dbeta += sum_rows dY. dX may alias dY.
template <class T, class DG, class DGG, class DBB>
void layerNormBackward(CMatRef<T> Xhat, const Eigen::Ref<const RowVec<T>>& rstd, const Eigen::MatrixBase<DG>& gamma,
                       CMatRef<T> dY, Eigen::MatrixBase<DGG>& dgamma, Eigen::MatrixBase<DBB>& dbeta, MatRef<T> dX) {
  const Index w = Xhat.cols();
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::rowsOnKernel<T>(w)) {
      const Eigen::Ref<const RowVec<float>> g(gamma);
      detail::layerNormBackwardRows(Xhat.data(), Xhat.outerStride(), Xhat.rows(), w, rstd.data(), g.data(),
                                    dY.data(), dY.outerStride(), dgamma.derived().data(), dbeta.derived().data(),
                                    dX.data(), dX.outerStride());
      return;
    }
  }
#endif
  addColumnDots(dgamma, dY, Xhat);
  addColumnSums(dbeta, dY);
  const auto rows = [&](auto& g) {
    for (Index i = 0; i < Xhat.rows(); ++i) {
      g = dY.row(i).cwiseProduct(gamma);
      const T mg = g.sum() / T(w);
      const T mgx = g.dot(Xhat.row(i)) / T(w);
      dX.row(i) = (g.array() - mg - Xhat.row(i).array() * mgx) * rstd[i];
    }
  };
  // one row buffer, on the stack up to 1024 channels (a heap vector per row cost more than the row's arithmetic)
  if (w <= 1024) {
    Eigen::Matrix<T, 1, Eigen::Dynamic, Eigen::RowMajor, 1, 1024> g(w);
    rows(g);
  } else {
    RowVec<T> g(w);
    rows(g);
  }
}

// ---------------------------------------------------------------- XCA pieces
// Cross-covariance attention over a token set, for one block. Q, K, V are
// n x w with channel = head * dh + j. Tokens meet only through sums, so the
// set may be visited in tiles: (1) accumulate the statistics, (2) form the
// dh x dh attention per head, (3) apply it per tile. The backward pass
// likewise: (1) accumulate dP = sum dO^T V per tile, (2) reduce to dS,
// (3) per tile dQ, dK, dV. See MODEL-SPEC.md, appendix.

/// Accumulates G_h += Q_h^T K_h (stacked: w x dh), qsq += colsum(Q^2), ksq += colsum(K^2).
template <class T, class S>
void xcaAccumulateStats(CMatRef<T> Q, CMatRef<T> K, int heads, Mat<S>& G, RowVec<S>& qsq, RowVec<S>& ksq) {
  const Index dh = Q.cols() / heads;
  if constexpr (std::is_same_v<T, float>) {
    if (detail::headsOnKernel<T>(dh)) {  // the products on the kernel, the sums in scratch: no allocation
      const Index w = Q.cols();
      float* g = detail::scratch(1, size_t(w * dh));  // Q_h^T K_h stacked, w x dh
      for (int h = 0; h < heads; ++h)
        gemm::product(dh, dh, Q.rows(), Q.data() + h * dh, 1, Q.outerStride(), K.data() + h * dh, K.outerStride(),
                      g + h * dh * dh, dh, nullptr, false);
      G += Eigen::Map<const Mat<float>>(g, w, dh).template cast<S>();
      float* sq = detail::scratch(2, size_t(2 * w));
      VecMap<float> q2(sq, w), k2(sq + w, w);
      q2.setZero();
      k2.setZero();
      addColumnDots(q2, Q, Q);
      addColumnDots(k2, K, K);
      qsq += q2.template cast<S>();
      ksq += k2.template cast<S>();
      return;
    }
  }
  for (int h = 0; h < heads; ++h) {
    Mat<T> g = Q.middleCols(h * dh, dh).transpose() * K.middleCols(h * dh, dh);
    G.middleRows(h * dh, dh) += g.template cast<S>();
  }
  RowVec<T> q2 = RowVec<T>::Zero(Q.cols()), k2 = RowVec<T>::Zero(K.cols());
  addColumnDots(q2, Q, Q);
  addColumnDots(k2, K, K);
  qsq += q2.template cast<S>();
  ksq += k2.template cast<S>();
}

constexpr double kXcaNormFloor = 1e-12;

/// The attention of one block over a whole token set.
template <class T>
struct XcaAttention {
  Mat<T> A;          ///< w x dh, rows h*dh.. hold softmax_rows(tau_h Ghat_h)
  Mat<T> Ghat;       ///< w x dh, Qhat_h^T Khat_h
  RowVec<T> rq, rk;  ///< w, max(||Q[:, j]||, 1e-12) and likewise for K
  RowVec<T> tau;     ///< heads
};

/// From the accumulated sums and the temperatures, the softmax matrices.
template <class T, class A>
XcaAttention<T> xcaAttention(const Eigen::MatrixBase<A>& G, const RowVec<typename A::Scalar>& qsq,
                             const RowVec<typename A::Scalar>& ksq, const RowVec<T>& tau) {
  using S = typename A::Scalar;
  const Index w = G.rows(), dh = G.cols(), heads = w / dh;
  XcaAttention<T> att;
  att.tau = tau;
  att.rq.resize(w);
  att.rk.resize(w);
  for (Index j = 0; j < w; ++j) {
    att.rq[j] = T(std::max<S>(std::sqrt(qsq[j]), S(kXcaNormFloor)));
    att.rk[j] = T(std::max<S>(std::sqrt(ksq[j]), S(kXcaNormFloor)));
  }
  att.Ghat.resize(w, dh);
  att.A.resize(w, dh);
  // Each element: S(tau_h) (G / (rq_i rk_j)); the max, the exponentials and the sum
  // as whole-row expressions (vectorised; each element's arithmetic as written).
  const Eigen::Array<S, 1, Eigen::Dynamic> rk = att.rk.template cast<S>().array();
  Eigen::Matrix<S, 1, Eigen::Dynamic> s(dh);  // a row's scores (one buffer: an allocation per row cost more)
  for (Index h = 0; h < heads; ++h) {
    for (Index i = 0; i < dh; ++i) {
      const Index r = h * dh + i;
      s.array() = G.row(r).array() / (S(att.rq[r]) * rk.segment(h * dh, dh));
      att.Ghat.row(r) = s.template cast<T>();
      s *= S(tau[h]);
      const S mx = s.maxCoeff();
      s = (s.array() - mx).exp();
      s /= s.sum();
      att.A.row(r) = s.template cast<T>();
    }
  }
  return att;
}

/// O_h = V_h A_h^T per head (n x w).
template <class T>
void xcaApply(CMatRef<T> V, const Mat<T>& A, MatRef<T> O) {
  const Index dh = A.cols(), w = A.rows(), heads = w / dh;
  if constexpr (std::is_same_v<T, float>) {
    if (detail::headsOnKernel<T>(dh)) {
      float* at = detail::scratch(1, size_t(A.size()));  // dh x w: head h's A_h^T at column h dh
      gemm::transpose(A.data(), w, dh, dh, at, w);
      for (Index h = 0; h < heads; ++h)
        gemm::product(V.rows(), dh, dh, V.data() + h * dh, V.outerStride(), 1, at + h * dh, w, O.data() + h * dh,
                      O.outerStride(), nullptr, false);
      return;
    }
  }
  for (Index h = 0; h < heads; ++h)
    O.middleCols(h * dh, dh).noalias() = V.middleCols(h * dh, dh) * A.middleRows(h * dh, dh).transpose();
}

/// Per tile: dP_h += dO_h^T V_h (stacked w x dh); dV_h = dO_h A_h.
template <class T>
void xcaBackwardTile(CMatRef<T> dO, CMatRef<T> V, const Mat<T>& A, Mat<T>& dP, MatRef<T> dV) {
  const Index dh = A.cols(), heads = A.rows() / dh;
  if constexpr (std::is_same_v<T, float>) {
    if (detail::headsOnKernel<T>(dh)) {
      for (Index h = 0; h < heads; ++h) {
        gemm::product(dh, dh, dO.rows(), dO.data() + h * dh, 1, dO.outerStride(), V.data() + h * dh, V.outerStride(),
                      dP.data() + h * dh * dh, dh, nullptr, true);
        gemm::product(dO.rows(), dh, dh, dO.data() + h * dh, dO.outerStride(), 1, A.data() + h * dh * dh, dh,
                      dV.data() + h * dh, dV.outerStride(), nullptr, false);
      }
      return;
    }
  }
  for (Index h = 0; h < heads; ++h) {
    dP.middleRows(h * dh, dh).noalias() += dO.middleCols(h * dh, dh).transpose() * V.middleCols(h * dh, dh);
    dV.middleCols(h * dh, dh).noalias() = dO.middleCols(h * dh, dh) * A.middleRows(h * dh, dh);
  }
}

/// The set-level part of the backward pass, from the summed dP.
template <class T>
struct XcaBackwardSums {
  Mat<T> dS;         ///< w x dh, dS_h
  RowVec<T> dtau;    ///< heads
  RowVec<T> cq, ck;  ///< w: Qhat[:, j] . dQhat[:, j] and Khat[:, j] . dKhat[:, j]
};

namespace detail {
#if defined(__AVX512F__)
/// xcaBackwardReduce on AVX-512 (dh a multiple of 16; r's vectors zero): every element
/// gets the arithmetic of the loops below (what GCC 12 made of them at -O3 before they
/// spelled it out), in their order, with the chains
/// across rows (the dot of a row, cq) run 16 rows at a time on transposed copies:
///   dot_i = (((0 + A_i0 dP_i0) + A_i1 dP_i1) + ...), each product rounded (no fused
///   multiply-add: the mul and add are the AVX-512 rounding forms, which the compiler
///   does not contract);
///   dS_ij = A_ij (dP_ij - dot_i);
///   dtau_h, cq_i, ck_j: fused multiply-adds of ds g, resp. (tau ds) g, over i then j.
inline void xcaBackwardReduceKernel(const Mat<float>& A, const Mat<float>& dP, const Mat<float>& Ghat,
                                    const RowVec<float>& tau, Mat<float>& dS, float* dtau, float* cq, float* ck) {
  const Index w = A.rows(), dh = A.cols(), heads = w / dh, nv = dh / 16;
  constexpr int kR = _MM_FROUND_CUR_DIRECTION;
  float* t = scratch(1, size_t(4 * 16 * dh));  // a group of 16 rows, transposed: A, dP, dS, Ghat
  float *at = t, *pt = t + 16 * dh, *st = t + 32 * dh, *gt = t + 48 * dh;
  alignas(64) float dot[16];
  for (Index h = 0; h < heads; ++h) {
    const __m512 tv = _mm512_set1_ps(tau[h]);
    float acc = 0.0f;  // dtau_h
    for (Index g = 0; g < dh; g += 16) {
      const Index r0 = h * dh + g;
      gemm::transpose(A.data() + r0 * dh, 16, dh, dh, at, 16);
      gemm::transpose(dP.data() + r0 * dh, 16, dh, dh, pt, 16);
      __m512 d = _mm512_setzero_ps();
      for (Index j = 0; j < dh; ++j)
        d = _mm512_add_round_ps(d, _mm512_mul_round_ps(_mm512_loadu_ps(at + 16 * j), _mm512_loadu_ps(pt + 16 * j), kR), kR);
      _mm512_store_ps(dot, d);
      for (Index i = 0; i < 16; ++i) {
        const Index r = r0 + i;
        const __m512 di = _mm512_set1_ps(dot[i]);
        for (Index v = 0; v < nv; ++v) {
          const __m512 a = _mm512_loadu_ps(A.data() + r * dh + 16 * v), p = _mm512_loadu_ps(dP.data() + r * dh + 16 * v);
          _mm512_storeu_ps(dS.data() + r * dh + 16 * v, _mm512_mul_ps(a, _mm512_sub_ps(p, di)));
        }
      }
    }
    for (Index g = 0; g < dh; g += 16) {
      const Index r0 = h * dh + g;
      for (Index i = 0; i < 16; ++i) {  // ck (lanes j) and dtau, row by row
        const float* ds = dS.data() + (r0 + i) * dh;
        const float* gh = Ghat.data() + (r0 + i) * dh;
        for (Index v = 0; v < nv; ++v) {
          const __m512 x = _mm512_loadu_ps(ds + 16 * v), y = _mm512_loadu_ps(gh + 16 * v);
          float* c = ck + h * dh + 16 * v;
          _mm512_storeu_ps(c, _mm512_fmadd_ps(_mm512_mul_ps(tv, x), y, _mm512_loadu_ps(c)));
        }
        for (Index j = 0; j < dh; ++j) acc = std::fma(ds[j], gh[j], acc);
      }
      gemm::transpose(dS.data() + r0 * dh, 16, dh, dh, st, 16);  // cq (lanes i), column by column
      gemm::transpose(Ghat.data() + r0 * dh, 16, dh, dh, gt, 16);
      __m512 q = _mm512_setzero_ps();
      for (Index j = 0; j < dh; ++j)
        q = _mm512_fmadd_ps(_mm512_mul_ps(tv, _mm512_loadu_ps(st + 16 * j)), _mm512_loadu_ps(gt + 16 * j), q);
      _mm512_storeu_ps(cq + r0, q);
    }
    dtau[h] = acc;
  }
}
#endif
}  // namespace detail

template <class T>
XcaBackwardSums<T> xcaBackwardReduce(const XcaAttention<T>& att, const Mat<T>& dP) {
  const Index w = att.A.rows(), dh = att.A.cols(), heads = w / dh;
  XcaBackwardSums<T> r;
  r.dS.resize(w, dh);
  r.dtau = RowVec<T>::Zero(heads);
  r.cq = RowVec<T>::Zero(w);
  r.ck = RowVec<T>::Zero(w);
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (detail::headsOnKernel<T>(dh)) {
      detail::xcaBackwardReduceKernel(att.A, dP, att.Ghat, att.tau, r.dS, r.dtau.data(), r.cq.data(), r.ck.data());
      return r;
    }
  }
#endif
  // Each operation's rounding is spelled out, so that no build contracts the sums
  // differently (fma(a, b, 0) is the rounded product a b, which no compiler fuses
  // with the add after it).
  for (Index h = 0; h < heads; ++h) {
    const T tau = att.tau[h];
    for (Index i = 0; i < dh; ++i) {
      const Index row = h * dh + i;
      T dot = 0;
      for (Index j = 0; j < dh; ++j) dot += std::fma(att.A(row, j), dP(row, j), T(0));
      for (Index j = 0; j < dh; ++j) r.dS(row, j) = att.A(row, j) * (dP(row, j) - dot);
    }
    for (Index i = 0; i < dh; ++i)
      for (Index j = 0; j < dh; ++j) {
        const T ds = r.dS(h * dh + i, j), g = att.Ghat(h * dh + i, j);
        r.dtau[h] = std::fma(ds, g, r.dtau[h]);
        r.cq[h * dh + i] = std::fma(tau * ds, g, r.cq[h * dh + i]);  // row i of head h
        r.ck[h * dh + j] = std::fma(tau * ds, g, r.ck[h * dh + j]);  // column j of head h
      }
  }
  return r;
}

/// Per tile: dQ, dK from the raw Q, K of the tile (n x w each). Qh, Kh: n x w
/// scratch (the normalised Q and K). Row by row, so no pass strides over columns.
template <class T>
void xcaBackwardQK(CMatRef<T> Q, CMatRef<T> K, const XcaAttention<T>& att, const XcaBackwardSums<T>& s, MatRef<T> dQ,
                   MatRef<T> dK, MatRef<T> Qh, MatRef<T> Kh) {
  const Index w = att.A.rows(), dh = att.A.cols(), heads = w / dh;
  Qh = Q.array().rowwise() / att.rq.array();
  Kh = K.array().rowwise() / att.rk.array();
  bool done = false;
  if constexpr (std::is_same_v<T, float>) {
    if (detail::headsOnKernel<T>(dh)) {
      done = true;
      // tau_h dS_h^T (dh x w, head h at column h dh) and tau_h dS_h (w x dh)
      float* bq = detail::scratch(1, size_t(w * dh));
      float* bk = detail::scratch(2, size_t(w * dh));
      for (Index r = 0; r < w; ++r)
        for (Index j = 0; j < dh; ++j) bk[r * dh + j] = att.tau[r / dh] * s.dS(r, j);
      gemm::transpose(bk, w, dh, dh, bq, w);
      for (Index h = 0; h < heads; ++h) {
        gemm::product(Kh.rows(), dh, dh, Kh.data() + h * dh, Kh.outerStride(), 1, bq + h * dh, w, dQ.data() + h * dh,
                      dQ.outerStride(), nullptr, false);
        gemm::product(Qh.rows(), dh, dh, Qh.data() + h * dh, Qh.outerStride(), 1, bk + h * dh * dh, dh,
                      dK.data() + h * dh, dK.outerStride(), nullptr, false);
      }
    }
  }
  for (Index h = 0; h < heads && !done; ++h) {
    const T tau = att.tau[h];
    auto dS = s.dS.middleRows(h * dh, dh);
    dQ.middleCols(h * dh, dh).noalias() = tau * Kh.middleCols(h * dh, dh) * dS.transpose();
    dK.middleCols(h * dh, dh).noalias() = tau * Qh.middleCols(h * dh, dh) * dS;
  }
  // (dQ - Qh cq) / rq per column, or dQ / floor where the column's norm is at the floor
  const auto finish = [&](MatRef<T> d, const MatRef<T>& hat, const RowVec<T>& r, const RowVec<T>& c) {
    const auto live = (r.array() > T(kXcaNormFloor));
    for (Index i = 0; i < d.rows(); ++i)
      d.row(i).array() = live.select((d.row(i).array() - hat.row(i).array() * c.array()) / r.array(),
                                     d.row(i).array() / T(kXcaNormFloor));
  };
  finish(dQ, Qh, att.rq, s.cq);
  finish(dK, Kh, att.rk, s.ck);
}

}  // namespace st::ops
