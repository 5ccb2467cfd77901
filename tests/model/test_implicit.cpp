#include <gtest/gtest.h>
#include <tbb/task_arena.h>

#include <cmath>

#include "model/errors.h"
#include "model/implicit.h"
#include "model/init.h"

namespace st {
namespace {

ImplicitConfig tinyImplicit(int skip = 2) {
  ImplicitConfig c;
  c.codeSize = 3;
  c.width = 9;
  c.layers = 4;
  c.skip = skip;
  c.positionCenter[0] = 1;
  c.positionCenter[1] = -2;
  c.positionScale = 3;
  c.offsetScale = 0.5;
  return c;
}

/// Random weights (all of them, biases too) in double.
ImplicitNet<double> randomNet(const ImplicitConfig& c, uint64_t seed) {
  ImplicitNet<double> net(c);
  Rng r(seed);
  for (double& v : net.values) v = r.normal() * 0.6;
  return net;
}

Mat<double> randomRows(Index n, uint64_t seed, double scale) {
  Rng r(seed);
  Mat<double> m(n, 3);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = r.normal() * scale;
  return m;
}

TEST(Implicit, LayersHaveTheDocumentedShapes) {
  const ImplicitConfig c;  // 8 x 256, skip at 4, code 64
  const auto L = implicitLayers(c);
  ASSERT_EQ(L.size(), 8u);
  EXPECT_EQ(L[0].in, 67);
  EXPECT_EQ(L[3].out, 256 - 67);  // narrower before the skip
  EXPECT_EQ(L[4].in, 256);
  EXPECT_EQ(L[7].out, 3);
  EXPECT_EQ(L[1].weight, L[0].bias + 256);
  ImplicitConfig bad = c;
  bad.width = 60;
  EXPECT_THROW(implicitLayers(bad), ValueError);
  bad = c;
  bad.skip = 7;
  EXPECT_THROW(implicitLayers(bad), ValueError);
}

// Central differences of the loss in double, over every parameter and the code,
// on enough points for two tiles (the grouped accumulation).
void checkGradient(const ImplicitConfig& c) {
  const ImplicitNet<double> net = randomNet(c, 5);
  const Mat<double> P = randomRows(700, 6, 2.0), O = randomRows(700, 7, 0.4);
  RowVec<double> z(c.codeSize);
  for (int k = 0; k < c.codeSize; ++k) z[k] = 0.3 * k - 0.4;
  std::vector<double> g(net.size(), 0.0);
  RowVec<double> gz;
  const double w = 1.7;
  implicitLossAndGradient(net, P, O, z, &g, &gz, w);
  const double h = 1e-6;
  ImplicitNet<double> moved = net;
  double worst = 0;
  for (size_t i = 0; i < net.size(); ++i) {
    moved.values[i] = net.values[i] + h;
    const double up = implicitLossAndGradient(moved, P, O, z, nullptr, nullptr, 1.0);
    moved.values[i] = net.values[i] - h;
    const double down = implicitLossAndGradient(moved, P, O, z, nullptr, nullptr, 1.0);
    moved.values[i] = net.values[i];
    const double fd = w * (up - down) / (2 * h);
    worst = std::max(worst, std::abs(fd - g[i]) / std::max(1.0, std::abs(fd)));
  }
  EXPECT_LT(worst, 1e-6) << "parameters";
  ASSERT_EQ(gz.size(), c.codeSize);
  for (int k = 0; k < c.codeSize; ++k) {
    RowVec<double> a = z, b = z;
    a[k] += h;
    b[k] -= h;
    const double fd = w *
                      (implicitLossAndGradient(net, P, O, a, nullptr, nullptr, 1.0) -
                       implicitLossAndGradient(net, P, O, b, nullptr, nullptr, 1.0)) /
                      (2 * h);
    EXPECT_NEAR(gz[k], fd, 1e-6 * std::max(1.0, std::abs(fd))) << "code " << k;
  }
}

TEST(Implicit, GradientMatchesFiniteDifferencesWithSkip) { checkGradient(tinyImplicit(2)); }
TEST(Implicit, GradientMatchesFiniteDifferencesWithoutSkip) { checkGradient(tinyImplicit(0)); }

TEST(Implicit, LossIsTheMeanSquaredNormalisedErrorOfTheDecode) {
  const ImplicitConfig c = tinyImplicit();
  const ImplicitNet<double> net = randomNet(c, 11);
  const Mat<double> P = randomRows(1100, 12, 2.0), O = randomRows(1100, 13, 0.4);
  const RowVec<double> z = RowVec<double>::LinSpaced(c.codeSize, -1, 1);
  const Mat<double> d = implicitDecode(net, P, z);
  const double expected = ((d - O) / c.offsetScale).squaredNorm() / double(3 * P.rows());
  EXPECT_NEAR(implicitLossAndGradient(net, P, O, z, nullptr, nullptr, 1.0), expected, 1e-12 * expected);
  // a point's offset does not depend on the other points (no attention): decoding one alone agrees
  const Mat<double> one = implicitDecode(net, Mat<double>(P.row(777)), z);
  EXPECT_NEAR((one.row(0) - d.row(777)).norm(), 0.0, 1e-12);
}

TEST(Implicit, FloatAgreesWithDouble) {
  const ImplicitConfig c = tinyImplicit();
  const ImplicitNet<double> net = randomNet(c, 21);
  const Mat<double> P = randomRows(600, 22, 2.0);
  const RowVec<double> z = RowVec<double>::LinSpaced(c.codeSize, -0.5, 0.8);
  const Mat<double> a = implicitDecode(net, P, z);
  const Mat<float> b = implicitDecode(net.cast<float>(), Mat<float>(P.cast<float>()), RowVec<float>(z.cast<float>()));
  EXPECT_LT((a - b.cast<double>()).cwiseAbs().maxCoeff(), 1e-4 * std::max(1.0, a.cwiseAbs().maxCoeff()));
}

TEST(Implicit, OneAndTwoThreadsAreBitIdentical) {
  const ImplicitConfig c = tinyImplicit();
  const ImplicitNet<float> net = randomNet(c, 31).cast<float>();
  const Mat<float> P = randomRows(5000, 32, 2.0).cast<float>(), O = randomRows(5000, 33, 0.4).cast<float>();
  const RowVec<float> z = RowVec<float>::LinSpaced(c.codeSize, -0.5, 0.8);
  auto run = [&](int threads) {
    tbb::task_arena arena(threads);
    std::vector<float> g(net.size(), 0.0f);
    RowVec<float> gz;
    float loss = 0;
    arena.execute([&] { loss = implicitLossAndGradient(net, P, O, z, &g, &gz, 1.0f); });
    g.insert(g.end(), gz.data(), gz.data() + gz.size());
    g.push_back(loss);
    return g;
  };
  const auto a = run(1), b = run(2);
  ASSERT_EQ(a.size(), b.size());
  for (size_t i = 0; i < a.size(); ++i) ASSERT_EQ(a[i], b[i]) << i;
}

TEST(Implicit, InitialisedOffsetsStartSmall) {
  ImplicitConfig c;
  c.positionScale = 100;
  const ImplicitNet<float> net = initializeImplicit(c, 1);
  const Mat<float> P = (randomRows(300, 41, 50.0)).cast<float>();
  const Mat<float> d = implicitDecode(net, P, RowVec<float>(RowVec<float>::Zero(c.codeSize)));
  ASSERT_TRUE(d.allFinite());
  const double rms = std::sqrt(d.squaredNorm() / double(d.size()));
  EXPECT_GT(rms, 0.0);
  EXPECT_LT(rms, 0.5);  // in units of offset_scale (1): the net starts near the mean shape
  EXPECT_EQ(initializeImplicit(c, 1).values, net.values);
  EXPECT_NE(initializeImplicit(c, 2).values, net.values);
}

}  // namespace
}  // namespace st
