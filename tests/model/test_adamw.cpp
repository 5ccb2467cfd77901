#include <gtest/gtest.h>

#include "model/adamw.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

TEST(Adam, FirstStepMovesAgainstTheGradientByTheRate) {
  Adam<double> adam(2);
  std::vector<double> p{1.0, -1.0};
  const std::vector<double> g{0.5, -2.0};
  adam.step(p.data(), g.data(), 0.1);
  // the first bias-corrected step is lr * sign(g) (up to epsilon)
  EXPECT_NEAR(p[0], 0.9, 1e-7);
  EXPECT_NEAR(p[1], -0.9, 1e-7);
}

TEST(Adam, EqualsAdamWWithoutDecayBitForBit) {
  ModelConfig c = test::tinyConfig();
  auto layout = std::make_shared<const ParameterLayout>(c);
  Parameters<float> p(layout), g(layout);
  Rng rng(5);
  for (float& v : p.values) v = float(rng.normal());
  std::vector<float> q = p.values;
  AdamWOptions o;
  o.learningRate = 0.02;
  AdamW<float> adamw(*layout, o);
  Adam<float> adam(q.size());
  for (int t = 0; t < 4; ++t) {
    for (float& x : g.values) x = float(rng.normal());
    adamw.step(p, g);
    adam.step(q.data(), g.values.data(), 0.02);
  }
  EXPECT_EQ(p.values, q);
  EXPECT_EQ(adam.m, adamw.firstMoment());
  EXPECT_EQ(adam.v, adamw.secondMoment());
}

TEST(AdamW, MatchesReferenceUpdate) {
  ModelConfig c = test::tinyConfig();
  auto layout = std::make_shared<const ParameterLayout>(c);
  Parameters<double> p(layout), g(layout);
  Rng rng(3);
  for (double& v : p.values) v = rng.normal();
  const std::vector<double> p0 = p.values;
  AdamWOptions o;
  o.learningRate = 0.01;
  o.weightDecay = 0.1;
  AdamW<double> opt(*layout, o);
  std::vector<double> m(p0.size(), 0), v(p0.size(), 0), ref = p0;
  for (int t = 1; t <= 3; ++t) {
    for (double& x : g.values) x = rng.normal();
    opt.step(p, g);
    for (const TensorSlot& ts : layout->tensors())
      for (Index k = 0; k < ts.size(); ++k) {
        const size_t i = size_t(ts.offset + k);
        m[i] = 0.9 * m[i] + 0.1 * g.values[i];
        v[i] = 0.999 * v[i] + 0.001 * g.values[i] * g.values[i];
        const double mh = m[i] / (1 - std::pow(0.9, t)), vh = v[i] / (1 - std::pow(0.999, t));
        if (ts.decays()) ref[i] -= 0.01 * 0.1 * ref[i];
        ref[i] -= 0.01 * mh / (std::sqrt(vh) + 1e-8);
      }
  }
  for (size_t i = 0; i < ref.size(); ++i) ASSERT_NEAR(p.values[i], ref[i], 1e-12) << i;
  EXPECT_EQ(opt.steps(), 3);
}

TEST(AdamW, StepsOfAPartitionEqualTheWholeStep) {
  // the sharded optimizer of training across MPI ranks: each rank updates a slice
  ModelConfig c = test::tinyConfig();
  auto layout = std::make_shared<const ParameterLayout>(c);
  Parameters<float> whole(layout), g(layout);
  Rng rng(5);
  for (float& v : whole.values) v = float(rng.normal());
  Parameters<float> parts = whole;
  AdamWOptions o;
  o.weightDecay = 0.05;
  AdamW<float> a(*layout, o), b(*layout, o);
  const size_t P = whole.values.size(), cut1 = P / 3, cut2 = 2 * P / 3 + 1;
  for (int t = 0; t < 4; ++t) {
    for (float& x : g.values) x = float(rng.normal());
    a.step(whole, g, 1e-2);
    b.step(parts, g, 1e-2, 0, cut1);
    b.setSteps(b.steps() - 1);  // one step, in three calls
    b.step(parts, g, 1e-2, cut1, cut2);
    b.setSteps(b.steps() - 1);
    b.step(parts, g, 1e-2, cut2, P);
  }
  EXPECT_EQ(whole.values, parts.values);
  EXPECT_EQ(a.firstMoment(), b.firstMoment());
  EXPECT_EQ(a.secondMoment(), b.secondMoment());
  EXPECT_EQ(a.steps(), b.steps());
  // a slice's update leaves the rest alone
  Parameters<float> before = parts;
  b.step(parts, g, 1e-2, 0, cut1);
  EXPECT_NE(std::vector<float>(parts.values.begin(), parts.values.begin() + long(cut1)),
            std::vector<float>(before.values.begin(), before.values.begin() + long(cut1)));
  EXPECT_EQ(std::vector<float>(parts.values.begin() + long(cut1), parts.values.end()),
            std::vector<float>(before.values.begin() + long(cut1), before.values.end()));
}

TEST(AdamW, FirstStepMovesEachWeightByAboutTheLearningRate) {
  ModelConfig c = test::tinyConfig();
  auto layout = std::make_shared<const ParameterLayout>(c);
  Parameters<double> p(layout), g(layout);
  for (size_t i = 0; i < g.values.size(); ++i) g.values[i] = (i % 2 ? 1.0 : -1.0) * (1.0 + double(i % 7));
  AdamWOptions o;
  o.learningRate = 1e-3;
  AdamW<double> opt(*layout, o);
  opt.step(p, g);
  for (size_t i = 0; i < p.values.size(); ++i) ASSERT_NEAR(std::abs(p.values[i]), 1e-3, 1e-9);
}

}  // namespace
}  // namespace st
