// The engine's float matrix product: an AVX-512 register-blocked kernel that reads
// both operands where they lie (no packing) and writes its destination once (no
// zeroing first). Where AVX-512 is missing, or a product's output width is not a
// multiple of 16, ops.h uses Eigen instead (see available()).
//
// Arithmetic: every output element is one chain of fused multiply-adds over k in
// order, started from zero, then added to the destination (accumulate) or to the
// bias. The order does not depend on the product's size or on where an element
// lies in it, so a row's values are the same whichever tile it is computed in.
#pragma once
#include "model/tensor.h"

namespace st::gemm {

/// Whether ops.h uses the kernel: compiled in (AVX-512F) and not switched off. The
/// same switch governs ops.h's AVX-512 row-wise passes (LayerNorm, GELU).
bool available();
/// Switches the kernel (and ops.h's row-wise passes) off, Eigen everywhere, or back
/// on, for the whole process: for benchmarks and tests that compare the two. Not
/// while a product runs.
void setEnabled(bool on);

/// C[r, j] = (bias[j] +) sum_k a(r, k) B[k, j]     (accumulate false)
/// C[r, j] += sum_k a(r, k) B[k, j]                 (accumulate true; bias must be null)
/// for r < M, j < N, k < K, where a(r, k) = A[r * aRow + k * aK], B[k, j] = B[k * ldb + j]
/// and C[r, j] = C[r * ldc + j]. N must be a multiple of 16; available() must be true.
void product(Index M, Index N, Index K, const float* A, Index aRow, Index aK, const float* B, Index ldb, float* C,
             Index ldc, const float* bias, bool accumulate);

/// dst (cols x rows, row stride ldd) = the transpose of src (rows x cols, row stride lds).
void transpose(const float* src, Index rows, Index cols, Index lds, float* dst, Index ldd);

}  // namespace st::gemm
