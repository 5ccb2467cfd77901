// Shared helpers for the model tests: random matrices, finite differences.
#pragma once
#include <gtest/gtest.h>

#include <functional>
#include <random>
#include <string>
#include <vector>

#include "model/init.h"
#include "model/network.h"
#include "model/parameters.h"
#include "model/tensor.h"
#include "tests/common/temp_dir.h"

namespace st::test {

inline MatD randomMat(Index r, Index c, uint64_t seed, double scale = 1.0) {
  Rng rng(seed);
  MatD m(r, c);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = rng.normal() * scale;
  return m;
}

/// Fourth-order central differences of f at the entries `at` of x (each moved in
/// place and restored), step h: truncation O(h^4), rounding O(eps / h).
inline std::vector<double> numericGradientAt(const std::function<double()>& f, double* x,
                                             const std::vector<size_t>& at, double h = 1e-4) {
  std::vector<double> g;
  g.reserve(at.size());
  for (const size_t i : at) {
    const double old = x[i];
    auto value = [&](double d) {
      x[i] = old + d;
      return f();
    };
    const double f2 = value(2 * h), f1 = value(h), m1 = value(-h), m2 = value(-2 * h);
    x[i] = old;
    g.push_back((-f2 + 8 * f1 - 8 * m1 + m2) / (12 * h));
  }
  return g;
}

/// The entries begin..end-1.
inline std::vector<size_t> entryRange(size_t begin, size_t end) {
  std::vector<size_t> at;
  for (size_t i = begin; i < end; ++i) at.push_back(i);
  return at;
}

/// Finite differences of f at every entry of x[0, n).
inline std::vector<double> numericGradient(const std::function<double()>& f, double* x, size_t n, double h = 1e-4) {
  return numericGradientAt(f, x, entryRange(0, n), h);
}

/// The entries of [begin, end) that a finite-difference check perturbs: all of
/// them, or under quickTests() at most `quick`, spread evenly with the first and
/// the last included. The quick pass runs the same code paths (what the
/// sanitizers check); the Release pass checks every entry.
inline std::vector<size_t> checkedEntries(size_t begin, size_t end, size_t quick = 3) {
  const size_t n = end - begin;
  if (!quickTests() || n <= quick) return entryRange(begin, end);
  std::vector<size_t> at;
  for (size_t k = 0; k < quick; ++k) at.push_back(begin + k * (n - 1) / (quick - 1));
  return at;
}

/// checkedEntries() of every tensor that starts at or after `from`.
inline std::vector<size_t> checkedParameters(const ParameterLayout& layout, size_t from = 0) {
  std::vector<size_t> at;
  for (const TensorSlot& t : layout.tensors())
    if (size_t(t.offset) >= from) {
      const std::vector<size_t> e = checkedEntries(size_t(t.offset), size_t(t.offset + t.size()));
      at.insert(at.end(), e.begin(), e.end());
    }
  return at;
}

/// v at the entries `at`.
inline std::vector<double> gather(const double* v, const std::vector<size_t>& at) {
  std::vector<double> out;
  out.reserve(at.size());
  for (const size_t i : at) out.push_back(v[i]);
  return out;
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

/// `base` at width 4 (one head dimension of 2), MLP ratio 1 and `blocks` blocks in the
/// encoder and the decoder: small enough for finite differences over every parameter.
inline ModelConfig narrowConfig(ModelConfig base, int blocks) {
  base.width = 4;
  base.encoderBlocks = blocks;
  base.decoderBlocks = blocks;
  base.mlpRatio = 1;
  return base;
}

/// tinyConfig with the disentangled variant's code split (C_id 4 of 6, E = 3).
inline ModelConfig tinyDisentangled() {
  ModelConfig c = tinyConfig();
  c.codeSize = 6;
  c.identityCodeSize = 4;
  c.expressionInputs = 3;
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

/// A random training shape: ne encoder and nd decoder points, offsets at half the positions' scale.
inline ShapeSample<double> randomSample(Index ne, Index nd, uint64_t seed) {
  ShapeSample<double> s;
  s.encoderPositions = randomMat(ne, 3, seed);
  s.encoderOffsets = randomMat(ne, 3, seed + 1, 0.5);
  s.decoderPositions = randomMat(nd, 3, seed + 2);
  s.decoderOffsets = randomMat(nd, 3, seed + 3, 0.5);
  return s;
}

}  // namespace st::test
