// Seeded, deterministic initialisation (the same seed gives the same weights on
// every platform: the generator and the normal transform are our own).
//
//  - XCA's qkv and proj: truncated normal std 1/sqrt(w) (the path from the
//    point set to the query token at unit scale); the other transformer-block
//    linears, the merge and code layers: std 0.02 (XCiT's recipe); biases 0;
//  - the point MLPs (position, offset, head) and the style MLP: truncated normal
//    with std 1/sqrt(fan_in), so the 3-d inputs are not damped to nothing
//    before the first LayerNorm; biases 0;
//  - per-block style layers start near identity: weight std 0.02, bias 1;
//  - LayerNorm weight 1, bias 0; layer scales (gamma) 1; temperatures 4 in
//    the encoder, 1 in the decoder;
//    the query token std 0.02.
#pragma once
#include <cstddef>
#include <cstdint>
#include <utility>
#include <vector>

#include "model/parameters.h"

namespace st {

/// SplitMix64: small, fast, identical everywhere.
class Rng {
 public:
  explicit Rng(uint64_t seed) : state_(seed) {}
  uint64_t next() {
    uint64_t z = (state_ += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  /// Uniform in (0, 1).
  double uniform() { return (double(next() >> 11) + 0.5) * (1.0 / 9007199254740992.0); }
  /// Standard normal (Box-Muller; one value per call).
  double normal();
  /// Normal with the given std, redrawn until |x| <= 2 std.
  double truncatedNormal(double std);

 private:
  uint64_t state_;
};

/// The seed of stream `stream` of a run seeded `seed`: the second draw of
/// Rng(seed * 0x9E3779B97F4A7C15 ^ (stream + 0x632BE59BD9B4E019)). The trainer
/// and the baselines derive every stream (batches, samples, augmentation,
/// initialisation) this way, so that streams of one seed are independent and a
/// stream's draws do not depend on how many other streams were used.
/// (`synth` keeps its own mixer, pipeline/data/synth.cpp: the generated
/// benchmarks, ICT-bench among them, are defined by its output.)
inline uint64_t mixSeed(uint64_t seed, uint64_t stream) {
  Rng r(seed * 0x9E3779B97F4A7C15ull ^ (stream + 0x632BE59BD9B4E019ull));
  r.next();
  return r.next();
}

/// Fisher-Yates: v in a uniformly random order, drawing rng.next() % k for k = n, n - 1, ..., 2.
template <class T>
void shuffle(std::vector<T>& v, Rng& rng) {
  for (size_t k = v.size(); k > 1; --k) std::swap(v[k - 1], v[rng.next() % k]);
}

/// The first min(take, n) entries of v become a uniform random sample of v without
/// replacement, in random order (a partial Fisher-Yates: rng.next() % (n - k) for k = 0, 1, ...).
template <class T>
void partialShuffle(std::vector<T>& v, size_t take, Rng& rng) {
  for (size_t k = 0; k < take && k < v.size(); ++k) std::swap(v[k], v[k + size_t(rng.next() % uint64_t(v.size() - k))]);
}

Parameters<float> initializeParameters(std::shared_ptr<const ParameterLayout> layout, uint64_t seed);

}  // namespace st
