// model/gemm.h: the float product's arithmetic (one fused multiply-add chain per
// element, bit for bit), its transposition, and the ops and network on it against
// the same on Eigen's products.
#include <gtest/gtest.h>

#include <cmath>

#include "model/gemm.h"
#include "model/network.h"
#include "model/ops.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

using test::randomMat;

Mat<float> randomF(Index r, Index c, uint64_t seed) { return randomMat(r, c, seed).cast<float>(); }

/// gemm::product's contract, element by element.
void reference(Index M, Index N, Index K, const float* A, Index aRow, Index aK, const float* B, Index ldb, float* C,
               Index ldc, const float* bias, bool accumulate) {
  for (Index r = 0; r < M; ++r)
    for (Index j = 0; j < N; ++j) {
      float acc = 0.0f;
      for (Index k = 0; k < K; ++k) acc = std::fma(A[r * aRow + k * aK], B[k * ldb + j], acc);
      float& c = C[r * ldc + j];
      c = accumulate ? c + acc : bias ? acc + bias[j] : acc;
    }
}

/// Restores the kernel's switch at the end of a test.
struct KernelSwitch {
  bool was = gemm::available();
  ~KernelSwitch() { gemm::setEnabled(was); }
};

TEST(Gemm, EveryElementIsOneFusedChainInOrder) {
  // row blocks of 6 and their remainders, column panels of 64 and of 16-48, depths
  // from 1 up, A read by rows and by columns, strided rows; plain, bias, accumulate
  for (Index M : {1, 5, 6, 7, 13, 40})
    for (Index N : {16, 32, 48, 64, 80, 112, 192})
      for (Index K : {1, 3, 64, 131})
        for (int mode = 0; mode < 3; ++mode)
          for (bool byRows : {true, false}) {
            SCOPED_TRACE(testing::Message() << M << " x " << N << " x " << K << " mode " << mode << " rows " << byRows);
            const Index lda = (byRows ? K : M) + 3, ldb = N + 5, ldc = N + 16;
            const Mat<float> A = randomF(byRows ? M : K, lda, M + 10 * N + K), B = randomF(K, ldb, 7 * K + N);
            const Mat<float> bias = randomF(1, N, 3), C0 = randomF(M, ldc, 11);
            const Index aRow = byRows ? lda : 1, aK = byRows ? 1 : lda;
            const float* b = mode == 1 ? bias.data() : nullptr;
            Mat<float> got = C0, want = C0;
            gemm::product(M, N, K, A.data(), aRow, aK, B.data(), ldb, got.data(), ldc, b, mode == 2);
            reference(M, N, K, A.data(), aRow, aK, B.data(), ldb, want.data(), ldc, b, mode == 2);
            ASSERT_EQ(got, want);  // including the columns past N, untouched
          }
}

TEST(Gemm, TransposeTransposes) {
  for (auto [rows, cols] : {std::pair<Index, Index>{16, 16}, {64, 192}, {256, 64}, {17, 35}, {3, 64}, {64, 3}}) {
    const Mat<float> src = randomF(rows, cols + 2, rows + cols);
    Mat<float> dst = Mat<float>::Constant(cols, rows + 1, -7.0f);
    gemm::transpose(src.data(), rows, cols, src.cols(), dst.data(), dst.cols());
    EXPECT_EQ(Mat<float>(dst.leftCols(rows)), Mat<float>(src.leftCols(cols).transpose())) << rows << " x " << cols;
    EXPECT_TRUE((dst.col(rows).array() == -7.0f).all());
  }
}

TEST(Gemm, LinearOpsAgreeWithEigensProducts) {
  // ops.h's three products on the kernel (where it is compiled in) and on Eigen:
  // the same sums, where Eigen's main path also adds each element's terms in order
  // from zero the same bits, else (its remainder paths, its blocking of long sums)
  // equal to float rounding
  if (!gemm::available()) GTEST_SKIP() << "the kernel needs AVX-512: ops.h uses Eigen only";
  KernelSwitch keep;
  float differ = 0;
  for (auto [n, in, out] : {std::tuple<Index, Index, Index>{77, 48, 80}, {256, 64, 64}, {90, 256, 64}}) {
    SCOPED_TRACE(testing::Message() << n << " x " << in << " -> " << out);
    const Mat<float> X = randomF(n, in, 1), W = randomF(out, in, 2), dY = randomF(n, out, 3);
    const RowVec<float> b = randomF(1, out, 4);
    auto run = [&](bool kernel) {
      gemm::setEnabled(kernel);
      Mat<float> Y(n, out), dX(n, in), dW = randomF(out, in, 5);
      RowVec<float> db = RowVec<float>::Zero(out);
      ops::linearForward<float>(X, W, b, Y);
      ops::linearBackwardParams<float>(X, dY, MatMap<float>(dW.data(), out, in), VecMap<float>(db.data(), out));
      ops::linearBackwardInput<float>(dY, W, dX);
      return std::make_tuple(Y, dW, dX, db);
    };
    const auto [Y1, dW1, dX1, db1] = run(true);
    const auto [Y0, dW0, dX0, db0] = run(false);
    EXPECT_LT((Y1 - Y0).norm() / Y0.norm(), 1e-6);
    EXPECT_LT((dW1 - dW0).norm() / dW0.norm(), 1e-6);
    EXPECT_LT((dX1 - dX0).norm() / dX0.norm(), 1e-6);
    EXPECT_EQ(db1, db0);  // column sums: the same loop either way
    differ += (Y1 - Y0).cwiseAbs().maxCoeff() + (dW1 - dW0).cwiseAbs().maxCoeff() + (dX1 - dX0).cwiseAbs().maxCoeff();
  }
  EXPECT_GT(differ, 0.0f) << "the two paths should differ in rounding somewhere (else the switch did nothing)";
}

TEST(Gemm, AWeightThatStartsAnywhereGivesTheSameBits) {
  // weights lie in the parameter buffer at any offset; linearBackwardInput reads a
  // misaligned one through an aligned copy, linearForward through its transpose
  const Index n = 50, in = 64, out = 48;
  const Mat<float> W = randomF(out, in, 8), dY = randomF(n, out, 9), X = randomF(n, in, 10);
  const RowVec<float> b = randomF(1, out, 11);
  Mat<float> dXa(n, in), Ya(n, out);
  ops::linearBackwardInput<float>(dY, W, dXa);
  ops::linearForward<float>(X, W, b, Ya);
  std::vector<float> buffer(size_t(W.size() + 16));
  for (Index shift : {1, 4, 8}) {
    Eigen::Map<Mat<float>> moved(buffer.data() + shift, out, in);
    moved = W;
    Mat<float> dX(n, in), Y(n, out);
    ops::linearBackwardInput<float>(dY, CMatMap<float>(moved.data(), out, in), dX);
    ops::linearForward<float>(X, CMatMap<float>(moved.data(), out, in), b, Y);
    EXPECT_EQ(dX, dXa) << "shift " << shift;
    EXPECT_EQ(Y, Ya) << "shift " << shift;
  }
}

TEST(Gemm, ATrainingStepOnTheKernelAgreesWithEigen) {
  // width 32, 2 heads: every block product's output and the attention's heads are
  // multiples of 16 wide, so run on the kernel
  if (!gemm::available()) GTEST_SKIP() << "the kernel needs AVX-512: ops.h uses Eigen only";
  KernelSwitch keep;
  ModelConfig c = test::tinyConfig();
  c.width = 32;
  c.heads = 2;
  c.codeSize = 16;
  const Parameters<float> p = test::randomParameters(c, 21, 0.1).cast<float>();
  const ShapeSample<double> sd = test::randomSample(300, 200, 22);
  const ShapeSample<float> s{sd.encoderPositions.cast<float>(), sd.encoderOffsets.cast<float>(),
                             sd.decoderPositions.cast<float>(), sd.decoderOffsets.cast<float>()};
  ChunkOptions o;
  o.chunk = 64;
  auto run = [&](bool kernel) {
    gemm::setEnabled(kernel);
    Parameters<float> g(p.layout);
    const float loss = lossAndGradient(p, s, g, 1.0f, o);
    const RowVec<float> z = encode(p, s.encoderPositions, s.encoderOffsets, o);
    return std::make_tuple(loss,
                           Eigen::VectorXf(Eigen::Map<const Eigen::VectorXf>(g.values.data(), Index(g.values.size()))),
                           Mat<float>(decode(p, DecoderCodes<float>::global(z), s.decoderPositions, o)));
  };
  const auto [l1, g1, d1] = run(true);
  const auto [l0, g0, d0] = run(false);
  EXPECT_NEAR(l1, l0, 1e-5 * std::abs(l0));
  EXPECT_LT((g1 - g0).norm() / g0.norm(), 1e-5);
  EXPECT_LT((d1 - d0).norm() / d0.norm(), 1e-5);
  EXPECT_NE(g1, g0) << "the kernel should have run (and rounded differently somewhere)";
}

}  // namespace
}  // namespace st
