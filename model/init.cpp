#include "model/init.h"

#include <cmath>

namespace st {

double Rng::normal() {
  const double u1 = uniform(), u2 = uniform();
  return std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2);
}

double Rng::truncatedNormal(double std) {
  for (;;) {
    const double x = normal();
    if (std::abs(x) <= 2.0) return x * std;
  }
}

namespace {

/// The encoder's XCA temperatures start sharper than the decoder's: the
/// channel attention is how shape information reaches the query token.
constexpr double kEncoderTemperature = 4.0;

void fillLinear(Parameters<float>& p, const LinearSlot& s, double std, double bias, Rng& rng) {
  float* d = p.data();
  for (Index i = 0; i < Index(s.in) * s.out; ++i) d[s.weight + i] = float(rng.truncatedNormal(std));
  for (Index i = 0; i < s.out; ++i) d[s.bias + i] = float(bias);
}

void fillConst(Parameters<float>& p, Index offset, Index n, float v) {
  for (Index i = 0; i < n; ++i) p.data()[offset + i] = v;
}

void fillNorm(Parameters<float>& p, const NormSlot& s) {
  fillConst(p, s.weight, s.dim, 1.0f);
  fillConst(p, s.bias, s.dim, 0.0f);
}

void fillMlp4(Parameters<float>& p, const Mlp4Slot& m, Rng& rng) {
  for (const LinearSlot& l : m) fillLinear(p, l, 1.0 / std::sqrt(double(l.in)), 0.0, rng);
}

void fillBlock(Parameters<float>& p, const BlockSlot& b, int width, int heads, double temperature, Rng& rng) {
  // Per-block style layers: bias 1 (identity), weight std 1/sqrt(w): the code's
  // route into the decoder (0.02 left it at ~2 % modulation, see docs/ENGINE.md).
  if (b.hasStyle) fillLinear(p, b.style, 1.0 / std::sqrt(double(width)), 1.0, rng);
  fillNorm(p, b.norm1);
  fillNorm(p, b.norm2);
  fillNorm(p, b.norm3);
  // XCA normalises Q and K over the tokens, so their scale does not matter, but
  // V and proj carry the only path from the point set to the query token:
  // std 1/sqrt(w) keeps that path at unit scale (0.02 leaves it ~1e-3 and
  // training sits on a long plateau; see docs/ENGINE.md).
  for (const LinearSlot* l : {&b.qkv, &b.proj}) fillLinear(p, *l, 1.0 / std::sqrt(double(width)), 0.0, rng);
  for (const LinearSlot* l : {&b.lpi0, &b.lpi1, &b.mlp0, &b.mlp1}) fillLinear(p, *l, 0.02, 0.0, rng);
  fillConst(p, b.temperature, heads, float(temperature));
  for (Index g : {b.gamma1, b.gamma2, b.gamma3}) fillConst(p, g, width, 1.0f);
}

}  // namespace

Parameters<float> initializeParameters(std::shared_ptr<const ParameterLayout> layout, uint64_t seed) {
  Parameters<float> p(layout);
  const ParameterLayout& L = *layout;
  const ModelConfig& c = L.config();
  Rng rng(seed);
  fillMlp4(p, L.encPosition, rng);
  fillMlp4(p, L.encOffset, rng);
  fillLinear(p, L.encMerge, 0.02, 0.0, rng);
  for (Index i = 0; i < c.width; ++i) p.data()[L.encQuery + i] = float(rng.truncatedNormal(0.02));
  for (const BlockSlot& b : L.encBlocks) fillBlock(p, b, c.width, c.heads, kEncoderTemperature, rng);
  fillNorm(p, L.encNorm);
  fillLinear(p, L.encCode, 1.0 / std::sqrt(double(c.width)), 0.0, rng);  // unit-scale codes
  fillMlp4(p, L.decPosition, rng);
  for (const LinearSlot& l : L.decStyle) fillLinear(p, l, 1.0 / std::sqrt(double(l.in)), 0.0, rng);
  for (const BlockSlot& b : L.decBlocks) fillBlock(p, b, c.width, c.heads, 1.0, rng);
  fillNorm(p, L.decNorm);
  fillMlp4(p, L.decOffset, rng);
  if (c.disentangled()) fillMlp4(p, L.decExpression, rng);
  return p;
}

}  // namespace st
