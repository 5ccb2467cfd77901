// GCC 12 warns inside its own AVX-512 shuffle intrinsics (avx512fintrin.h: `__Y` "is
// used uninitialized", the undefined vector they pass as the unused mask source);
// the pragma must precede the first include of those headers.
#pragma GCC diagnostic ignored "-Wuninitialized"
#include "model/gemm.h"

#include <atomic>
#include <cmath>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace st::gemm {

namespace {
std::atomic<bool> enabled{true};
}  // namespace
void setEnabled(bool on) { enabled.store(on, std::memory_order_relaxed); }

#if defined(__AVX512F__)
bool available() { return enabled.load(std::memory_order_relaxed); }

namespace {

/// An MR x (16 NV) block of C: MR x NV accumulators in registers (at most 24 of the
/// 32), NV loads of B's row k and MR broadcasts of A per k.
template <int MR, int NV, bool Accumulate, bool Bias>
inline void block(const float* A, Index aRow, Index aK, const float* B, Index ldb, Index K, float* C, Index ldc,
                  const float* bias) {
  __m512 acc[MR][NV];
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (Index k = 0; k < K; ++k) {
    __m512 b[NV];
    for (int v = 0; v < NV; ++v) b[v] = _mm512_loadu_ps(B + k * ldb + 16 * v);
    for (int r = 0; r < MR; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * aRow + k * aK]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(a, b[v], acc[r][v]);
    }
  }
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v) {
      float* c = C + r * ldc + 16 * v;
      __m512 x = acc[r][v];
      if constexpr (Accumulate)
        x = _mm512_add_ps(_mm512_loadu_ps(c), x);
      else if constexpr (Bias)
        x = _mm512_add_ps(x, _mm512_loadu_ps(bias + 16 * v));
      _mm512_storeu_ps(c, x);
    }
}

/// The last m rows of a panel, m < R: one block of exactly m rows.
template <int R, int NV, bool Accumulate, bool Bias>
inline void lastRows(Index m, const float* A, Index aRow, Index aK, const float* B, Index ldb, Index K, float* C,
                     Index ldc, const float* bias) {
  if constexpr (R > 1) {
    if (m == R - 1)
      block<R - 1, NV, Accumulate, Bias>(A, aRow, aK, B, ldb, K, C, ldc, bias);
    else
      lastRows<R - 1, NV, Accumulate, Bias>(m, A, aRow, aK, B, ldb, K, C, ldc, bias);
  }
}

/// All M rows of a 16 NV wide column panel, MR rows at a time: at least 12
/// accumulators where the panel is narrow (two FMA pipes of 4 cycles' latency
/// need 8 independent chains), at most 24; what is left, 6 rows at a time, then
/// the last 1-5 rows.
template <int NV, bool Accumulate, bool Bias>
void panel(Index M, const float* A, Index aRow, Index aK, const float* B, Index ldb, Index K, float* C, Index ldc,
           const float* bias) {
  constexpr int MR = NV == 1 ? 12 : NV == 2 ? 8 : 6;
  Index r = 0;
  for (; r + MR <= M; r += MR)
    block<MR, NV, Accumulate, Bias>(A + r * aRow, aRow, aK, B, ldb, K, C + r * ldc, ldc, bias);
  for (; r + 6 <= M; r += 6) block<6, NV, Accumulate, Bias>(A + r * aRow, aRow, aK, B, ldb, K, C + r * ldc, ldc, bias);
  lastRows<6, NV, Accumulate, Bias>(M - r, A + r * aRow, aRow, aK, B, ldb, K, C + r * ldc, ldc, bias);
}

/// Column panels of 64 (the last one 16, 32 or 48): a panel's rows of B stay in the
/// first-level cache while every row of A passes.
template <bool Accumulate, bool Bias>
void panels(Index M, Index N, Index K, const float* A, Index aRow, Index aK, const float* B, Index ldb, float* C,
            Index ldc, const float* bias) {
  Index j = 0;
  const auto at = [&](Index col) { return Bias ? bias + col : nullptr; };
  for (; j + 64 <= N; j += 64) panel<4, Accumulate, Bias>(M, A, aRow, aK, B + j, ldb, K, C + j, ldc, at(j));
  switch ((N - j) / 16) {
    case 3:
      panel<3, Accumulate, Bias>(M, A, aRow, aK, B + j, ldb, K, C + j, ldc, at(j));
      break;
    case 2:
      panel<2, Accumulate, Bias>(M, A, aRow, aK, B + j, ldb, K, C + j, ldc, at(j));
      break;
    case 1:
      panel<1, Accumulate, Bias>(M, A, aRow, aK, B + j, ldb, K, C + j, ldc, at(j));
      break;
    default:
      break;
  }
}

/// dst (16 x 16, row stride ldd) = transpose of src (16 x 16, row stride lds).
inline void transpose16(const float* src, Index lds, float* dst, Index ldd) {
  __m512 r[16], t[16];
  for (int i = 0; i < 16; ++i) r[i] = _mm512_loadu_ps(src + i * lds);
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {
    r[i] = _mm512_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 1] = _mm512_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    r[i + 2] = _mm512_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 3] = _mm512_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int h = 0; h < 16; h += 8)
    for (int i = 0; i < 4; ++i) {
      t[h + i] = _mm512_shuffle_f32x4(r[h + i], r[h + i + 4], 0x88);
      t[h + i + 4] = _mm512_shuffle_f32x4(r[h + i], r[h + i + 4], 0xdd);
    }
  for (int i = 0; i < 8; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0x88);
    r[i + 8] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0xdd);
  }
  for (int i = 0; i < 16; ++i) _mm512_storeu_ps(dst + i * ldd, r[i]);
}

}  // namespace

void product(Index M, Index N, Index K, const float* A, Index aRow, Index aK, const float* B, Index ldb, float* C,
             Index ldc, const float* bias, bool accumulate) {
  if (accumulate)
    panels<true, false>(M, N, K, A, aRow, aK, B, ldb, C, ldc, nullptr);
  else if (bias)
    panels<false, true>(M, N, K, A, aRow, aK, B, ldb, C, ldc, bias);
  else
    panels<false, false>(M, N, K, A, aRow, aK, B, ldb, C, ldc, nullptr);
}

void transpose(const float* src, Index rows, Index cols, Index lds, float* dst, Index ldd) {
  const Index R = rows - rows % 16, Cc = cols - cols % 16;
  for (Index i = 0; i < R; i += 16)
    for (Index j = 0; j < Cc; j += 16) transpose16(src + i * lds + j, lds, dst + j * ldd + i, ldd);
  for (Index i = 0; i < rows; ++i)
    for (Index j = (i < R ? Cc : 0); j < cols; ++j) dst[j * ldd + i] = src[i * lds + j];
}

#else
bool available() { return false; }

// The same arithmetic, element by element (for tests on machines without AVX-512;
// ops.h does not call it there).
void product(Index M, Index N, Index K, const float* A, Index aRow, Index aK, const float* B, Index ldb, float* C,
             Index ldc, const float* bias, bool accumulate) {
  for (Index r = 0; r < M; ++r)
    for (Index j = 0; j < N; ++j) {
      float acc = 0.0f;
      for (Index k = 0; k < K; ++k) acc = std::fma(A[r * aRow + k * aK], B[k * ldb + j], acc);
      float& c = C[r * ldc + j];
      c = accumulate ? c + acc : bias ? acc + bias[j] : acc;
    }
}

void transpose(const float* src, Index rows, Index cols, Index lds, float* dst, Index ldd) {
  for (Index i = 0; i < rows; ++i)
    for (Index j = 0; j < cols; ++j) dst[j * ldd + i] = src[i * lds + j];
}
#endif

}  // namespace st::gemm
