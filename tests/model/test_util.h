// Shared helpers for the model tests: random matrices, finite differences.
#pragma once
#include <gtest/gtest.h>

#include <functional>
#include <random>

#include "model/init.h"
#include "model/parameters.h"
#include "model/tensor.h"

namespace st::test {

inline MatD randomMat(Index r, Index c, uint64_t seed, double scale = 1.0) {
  Rng rng(seed);
  MatD m(r, c);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = rng.normal() * scale;
  return m;
}

/// Fourth-order central differences of f at x (in place, restored), step h:
/// truncation O(h^4), rounding O(eps / h).
inline std::vector<double> numericGradient(const std::function<double()>& f, double* x, size_t n, double h = 1e-4) {
  std::vector<double> g(n);
  for (size_t i = 0; i < n; ++i) {
    const double old = x[i];
    auto at = [&](double d) {
      x[i] = old + d;
      return f();
    };
    const double f2 = at(2 * h), f1 = at(h), m1 = at(-h), m2 = at(-2 * h);
    x[i] = old;
    g[i] = (-f2 + 8 * f1 - 8 * m1 + m2) / (12 * h);
  }
  return g;
}

/// ||a - b|| / max(||b||, floor).
inline double relativeError(const double* a, const double* b, size_t n, double floor = 1e-12) {
  double num = 0, den = 0;
  for (size_t i = 0; i < n; ++i) {
    num += (a[i] - b[i]) * (a[i] - b[i]);
    den += b[i] * b[i];
  }
  return std::sqrt(num) / std::max(std::sqrt(den), floor);
}

/// A small config that still exercises every path (several heads, MLP ratio != 1).
inline ModelConfig tinyConfig() {
  ModelConfig c;
  c.width = 8;
  c.heads = 2;
  c.encoderBlocks = 2;
  c.decoderBlocks = 2;
  c.mlpRatio = 2;
  c.codeSize = 5;
  c.positionCenter = {0.1, -0.2, 0.3};
  c.positionScale = 1.7;
  c.offsetScale = 0.6;
  c.layerNormEps = 1e-5;
  return c;
}

/// Initialised weights with every tensor perturbed, so that no tensor is left at
/// a special value (gamma 1, bias 0) that could hide a swapped or missing term.
inline Parameters<double> randomParameters(const ModelConfig& c, uint64_t seed, double noise = 0.2) {
  auto layout = std::make_shared<const ParameterLayout>(c);
  Parameters<double> p = initializeParameters(layout, seed).cast<double>();
  Rng rng(seed + 77);
  for (double& v : p.values) v += noise * rng.normal();
  return p;
}

}  // namespace st::test
