#include <gtest/gtest.h>

#include "model/adamw.h"
#include "tests/model/test_util.h"

namespace st {
namespace {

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
