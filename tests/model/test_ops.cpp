// Finite-difference gradient tests (double) for every op in model/ops.h.
#include <gtest/gtest.h>

#include "model/ops.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

using test::numericGradient;
using test::randomMat;
using test::relativeError;

constexpr double kTol = 1e-6;

// Scalar test loss: sum(Y .* R) for a fixed random R.
double contract(const MatD& Y, const MatD& R) { return (Y.array() * R.array()).sum(); }

TEST(Ops, LinearGradients) {
  MatD X = randomMat(5, 4, 1), W = randomMat(3, 4, 2), R = randomMat(5, 3, 3);
  RowVec<double> b = randomMat(1, 3, 4);
  auto f = [&] {
    MatD Y(5, 3);
    ops::linearForward<double>(X, W, b, Y);
    return contract(Y, R);
  };
  MatD dW = MatD::Zero(3, 4), dX(5, 4);
  RowVec<double> db = RowVec<double>::Zero(3);
  ops::linearBackwardParams<double>(X, R, MatMap<double>(dW.data(), 3, 4), VecMap<double>(db.data(), 3));
  ops::linearBackwardInput<double>(R, W, dX);
  EXPECT_LT(relativeError(dX.data(), numericGradient(f, X.data(), X.size()).data(), X.size()), kTol);
  EXPECT_LT(relativeError(dW.data(), numericGradient(f, W.data(), W.size()).data(), W.size()), kTol);
  EXPECT_LT(relativeError(db.data(), numericGradient(f, b.data(), b.size()).data(), b.size()), kTol);
  // accumulation: a second call adds the same again
  MatD dW2 = dW;
  ops::linearBackwardParams<double>(X, R, MatMap<double>(dW2.data(), 3, 4), VecMap<double>(db.data(), 3));
  EXPECT_NEAR((dW2 - 2 * dW).norm(), 0.0, 1e-12);
}

TEST(Ops, GeluMatchesTanhFormAndGradient) {
  MatD X = randomMat(6, 5, 5, 2.0), R = randomMat(6, 5, 6);
  MatD Y(6, 5);
  ops::geluForward<double>(X, Y);
  for (Index i = 0; i < X.size(); ++i) {
    const double x = X.data()[i];
    const double ref = 0.5 * x * (1 + std::tanh(std::sqrt(2 / M_PI) * (x + 0.044715 * x * x * x)));
    EXPECT_NEAR(Y.data()[i], ref, 1e-15);
  }
  auto f = [&] {
    MatD Z(6, 5);
    ops::geluForward<double>(X, Z);
    return contract(Z, R);
  };
  MatD dX(6, 5);
  ops::geluBackward<double>(X, R, dX);
  EXPECT_LT(relativeError(dX.data(), numericGradient(f, X.data(), X.size()).data(), X.size()), kTol);
}

// The fused backward sweeps against finite differences in double: y = x + gamma .* (z + b)
// per row gives scaleRowsBackward's D = dL/dz, dgamma and db; y = GELU(z + b) gives
// geluBackwardSums' dX and db.
TEST(Ops, FusedBackwardSweepsMatchFiniteDifferences) {
  const Index n = 5, w = 4;
  MatD X = randomMat(n, w, 41), Z = randomMat(n, w, 42, 2.0), R = randomMat(n, w, 43);
  RowVec<double> g = randomMat(1, w, 44), b = randomMat(1, w, 45);
  auto scaled = [&] {
    const MatD u = Z.rowwise() + b;
    return contract(X + MatD(u.array().rowwise() * g.array()), R);
  };
  const MatD U = Z.rowwise() + b;
  MatD D(n, w);
  RowVec<double> dg = RowVec<double>::Zero(w), db = RowVec<double>::Zero(w);
  VecMap<double> dgm(dg.data(), w), dbm(db.data(), w);
  ops::scaleRowsBackward<double>(R, U, g, &dgm, D, &dbm);
  EXPECT_LT(relativeError(D.data(), numericGradient(scaled, Z.data(), Z.size()).data(), Z.size()), kTol);
  EXPECT_LT(relativeError(dg.data(), numericGradient(scaled, g.data(), g.size()).data(), w), kTol);
  EXPECT_LT(relativeError(db.data(), numericGradient(scaled, b.data(), b.size()).data(), w), kTol);
  auto gelu = [&] {
    MatD y(n, w);
    ops::geluForward<double>(MatD(Z.rowwise() + b), y);
    return contract(y, R);
  };
  const MatD A = Z.rowwise() + b;
  MatD H(n, w), S(n, w), dA(n, w);
  ops::geluForwardKeep<double>(A, H, S);
  const CMatRef<double> Sref(S);
  for (const CMatRef<double>* gate : {&Sref, static_cast<const CMatRef<double>*>(nullptr)}) {
    RowVec<double> dbg = RowVec<double>::Zero(w);
    VecMap<double> dbgm(dbg.data(), w);
    ops::geluBackwardSums<double>(A, gate, R, dA, &dbgm);
    EXPECT_LT(relativeError(dA.data(), numericGradient(gelu, Z.data(), Z.size()).data(), Z.size()), kTol);
    EXPECT_LT(relativeError(dbg.data(), numericGradient(gelu, b.data(), b.size()).data(), w), kTol);
  }
}

// The forms that pass what the backward needs from the forward to the backward give
// the one-pass forms' values bit for bit (kept blocks use them, recomputed blocks do
// not), in float on the AVX-512 rows (64 wide), on a width that is not a multiple of
// 16 (Eigen's tanh) and in double. On the AVX-512 rows the kept values are the
// derivative itself: the backward then does not read X.
template <class T>
void expectGeluKeptFormsEqual(Index cols) {
  const Mat<T> X = (randomMat(7, cols, 9, 3.0)).cast<T>(), dY = randomMat(7, cols, 10).cast<T>();
  Mat<T> Y(7, cols), Y2(7, cols), th(7, cols), dX(7, cols), dX2(7, cols);
  ops::geluForward<T>(X, Y);
  ops::geluForwardKeep<T>(X, Y2, th);
  EXPECT_TRUE((Y.array() == Y2.array()).all());
  ops::geluBackward<T>(X, dY, dX);
  ops::geluBackward<T>(X, th, dY, dX2);
  EXPECT_TRUE((dX.array() == dX2.array()).all());
  dX2 = dY;  // in place
  ops::geluBackward<T>(X, th, dX2, dX2);
  EXPECT_TRUE((dX.array() == dX2.array()).all());
  if (ops::detail::rowsOnKernel<T>(cols)) {
    const Mat<T> ones = Mat<T>::Ones(7, cols), zeros = Mat<T>::Zero(7, cols);
    ops::geluBackward<T>(X, ones, dX2);
    EXPECT_TRUE((th.array() == dX2.array()).all());  // the derivative, bit for bit
    ops::geluBackward<T>(zeros, th, dY, dX2);        // X not read
    EXPECT_TRUE((dX.array() == dX2.array()).all());
  }
}
TEST(Ops, GeluKeptFormsEqualTheOnePassForms) {
  expectGeluKeptFormsEqual<float>(64);
  expectGeluKeptFormsEqual<float>(37);
  expectGeluKeptFormsEqual<double>(21);
}

// GELU and its derivative in float, on every path the engine has for it (the AVX-512
// rows where they exist, Eigen's tanh otherwise), against the double definition:
// within a few float roundings of the value and of the derivative, over the whole
// range including the far tails and zero.
TEST(Ops, GeluInFloatMatchesTheDefinition) {
  for (bool kernel : {true, false}) {
    gemm::setEnabled(kernel);
    const Index n = 40, w = 64;
    Mat<float> X(n, w);
    for (Index i = 0; i < X.size(); ++i) X.data()[i] = float(-14.0 + 28.0 * double(i) / double(X.size() - 1));
    const float tails[] = {0.0f,   -0.0f, 1e-30f, -1e-30f, 1e-4f,  -1e-4f, 30.0f,
                           -30.0f, 1e4f,  -1e4f,  3e38f,   -3e38f, 1e20f,  -1e20f};
    for (size_t k = 0; k < std::size(tails); ++k) X.data()[k * 7] = tails[k];
    const Mat<float> dY = Mat<float>::Constant(n, w, 1.0f);
    Mat<float> Y(n, w), dX(n, w);
    ops::geluForward<float>(X, Y);
    ops::geluBackward<float>(X, dY, dX);
    for (Index i = 0; i < X.size(); ++i) {
      const double x = X.data()[i], u = std::sqrt(2 / M_PI) * (x + 0.044715 * x * x * x);
      const double th = std::isfinite(u) ? std::tanh(u) : (u > 0 ? 1.0 : -1.0);
      const double y = 0.5 * x * (1 + th);
      const double dy =
          0.5 * (1 + th) +
          (std::abs(x) < 1e3 ? 0.5 * x * (1 - th * th) * std::sqrt(2 / M_PI) * (1 + 3 * 0.044715 * x * x) : 0.0);
      EXPECT_NEAR(Y.data()[i], y, 1e-6 * std::max(1.0, std::abs(y))) << "x = " << x << " kernel " << kernel;
      // the tanh form loses 1 +- tanh(u) to cancellation in float for |x| > ~4: its tails' derivative
      // is 0 where it is still ~3e-6
      EXPECT_NEAR(dX.data()[i], dy, kernel ? 2e-6 : 1e-5) << "x = " << x << " kernel " << kernel;
    }
  }
  gemm::setEnabled(true);
}

TEST(Ops, StreamingCopyCopies) {
  // 64-byte aligned rows a multiple of 16 wide (the streaming path where AVX-512 has it),
  // and an unaligned, odd-width block (the plain copy)
  const Mat<float> src = randomMat(9, 40, 11).cast<float>();
  Mat<float> dst = Mat<float>::Zero(9, 48);
  ops::copyStreaming<float>(dst.leftCols(32), src.leftCols(32));
  ops::copyStreaming<float>(dst.middleCols(33, 7), src.middleCols(33, 7));
  ops::streamFence();
  EXPECT_TRUE((dst.leftCols(32).array() == src.leftCols(32).array()).all());
  EXPECT_TRUE((dst.middleCols(33, 7).array() == src.middleCols(33, 7).array()).all());
  EXPECT_TRUE((dst.col(32).array() == 0.0f).all());
  EXPECT_TRUE((dst.rightCols(8).array() == 0.0f).all());
}

TEST(Ops, ReluGradientAwayFromKink) {
  MatD X = randomMat(6, 5, 7), R = randomMat(6, 5, 8);
  for (Index i = 0; i < X.size(); ++i)
    if (std::abs(X.data()[i]) < 1e-3) X.data()[i] = 0.5;  // the kink escape
  auto f = [&] {
    MatD Z(6, 5);
    ops::reluForward<double>(X, Z);
    return contract(Z, R);
  };
  MatD dX(6, 5);
  ops::reluBackward<double>(X, R, dX);
  EXPECT_LT(relativeError(dX.data(), numericGradient(f, X.data(), X.size()).data(), X.size()), kTol);
}

TEST(Ops, LayerNormForwardAndGradients) {
  const double eps = 1e-6;
  MatD X = randomMat(7, 6, 9, 3.0), R = randomMat(7, 6, 10);
  RowVec<double> g = randomMat(1, 6, 11), b = randomMat(1, 6, 12);
  auto run = [&](MatD& Xh, RowVec<double>& rs, MatD& Y) {
    Xh.resize(7, 6);
    rs.resize(7);
    Y.resize(7, 6);
    ops::layerNormForward<double>(X, g, b, eps, Xh, rs, Y);
  };
  MatD Xh, Y;
  RowVec<double> rs;
  run(Xh, rs, Y);
  // forward against the definition
  for (Index i = 0; i < 7; ++i) {
    const double m = X.row(i).mean();
    const double v = (X.row(i).array() - m).square().mean();
    for (Index j = 0; j < 6; ++j) EXPECT_NEAR(Y(i, j), (X(i, j) - m) / std::sqrt(v + eps) * g[j] + b[j], 1e-12);
  }
  auto f = [&] {
    MatD a, c;
    RowVec<double> r;
    run(a, r, c);
    return contract(c, R);
  };
  MatD dX(7, 6);
  RowVec<double> dg = RowVec<double>::Zero(6), db = RowVec<double>::Zero(6);
  ops::layerNormBackward<double>(Xh, rs, g, R, dg, db, dX);
  EXPECT_LT(relativeError(dX.data(), numericGradient(f, X.data(), X.size()).data(), X.size()), kTol);
  EXPECT_LT(relativeError(dg.data(), numericGradient(f, g.data(), g.size()).data(), g.size()), kTol);
  EXPECT_LT(relativeError(db.data(), numericGradient(f, b.data(), b.size()).data(), b.size()), kTol);
}

// The float row-wise passes (LayerNorm forward and backward, the fused scale and GELU
// backward sweeps) on the AVX-512 rows (64 wide) and on Eigen (40 wide, or the kernel
// switched off) against the same formulas in double: within float rounding, and the
// parameter gradients accumulate (a second call adds the same again).
float maxRelative(const Mat<float>& a, const MatD& b) {
  return float((a.cast<double>() - b).cwiseAbs().maxCoeff() / std::max(1.0, b.cwiseAbs().maxCoeff()));
}
TEST(Ops, RowPassesInFloatMatchDoubleOnEveryPath) {
  for (Index w : {Index(64), Index(40)})
    for (bool kernel : {true, false}) {
      gemm::setEnabled(kernel);
      SCOPED_TRACE("width " + std::to_string(w) + (kernel ? " kernel" : " eigen"));
      const Index n = 9;
      const MatD X = randomMat(n, w, 31, 3.0), dY = randomMat(n, w, 32), U = randomMat(n, w, 33);
      const RowVec<double> g = randomMat(1, w, 34), b = randomMat(1, w, 35);
      const Mat<float> Xf = X.cast<float>(), dYf = dY.cast<float>(), Uf = U.cast<float>();
      const RowVec<float> gf = g.cast<float>(), bf = b.cast<float>();
      // LayerNorm
      MatD Xh(n, w), Y(n, w), dX(n, w);
      RowVec<double> rs(n), dg = RowVec<double>::Zero(w), db = RowVec<double>::Zero(w);
      ops::layerNormForward<double>(X, g, b, 1e-6, Xh, rs, Y);
      ops::layerNormBackward<double>(Xh, rs, g, dY, dg, db, dX);
      Mat<float> Xhf(n, w), Yf(n, w), dXf(n, w);
      RowVec<float> rsf(n), dgf = RowVec<float>::Zero(w), dbf = RowVec<float>::Zero(w);
      ops::layerNormForward<float>(Xf, gf, bf, 1e-6f, Xhf, rsf, Yf);
      ops::layerNormBackward<float>(Xhf, rsf, gf, dYf, dgf, dbf, dXf);
      EXPECT_LT(maxRelative(Yf, Y), 2e-6);
      EXPECT_LT(maxRelative(Xhf, Xh), 2e-6);
      EXPECT_LT(maxRelative(dXf, dX), 2e-6);
      EXPECT_LT(maxRelative(dgf, dg), 2e-6);
      EXPECT_LT(maxRelative(dbf, db), 2e-6);
      const RowVec<float> dg1 = dgf, db1 = dbf;
      ops::layerNormBackward<float>(Xhf, rsf, gf, dYf, dgf, dbf, dXf);
      EXPECT_LT(maxRelative(dgf, 2 * dg1.cast<double>()), 1e-6);
      EXPECT_LT(maxRelative(dbf, 2 * db1.cast<double>()), 1e-6);
      // D = d .* gamma, dgamma += colsum(d .* u), db += colsum(D); D in place
      RowVec<float> sg = RowVec<float>::Zero(w), sb = RowVec<float>::Zero(w);
      VecMap<float> sgm(sg.data(), w), sbm(sb.data(), w);
      Mat<float> D = dYf;
      ops::scaleRowsBackward<float>(D, Uf, gf, &sgm, D, &sbm);
      const MatD Dd = dY.array().rowwise() * g.array();
      EXPECT_LT(maxRelative(D, Dd), 1e-6);
      EXPECT_LT(maxRelative(sg, (dY.array() * U.array()).colwise().sum().matrix()), 2e-6);
      EXPECT_LT(maxRelative(sb, Dd.colwise().sum()), 2e-6);
      // GELU backward with its bias sum, with and without the kept derivatives: the sums are dX's
      Mat<float> Hf(n, w), Sf(n, w), dA(n, w), dA2(n, w);
      ops::geluForwardKeep<float>(Xf, Hf, Sf);
      ops::geluBackward<float>(Xf, dYf, dA);
      RowVec<float> gs = RowVec<float>::Zero(w), gs2 = RowVec<float>::Zero(w);
      const CMatRef<float> Sref(Sf);
      VecMap<float> gsm(gs.data(), w), gsm2(gs2.data(), w);
      ops::geluBackwardSums<float>(Xf, &Sref, dYf, dA2, &gsm);
      EXPECT_TRUE((dA2.array() == dA.array()).all());
      ops::geluBackwardSums<float>(Xf, nullptr, dYf, dA2, &gsm2);
      EXPECT_TRUE((dA2.array() == dA.array()).all());
      EXPECT_TRUE((gs.array() == gs2.array()).all());
      EXPECT_LT(maxRelative(gs, dA.cast<double>().colwise().sum()), 1e-6);
    }
  gemm::setEnabled(true);
}

/// XCA over a whole set assembled from the tile pieces, with the set split into tiles.
struct XcaCase {
  int heads = 2;
  Index n = 11, w = 6, tile = 4;
  MatD Q, K, V, R;
  RowVec<double> tau;
  XcaCase() {
    Q = randomMat(n, w, 21);
    K = randomMat(n, w, 22);
    V = randomMat(n, w, 23);
    R = randomMat(n, w, 24);
    tau = randomMat(1, heads, 25) * 0.5;
    tau.array() += 1.0;
  }
  ops::XcaAttention<double> attention() const {
    const Index dh = w / heads;
    MatD G = MatD::Zero(w, dh);
    RowVec<double> qsq = RowVec<double>::Zero(w), ksq = RowVec<double>::Zero(w);
    for (Index b = 0; b < n; b += tile) {
      const Index m = std::min(tile, n - b);
      ops::xcaAccumulateStats<double>(Q.middleRows(b, m), K.middleRows(b, m), heads, G, qsq, ksq);
    }
    return ops::xcaAttention<double>(G, qsq, ksq, tau);
  }
  MatD forward() const {
    const auto att = attention();
    MatD O(n, w);
    for (Index b = 0; b < n; b += tile) {
      const Index m = std::min(tile, n - b);
      ops::xcaApply<double>(V.middleRows(b, m), att.A, O.middleRows(b, m));
    }
    return O;
  }
};

TEST(Ops, XcaForwardMatchesDefinition) {
  XcaCase c;
  const MatD O = c.forward();
  const Index dh = c.w / c.heads;
  for (int h = 0; h < c.heads; ++h) {
    MatD Qh = c.Q.middleCols(h * dh, dh), Kh = c.K.middleCols(h * dh, dh), Vh = c.V.middleCols(h * dh, dh);
    for (Index j = 0; j < dh; ++j) {
      Qh.col(j) /= Qh.col(j).norm();
      Kh.col(j) /= Kh.col(j).norm();
    }
    MatD S = c.tau[h] * Qh.transpose() * Kh;
    for (Index i = 0; i < dh; ++i) {
      S.row(i) = (S.row(i).array() - S.row(i).maxCoeff()).exp();
      S.row(i) /= S.row(i).sum();
    }
    const MatD ref = Vh * S.transpose();
    EXPECT_LT((O.middleCols(h * dh, dh) - ref).norm(), 1e-12 * ref.norm());
  }
}

TEST(Ops, XcaGradientsChunked) {
  XcaCase c;
  const auto att = c.attention();
  const Index dh = c.w / c.heads;
  // Pass A (per tile): dP sums and dV.
  MatD dP = MatD::Zero(c.w, dh), dV(c.n, c.w), dQ(c.n, c.w), dK(c.n, c.w);
  for (Index b = 0; b < c.n; b += c.tile) {
    const Index m = std::min(c.tile, c.n - b);
    ops::xcaBackwardTile<double>(c.R.middleRows(b, m), c.V.middleRows(b, m), att.A, dP, dV.middleRows(b, m));
  }
  const auto sums = ops::xcaBackwardReduce(att, dP);
  MatD qh(c.tile, c.w), kh(c.tile, c.w);
  for (Index b = 0; b < c.n; b += c.tile) {
    const Index m = std::min(c.tile, c.n - b);
    ops::xcaBackwardQK<double>(c.Q.middleRows(b, m), c.K.middleRows(b, m), att, sums, dQ.middleRows(b, m),
                               dK.middleRows(b, m), qh.topRows(m), kh.topRows(m));
  }
  auto f = [&] { return contract(c.forward(), c.R); };
  EXPECT_LT(relativeError(dQ.data(), numericGradient(f, c.Q.data(), c.Q.size()).data(), c.Q.size()), kTol);
  EXPECT_LT(relativeError(dK.data(), numericGradient(f, c.K.data(), c.K.size()).data(), c.K.size()), kTol);
  EXPECT_LT(relativeError(dV.data(), numericGradient(f, c.V.data(), c.V.size()).data(), c.V.size()), kTol);
  EXPECT_LT(relativeError(sums.dtau.data(), numericGradient(f, c.tau.data(), c.tau.size()).data(), c.tau.size()), kTol);
}

/// The attention's sums in float (the kernel's per-head products, or Eigen's), run
/// after run as a tile's sets give them, against the double sums.
TEST(Ops, XcaStatsInFloatMatchDoubleOnEveryPath) {
  for (bool kernel : {true, false}) {
    gemm::setEnabled(kernel);
    SCOPED_TRACE(kernel ? "kernel" : "eigen");
    const Index heads = 4, dh = 16, w = heads * dh, n = 70;
    const MatD Q = randomMat(n, w, 51, 2.0), K = randomMat(n, w, 52, 2.0);
    MatD G = MatD::Zero(w, dh), Gf = MatD::Zero(w, dh);
    RowVec<double> qsq = RowVec<double>::Zero(w), ksq = qsq, qsqf = qsq, ksqf = qsq;
    const Mat<float> Qf = Q.cast<float>(), Kf = K.cast<float>();
    for (Index b : {Index(0), Index(33)}) {  // two runs of one set, 33 and 37 tokens
      const Index m = b == 0 ? 33 : n - 33;
      ops::xcaAccumulateStats<double>(Q.middleRows(b, m), K.middleRows(b, m), int(heads), G, qsq, ksq);
      ops::xcaAccumulateStats<float>(Qf.middleRows(b, m), Kf.middleRows(b, m), int(heads), Gf, qsqf, ksqf);
    }
    EXPECT_LT((Gf - G).norm(), 1e-6 * G.norm());
    EXPECT_LT((qsqf - qsq).norm(), 1e-6 * qsq.norm());
    EXPECT_LT((ksqf - ksq).norm(), 1e-6 * ksq.norm());
    MatD ref = MatD::Zero(w, dh);  // the definition: G_h = Q_h^T K_h over all tokens
    for (Index h = 0; h < heads; ++h)
      ref.middleRows(h * dh, dh) = Q.middleCols(h * dh, dh).transpose() * K.middleCols(h * dh, dh);
    EXPECT_LT((G - ref).norm(), 1e-12 * ref.norm());
    EXPECT_LT((qsq - Q.colwise().squaredNorm()).norm(), 1e-12 * qsq.norm());
  }
  gemm::setEnabled(true);
}

/// The set-level backward reduction in float: the AVX-512 form (16 rows at a time)
/// gives the scalar loops' values bit for bit, and both are the double values to float
/// precision; one and two row groups per head, a mixed-sign dP.
TEST(Ops, XcaBackwardReduceInFloatIsTheSameOnEveryPath) {
  for (Index dh : {Index(16), Index(32)}) {
    SCOPED_TRACE("dh " + std::to_string(dh));
    const Index heads = 3, w = heads * dh;
    MatD G = randomMat(w, dh, 41, 20.0);
    const RowVec<double> qsq = randomMat(1, w, 42, 5.0).array().abs() + 1.0;
    const RowVec<double> ksq = randomMat(1, w, 43, 5.0).array().abs() + 1.0;
    const RowVec<double> tau = randomMat(1, heads, 44).array() + 1.5;
    const MatD dP = randomMat(w, dh, 45, 3.0);
    const auto attD = ops::xcaAttention<double>(G, qsq, ksq, tau);
    const auto ref = ops::xcaBackwardReduce(attD, dP);
    const auto att = ops::xcaAttention<float>(G, qsq, ksq, RowVec<float>(tau.cast<float>()));
    const Mat<float> dPf = dP.cast<float>();
    gemm::setEnabled(true);
    const auto kernel = ops::xcaBackwardReduce(att, dPf);
    gemm::setEnabled(false);
    const auto loops = ops::xcaBackwardReduce(att, dPf);
    gemm::setEnabled(true);
    EXPECT_EQ(kernel.dS, loops.dS);
    EXPECT_EQ(kernel.dtau, loops.dtau);
    EXPECT_EQ(kernel.cq, loops.cq);
    EXPECT_EQ(kernel.ck, loops.ck);
    EXPECT_LT((kernel.dS.cast<double>() - ref.dS).norm(), 1e-5 * ref.dS.norm());
    EXPECT_LT((kernel.dtau.cast<double>() - ref.dtau).norm(), 1e-5 * ref.dtau.norm());
    EXPECT_LT((kernel.cq.cast<double>() - ref.cq).norm(), 1e-5 * ref.cq.norm());
    EXPECT_LT((kernel.ck.cast<double>() - ref.ck).norm(), 1e-5 * ref.ck.norm());
  }
}

/// xcaBackwardQK against its formula, element by element, with a column of Q and one of K
/// whose norms are under the floor: dQ_h = (tau_h Khat_h dS_h^T - Qhat_h diag(cq)) / rq, and where a
/// column's norm is at the floor, only the first term over the floor.
template <class T>
void checkBackwardQKAtTheFloor(Index heads, Index dh, double tol) {
  const Index n = 21, w = heads * dh;
  uint64_t seed = 91;
  auto random = [&](Index r, Index c) { return Mat<T>(randomMat(r, c, seed++).cast<T>()); };
  Mat<T> Q = random(n, w), K = random(n, w);
  Q.col(1) *= T(1e-14);  // norms under the floor, but not zero: Qhat's column is not zero either
  K.col(w - 2) *= T(1e-14);
  ops::XcaAttention<T> att;
  att.A = random(w, dh);
  att.tau = random(1, heads).cwiseAbs();
  att.rq.resize(w);
  att.rk.resize(w);
  for (Index j = 0; j < w; ++j) {
    att.rq[j] = T(std::max(std::sqrt(double(Q.col(j).squaredNorm())), ops::kXcaNormFloor));
    att.rk[j] = T(std::max(std::sqrt(double(K.col(j).squaredNorm())), ops::kXcaNormFloor));
  }
  ops::XcaBackwardSums<T> sums;
  sums.dS = random(w, dh);
  sums.cq = random(1, w);
  sums.ck = random(1, w);
  Mat<T> dQ(n, w), dK(n, w), qh(n, w), kh(n, w);
  ops::xcaBackwardQK<T>(Q, K, att, sums, dQ, dK, qh, kh);
  for (Index i = 0; i < n; ++i)
    for (Index c = 0; c < w; ++c) {
      const Index h = c / dh, a = c % dh;
      double q = 0, k = 0, qs = 0, ks = 0;  // the sums and the sums of their terms' magnitudes
      for (Index b = 0; b < dh; ++b) {
        const double tq =
            double(att.tau[h]) * double(K(i, h * dh + b)) / double(att.rk[h * dh + b]) * double(sums.dS(c, b));
        const double tk =
            double(att.tau[h]) * double(Q(i, h * dh + b)) / double(att.rq[h * dh + b]) * double(sums.dS(h * dh + b, a));
        q += tq;
        k += tk;
        qs += std::abs(tq);
        ks += std::abs(tk);
      }
      const bool qLive = double(att.rq[c]) > ops::kXcaNormFloor, kLive = double(att.rk[c]) > ops::kXcaNormFloor;
      EXPECT_EQ(qLive, c != 1);
      EXPECT_EQ(kLive, c != w - 2);
      const double eq = qLive ? (q - double(Q(i, c)) / double(att.rq[c]) * double(sums.cq[c])) / double(att.rq[c])
                              : q / ops::kXcaNormFloor;
      const double ek = kLive ? (k - double(K(i, c)) / double(att.rk[c]) * double(sums.ck[c])) / double(att.rk[c])
                              : k / ops::kXcaNormFloor;
      const double sq = (qs + std::abs(double(Q(i, c)) / double(att.rq[c]) * double(sums.cq[c]))) /
                        std::max(double(att.rq[c]), ops::kXcaNormFloor),
                   sk = (ks + std::abs(double(K(i, c)) / double(att.rk[c]) * double(sums.ck[c]))) /
                        std::max(double(att.rk[c]), ops::kXcaNormFloor);
      EXPECT_NEAR(double(dQ(i, c)), eq, tol * sq) << i << " " << c;
      EXPECT_NEAR(double(dK(i, c)), ek, tol * sk) << i << " " << c;
    }
}

TEST(Ops, XcaBackwardQKAtTheNormFloorFollowsItsFormula) {
  checkBackwardQKAtTheFloor<double>(2, 3, 1e-12);
  checkBackwardQKAtTheFloor<float>(2, 16, 1e-5);  // heads 16 wide: the products on the kernel where it runs
}

TEST(Ops, XcaZeroColumnIsFinite) {
  XcaCase c;
  c.Q.col(1).setZero();  // a channel with no energy: the 1e-12 floor keeps it finite
  const MatD O = c.forward();
  EXPECT_TRUE(O.allFinite());
}

}  // namespace
}  // namespace st
