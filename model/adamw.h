// The optimisers: Adam (Kingma & Ba) with bias correction over any flat
// buffer (codes, a code table, the implicit baseline's weights), and AdamW
// with decoupled weight decay (Loshchilov & Hutter) over a network's
// parameters, where weight decay applies to matrices only. Both update
//   m = b1 m + (1 - b1) g,  v = b2 v + (1 - b2) g^2,
//   p = p - lr / (1 - b1^t) * m / (sqrt(v / (1 - b2^t)) + eps)
// elementwise with the same arithmetic, so AdamW without decay is Adam.
#pragma once
#include <tbb/parallel_for.h>

#include <cmath>
#include <vector>

#include "model/parameters.h"

namespace st {

struct AdamWOptions {
  double learningRate = 1e-4;
  double beta1 = 0.9, beta2 = 0.999, epsilon = 1e-8;
  double weightDecay = 0.0;
};

/// Adam over a flat buffer of n values (its moments m, v and step count are public: checkpoints hold them).
template <class T>
struct Adam {
  std::vector<T> m, v;
  long steps = 0;
  double beta1 = 0.9, beta2 = 0.999, epsilon = 1e-8;
  explicit Adam(size_t n = 0) : m(n, T(0)), v(n, T(0)) {}

  /// One update of params[0..n) with grad at rate lr.
  void step(T* params, const T* grad, double lr) {
    ++steps;
    const double c1 = 1.0 - std::pow(beta1, double(steps)), c2 = 1.0 - std::pow(beta2, double(steps));
    const T b1 = T(beta1), b2 = T(beta2), stepSize = T(lr / c1), invC2 = T(1.0 / c2), eps = T(epsilon);
    for (size_t i = 0; i < m.size(); ++i) {
      m[i] = b1 * m[i] + (T(1) - b1) * grad[i];
      v[i] = b2 * v[i] + (T(1) - b2) * grad[i] * grad[i];
      params[i] -= stepSize * m[i] / (std::sqrt(v[i] * invC2) + eps);
    }
  }
};

template <class T>
class AdamW {
 public:
  explicit AdamW(const ParameterLayout& layout, AdamWOptions options = {})
      : options_(options),
        m_(size_t(layout.size()), T(0)),
        v_(size_t(layout.size()), T(0)),
        decay_(size_t(layout.size()), 0) {
    for (const TensorSlot& t : layout.tensors())
      if (t.decays())
        for (Index i = 0; i < t.size(); ++i) decay_[size_t(t.offset + i)] = 1;
  }

  /// One update of params with grad; lr overrides the options' rate when > 0.
  void step(Parameters<T>& params, const Parameters<T>& grad, double lr = -1) {
    step(params, grad, lr, 0, m_.size());
  }

  /// The same update of the elements [begin, end) only (parameters and moments); the
  /// step count advances as for a whole step. The update is elementwise, so the steps of
  /// a partition of the elements give the whole step's values bit for bit (a sharded
  /// optimizer: each MPI rank updates its slice).
  void step(Parameters<T>& params, const Parameters<T>& grad, double lr, size_t begin, size_t end) {
    ++t_;
    const double rate = lr > 0 ? lr : options_.learningRate;
    const double c1 = 1.0 - std::pow(options_.beta1, double(t_));
    const double c2 = 1.0 - std::pow(options_.beta2, double(t_));
    const T b1 = T(options_.beta1), b2 = T(options_.beta2);
    const T stepSize = T(rate / c1), invC2 = T(1.0 / c2), eps = T(options_.epsilon);
    const T decay = T(rate * options_.weightDecay);
    T* const pp = params.data();
    const T* const gp = grad.data();
    T* const mp = m_.data();
    T* const vp = v_.data();
    const unsigned char* const dp = decay_.data();
    // elementwise, so the result is the same however the range is split; branch-free
    // (p - 0 * p is p), restrict pointers local to the loop (a lambda's captures lose
    // it) and no errno for sqrt (CMakeLists.txt), so that the loop vectorises
    tbb::parallel_for(tbb::blocked_range<size_t>(begin, end, 16384), [&](const tbb::blocked_range<size_t>& r) {
      T* __restrict p = pp;
      const T* __restrict g = gp;
      T* __restrict m = mp;
      T* __restrict v = vp;
      const unsigned char* __restrict dk = dp;
      const T cb1 = b1, cb2 = b2, cs = stepSize, ci = invC2, ce = eps, cd = decay;
      for (size_t i = r.begin(); i < r.end(); ++i) {
        m[i] = cb1 * m[i] + (T(1) - cb1) * g[i];
        v[i] = cb2 * v[i] + (T(1) - cb2) * g[i] * g[i];
        const T pi = p[i] - (dk[i] ? cd : T(0)) * p[i];
        p[i] = pi - cs * m[i] / (std::sqrt(v[i] * ci) + ce);
      }
    });
  }

  long steps() const { return t_; }
  std::vector<T>& firstMoment() { return m_; }
  std::vector<T>& secondMoment() { return v_; }
  void setSteps(long t) { t_ = t; }

 private:
  AdamWOptions options_;
  std::vector<T> m_, v_;
  std::vector<unsigned char> decay_;
  long t_ = 0;
};

}  // namespace st
