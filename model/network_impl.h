// The network's template definitions, included by network_float.cpp and
// network_double.cpp only: each instantiates them for one scalar type
// (ST_INSTANTIATE), so that the two, the heaviest code in the build, compile
// in parallel. Everything else includes model/network.h.
#pragma once

#include "model/network.h"

#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <optional>
#include <string>
#include <type_traits>

#include "model/errors.h"
#include "model/ops.h"

namespace st {

namespace network_internal {

using ops::XcaAttention;
using ops::XcaBackwardSums;

// ------------------------------------------------------------------ tiling
/// Fixed tiles of `chunk` tokens, grouped into a fixed number of slabs. Each
/// slab is one sequential task with its own accumulators; slabs are reduced
/// in order, so results do not depend on how many threads ran them.
struct TilePlan {
  static constexpr Index kMaxSlabs = 8;
  Index n = 0, chunk = 1, tiles = 0, slabs = 0;
  TilePlan(Index count, Index chunkSize) : n(count) {
    chunk = std::max<Index>(1, std::min<Index>(chunkSize, std::max<Index>(count, 1)));
    tiles = (n + chunk - 1) / chunk;
    slabs = std::min(tiles, kMaxSlabs);
  }
  Index begin(Index t) const { return t * chunk; }
  Index end(Index t) const { return std::min(n, (t + 1) * chunk); }
  Index slabFirst(Index s) const { return tiles * s / slabs; }
  Index slabLast(Index s) const { return tiles * (s + 1) / slabs; }
};

/// Calls f(slab, tileBegin, tileEnd) for every tile; slabs run in parallel.
template <class F>
void forTiles(const TilePlan& plan, F&& f) {
  tbb::parallel_for(Index(0), plan.slabs, [&](Index s) {
    for (Index t = plan.slabFirst(s); t < plan.slabLast(s); ++t) f(s, plan.begin(t), plan.end(t));
  });
}

/// The per-slab gradient accumulators (slab k at slabs + k * size) into dst,
/// elementwise in parallel, each element's sum in a fixed order:
///  - SlabsFirst: dst[i] += ((s_0[i] + s_1[i]) + ...) + s_last[i];
///  - InTurn:     dst[i] = ((dst[i] + s_0[i]) + s_1[i]) + ...
enum class SlabOrder { SlabsFirst, InTurn };
/// Runs of 512 elements, slab by slab, so the sums vectorise over the elements (the
/// order of each element's sum is the one above).
template <class T>
void reduceSlabs(T* dst, T* slabs, Index count, Index size, SlabOrder order) {
  constexpr Index kRun = 512;
  tbb::parallel_for(tbb::blocked_range<Index>(0, size, 8192), [&](const tbb::blocked_range<Index>& r) {
    alignas(64) T acc[kRun];
    for (Index i0 = r.begin(); i0 < r.end(); i0 += kRun) {
      const Index n = std::min(kRun, r.end() - i0);
      T* __restrict d = dst + i0;
      const bool first = order == SlabOrder::SlabsFirst;
      for (Index i = 0; i < n; ++i) acc[i] = first ? slabs[i0 + i] : d[i];
      for (Index k = first ? 1 : 0; k < count; ++k) {
        const T* __restrict s = slabs + k * size + i0;
        for (Index i = 0; i < n; ++i) acc[i] += s[i];
      }
      if (first)
        for (Index i = 0; i < n; ++i) d[i] += acc[i];
      else
        for (Index i = 0; i < n; ++i) d[i] = acc[i];
    }
  });
}

/// The slab accumulators of a pass adding to dst[0, size): with one slab (every
/// tile in one task, in order) dst itself; else zeroed buffers from the arena,
/// which finishSlabs then sums into dst.
template <class Ar, class T>
T* slabBuffers(Ar& ar, const std::string& key, const TilePlan& plan, T* dst, Index size) {
  return plan.slabs == 1 ? dst : ar.zeros(key, size_t(plan.slabs * size));
}
template <class T>
void finishSlabs(const TilePlan& plan, T* dst, T* slabs, Index size, SlabOrder order) {
  if (plan.slabs > 1) reduceSlabs(dst, slabs, plan.slabs, size, order);
}

// ------------------------------------------------------------------ views
template <class T>
struct GradView {  ///< a (sub-)range of a gradient buffer, addressed by layout offsets
  T* data;
  Index begin;
  MatMap<T> W(const LinearSlot& s) const { return MatMap<T>(data + s.weight - begin, s.out, s.in); }
  VecMap<T> b(const LinearSlot& s) const { return VecMap<T>(data + s.bias - begin, s.out); }
  VecMap<T> v(Index offset, Index n) const { return VecMap<T>(data + offset - begin, n); }
};

/// Per-thread tile buffers, sized for `rows` tokens.
template <class T>
struct Work {
  Index rows = -1;
  Mat<T> xin, xh1, y1, v, o, z, x1, xh3, y3, a3, h3, u3, x2, xh2, y2, a2, h2, u2, out;
  Mat<T> qk, dqkv, d, du, dy, dhid;
  Mat<T> t3, t2;  // what the GELUs' backward reads (ops::geluForwardKeep), from restoreTile
  Mat<T> qkhat;   // the normalised [Q K] (xcaBackwardQK's scratch)
  RowVec<T> rs1, rs2, rs3;
  std::array<Mat<T>, 3> ma, mh;  // MLP4 pre-activations and activations
  std::array<Mat<T>, 3> na, nh;  // a second MLP4 (encoder offset branch)
  Mat<T> in3, cat, e1, e2, head, dhead, dcat;

  void ensure(Index n, const ModelConfig& c) {
    if (rows >= n) return;
    rows = n;
    const Index w = c.width, r = Index(c.mlpRatio) * w;
    for (Mat<T>* m : {&xin, &xh1, &y1, &v,  &o,   &z,  &x1, &xh3, &y3, &a3, &h3, &u3,
                      &x2,  &xh2, &y2, &u2, &out, &d,   &du, &dy, &e1, &e2})
      m->resize(n, w);
    a2.resize(n, r);
    h2.resize(n, r);
    t3.resize(n, w);
    t2.resize(n, r);
    dhid.resize(n, std::max(r, 2 * w));
    qk.resize(n, 2 * w);
    qkhat.resize(n, 2 * w);
    dqkv.resize(n, 3 * w);
    cat.resize(n, 2 * w);
    dcat.resize(n, 2 * w);
    in3.resize(n, 3);
    head.resize(n, 3);
    dhead.resize(n, 3);
    for (auto* arr : {&ma, &mh, &na, &nh})
      for (auto& m : *arr) m.resize(n, w);
    rs1.resize(n);
    rs2.resize(n);
    rs3.resize(n);
  }
  /// The floats held (after ensure).
  size_t floats() const {
    size_t f = size_t(rs1.size() + rs2.size() + rs3.size());
    for (const Mat<T>* m : {&xin, &xh1, &y1, &v,  &o,    &z,   &x1,    &xh3, &y3,  &a3, &h3,  &u3,
                            &x2,  &xh2, &y2, &a2, &h2,   &u2,  &out,   &qk,  &dqkv, &d, &du,  &dy,
                            &dhid, &t3, &t2, &qkhat, &in3, &cat, &e1, &e2, &head, &dhead, &dcat})
      f += size_t(m->size());
    for (const auto* arr : {&ma, &mh, &na, &nh})
      for (const Mat<T>& m : *arr) f += size_t(m.size());
    return f;
  }
};

template <class T>
class WorkPool {
 public:
  explicit WorkPool(const ModelConfig& c) : config_(c) {}
  Work<T>& get(Index rows) {
    Work<T>& w = local_.local();
    w.ensure(rows, config_);
    return w;
  }

 private:
  const ModelConfig& config_;
  tbb::enumerable_thread_specific<Work<T>> local_;
};

/// Buffers reused across calls (training loops call the engine thousands of
/// times; fresh N x w buffers each time would page-fault on every step).
/// Matrices only grow; callers use the rows they need.
template <class T>
struct Arena {
  explicit Arena(const ModelConfig& c) : config(c), pool(config) {}
  ModelConfig config;
  WorkPool<T> pool;
  std::map<std::string, Mat<T>> mats;
  std::map<std::string, std::vector<T>> vecs;

  Mat<T>& mat(const std::string& key, Index rows, Index cols) {
    Mat<T>& m = mats[key];
    if (m.rows() < rows || m.cols() != cols) m.resize(std::max(rows, m.cols() == cols ? m.rows() : Index(0)), cols);
    return m;
  }
  /// n zeros (the vector keeps its capacity).
  T* zeros(const std::string& key, size_t n) {
    std::vector<T>& v = vecs[key];
    v.resize(n);
    T* d = v.data();
    tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 32768), [&](const tbb::blocked_range<size_t>& r) {
      std::fill(d + r.begin(), d + r.end(), T(0));
    });
    return d;
  }
};

/// Which token set each token belongs to, when several sets are evaluated at
/// once (a training batch): per-token work runs over every set's tokens in
/// shared tiles, attention is per set. Without a map there is one set.
struct Segments {
  const std::vector<int32_t>* of = nullptr;  ///< per token, in [0, count); null: one set
  Index count = 1;
  int32_t at(Index r) const { return of ? (*of)[size_t(r)] : 0; }
  /// f(b, e, set) for the maximal runs of rows in [b, e) of one set.
  template <class F>
  void runs(Index b, Index e, F&& f) const {
    if (!of) {
      if (b < e) f(b, e, 0);
      return;
    }
    while (b < e) {
      const int32_t s = at(b);
      Index r = b + 1;
      while (r < e && at(r) == s) ++r;
      f(b, r, s);
      b = r;
    }
  }
};

/// XCA sums of one block over each token set, one accumulator per slab and set
/// (double), created when a slab first meets the set.
struct XcaSums {
  Index sets, w, dh;
  std::vector<Mat<double>> G;  // [slab * sets + set]; empty: not met
  std::vector<RowVec<double>> qsq, ksq;
  XcaSums(Index slabs, Index w_, Index dh_, Index sets_ = 1)
      : sets(sets_), w(w_), dh(dh_), G(size_t(slabs * sets_)), qsq(G.size()), ksq(G.size()) {}
  size_t at(Index slab, Index set) {
    const size_t i = size_t(slab * sets + set);
    if (G[i].size() == 0) {
      G[i] = Mat<double>::Zero(w, dh);
      qsq[i] = RowVec<double>::Zero(w);
      ksq[i] = RowVec<double>::Zero(w);
    }
    return i;
  }
  /// Per set: the slabs reduced in order, the attention formed.
  /// The sets are independent, so they run in parallel (a batch has one per scan).
  template <class T>
  std::vector<XcaAttention<T>> attention(const RowVec<T>& tau) {
    std::vector<XcaAttention<T>> out(static_cast<size_t>(sets));
    const size_t slabs = G.size() / size_t(sets);
    tbb::parallel_for(Index(0), sets, [&](Index s) {
      size_t first = G.size();
      for (size_t k = 0; k < slabs; ++k) {
        const size_t i = k * size_t(sets) + size_t(s);
        if (G[i].size() == 0) continue;
        if (first == G.size()) {
          first = i;
          continue;
        }
        G[first] += G[i];
        qsq[first] += qsq[i];
        ksq[first] += ksq[i];
      }
      if (first == G.size()) throw ShapeError("attention: a token set is empty");
      out[size_t(s)] = ops::xcaAttention<T>(G[first], qsq[first], ksq[first], tau);
    });
    return out;
  }
};

// ------------------------------------------------------------------ MLP4
/// x (n x in) -> out (n x outDim); caches pre-activations a and activations h.
template <class T>
void mlp4Forward(const T* P, const Mlp4Slot& m, std::type_identity_t<CMatRef<T>> x, Index n, std::array<Mat<T>, 3>& a,
                 std::array<Mat<T>, 3>& h, std::type_identity_t<MatRef<T>> out) {
  for (int i = 0; i < 3; ++i) {
    auto ai = a[i].topRows(n);
    if (i == 0)
      ops::linearForward<T>(x, weightOf(P, m[0]), biasOf(P, m[0]), ai);
    else
      ops::linearForward<T>(h[i - 1].topRows(n), weightOf(P, m[i]), biasOf(P, m[i]), ai);
    ops::geluForward<T>(ai, h[i].topRows(n));
  }
  ops::linearForward<T>(h[2].topRows(n), weightOf(P, m[3]), biasOf(P, m[3]), out);
}

/// Backward of mlp4Forward; accumulates parameter gradients; dx (if given) = dL/dx.
/// Uses `scratch` (n x w) and destroys the cached pre-activations.
/// wantParams false: the input gradient only (no parameter GEMMs).
template <class T>
void mlp4Backward(const T* P, const Mlp4Slot& m, std::type_identity_t<CMatRef<T>> x, Index n, std::array<Mat<T>, 3>& a,
                  std::array<Mat<T>, 3>& h, std::type_identity_t<CMatRef<T>> dout, const GradView<T>& G,
                  Mat<T>& scratch, std::type_identity_t<MatRef<T>>* dx, bool wantParams = true) {
  if (wantParams) ops::linearBackwardParams<T>(h[2].topRows(n), dout, G.W(m[3]), G.b(m[3]));
  auto dcur = scratch.topRows(n);
  ops::linearBackwardInput<T>(dout, weightOf(P, m[3]), dcur);
  for (int i = 2; i >= 0; --i) {
    auto ai = a[i].topRows(n);
    ops::geluBackward<T>(ai, dcur, ai);  // ai now holds dL/da_i
    if (wantParams) {
      if (i > 0)
        ops::linearBackwardParams<T>(h[i - 1].topRows(n), ai, G.W(m[i]), G.b(m[i]));
      else
        ops::linearBackwardParams<T>(x, ai, G.W(m[0]), G.b(m[0]));
    }
    if (i > 0)
      ops::linearBackwardInput<T>(ai, weightOf(P, m[i]), dcur);
    else if (dx)
      ops::linearBackwardInput<T>(ai, weightOf(P, m[0]), *dx);
  }
}

// ------------------------------------------------------------------ modulation
/// Per-token style modulation of a decoder block's input: X * m[code(n)].
template <class T>
struct Modulation {
  const Mat<T>* table = nullptr;                ///< K x w, nullptr: none (encoder)
  const std::vector<int32_t>* index = nullptr;  ///< per token, or empty/null: row 0
  bool perToken() const { return index && !index->empty(); }
  auto row(Index n) const { return table->row(perToken() ? (*index)[n] : 0); }
};

/// xin = X[srcRow, srcRow + n) (* the modulation of tokens [globalRow, globalRow + n)).
template <class T>
void gatherInput(const Mat<T>& X, Index srcRow, Index globalRow, Index n, const Modulation<T>& mod, Mat<T>& xin) {
  if (!mod.table) {
    xin.topRows(n) = X.middleRows(srcRow, n);
  } else if (!mod.perToken()) {
    xin.topRows(n) = X.middleRows(srcRow, n).array().rowwise() * mod.table->row(0).array();
  } else {
    for (Index i = 0; i < n; ++i) xin.row(i) = X.row(srcRow + i).cwiseProduct(mod.row(globalRow + i));
  }
}

// ------------------------------------------------------------------ XCiT block
/// One XCiT block over a token set, or over several sets at once (`segs`): the
/// attention arguments are then one XcaAttention per set, in set order.
template <class T>
class Block {
 public:
  Block(const T* P, const BlockSlot& s, const ModelConfig& c, const Segments* segs = nullptr)
      : P_(P), s_(s), c_(c), segs_(segs ? *segs : Segments{}) {}

  /// The block's kept activations (a buffer of N x stashWidth, or null): the GEMM outputs
  /// of the forward pass that its backward pass reads instead of recomputing them per
  /// tile: V, the projection's z, the LPI's pre-activation and output, the MLP's
  /// pre-activation and output, [Q K], each an N-row matrix of its own in the buffer
  /// (see kept()). attentionSets and apply write them, backward
  /// reads them; the values are the same either way (bit for bit), only the work differs.
  Block& keep(Mat<T>* stash) {
    stash_ = stash;
    return *this;
  }
  static Index stashWidth(const ModelConfig& c) { return 7 * Index(c.width) + Index(c.mlpRatio) * c.width; }

  /// Pass 1: XCA sums of LN1(xin) over each set's tokens -> one attention per set.
  std::vector<XcaAttention<T>> attentionSets(const Mat<T>& X, const Modulation<T>& mod, const TilePlan& plan,
                                             Arena<T>& ar) const {
    return attentionSetsAfter([](Index, Index, Work<T>&) {}, X, mod, plan, ar);
  }
  /// attentionSets with produce(b, n, W) run on each tile [b, b + n) first, in the same
  /// pass: it writes the tile's rows of X, which the sums then read while in cache.
  template <class F>
  std::vector<XcaAttention<T>> attentionSetsAfter(F&& produce, const Mat<T>& X, const Modulation<T>& mod,
                                                  const TilePlan& plan, Arena<T>& ar) const {
    XcaSums sums(plan.slabs, c_.width, c_.headDim(), segs_.count);
    forTiles(plan, [&](Index slab, Index b, Index e) {
      Work<T>& W = ar.pool.get(plan.chunk);
      produce(b, e - b, W);
      statsTile(X, b, b, e - b, mod, W, sums, slab);
    });
    return sums.attention<T>(temperature());
  }
  XcaAttention<T> attention(const Mat<T>& X, const Modulation<T>& mod, const TilePlan& plan, Arena<T>& ar) const {
    return std::move(attentionSets(X, mod, plan, ar)[0]);
  }

  /// Pass 2: Xout[rows] = block(xin[rows]) for rows < activeRows. Xout may be X.
  void apply(const Mat<T>& X, const Modulation<T>& mod, const XcaAttention<T>* att, const TilePlan& plan,
             Index activeRows, Mat<T>& Xout, Arena<T>& ar) const {
    forTiles(plan, [&](Index, Index b, Index e) {
      e = std::min(e, activeRows);
      if (e <= b) return;
      const Index n = e - b;
      Work<T>& W = ar.pool.get(plan.chunk);
      applyTile(X, b, b, n, mod, att, W, Xout.middleRows(b, n));  // the tile's rows of X are read first
    });
  }

  /// apply() and, in the same pass, `next`'s pass 1 on Xout: each tile, once this block
  /// has written it, gives its sums to the next block while it is in cache. The sums
  /// are those of next.attentionSets(Xout, ...), bit for bit (the same tiles in the same
  /// slabs, in the same order). Every row is active (activeRows is plan.n).
  std::vector<XcaAttention<T>> applyThenStats(const Mat<T>& X, const Modulation<T>& mod, const XcaAttention<T>* att,
                                              const TilePlan& plan, Mat<T>& Xout, const Block& next,
                                              const Modulation<T>& nextMod, Arena<T>& ar) const {
    return next.attentionSetsAfter(
        [&](Index b, Index n, Work<T>& W) { applyTile(X, b, b, n, mod, att, W, Xout.middleRows(b, n)); }, Xout,
        nextMod, plan, ar);
  }

  /// Adds the XCA sums of tokens [globalRow, globalRow + n), read from X rows [srcRow, srcRow + n).
  void statsTile(const Mat<T>& X, Index srcRow, Index globalRow, Index n, const Modulation<T>& mod, Work<T>& W,
                 XcaSums& sums, Index slab) const {
    const Index w = c_.width;
    gatherInput(X, srcRow, globalRow, n, mod, W.xin);
    norm1(W, n);
    const bool direct = stash_ && productsWriteKept();
    MatRef<T> qk = direct ? keptQK(globalRow, n) : MatRef<T>(W.qk.topRows(n));
    qkOf(W, n, qk);
    if (stash_ && !direct) {
      ops::copyStreaming<T>(keptQK(globalRow, n), qk);
      ops::streamFence();
    }
    segs_.runs(globalRow, globalRow + n, [&](Index rb, Index re, int32_t set) {
      const size_t i = sums.at(slab, set);
      const Index r = rb - globalRow, m = re - rb;
      ops::xcaAccumulateStats<T>(qk.middleRows(r, m).leftCols(w), qk.middleRows(r, m).rightCols(w), c_.heads,
                                 sums.G[i], sums.qsq[i], sums.ksq[i]);
    });
  }

  RowVec<T> temperature() const { return vecOf(P_, s_.temperature, c_.heads); }

  /// The block on tokens [globalRow, globalRow + n) read from X rows [srcRow, ...) -> out
  /// (n rows; may be those rows of X, which are read before it is written).
  void applyTile(const Mat<T>& X, Index srcRow, Index globalRow, Index n, const Modulation<T>& mod,
                 const XcaAttention<T>* att, Work<T>& W, MatRef<T> out) const {
    gatherInput(X, srcRow, globalRow, n, mod, W.xin);
    const bool direct = stash_ && productsWriteKept();
    const TileOut t = direct ? keptOut(globalRow, n) : workOut(W, n);
    forwardTile(W, globalRow, n, att, t, out);
    if (stash_ && !direct) keepTile(t, globalRow, n);
  }

  /// Backward. dX: in dL/dXout, out dL/dX (block input, before modulation).
  /// Rows >= activeRows of dXout must be zero. Adds parameter gradients to
  /// gradBlock (the block's range of the gradient buffer) and, when modulated,
  /// modulation gradients to dmod (K x w).
  /// wantParams false: only the input and modulation gradients (code fitting); the
  /// weight-gradient GEMMs, half the arithmetic, are skipped.
  void backward(const Mat<T>& X, const Modulation<T>& mod, const XcaAttention<T>* att, const TilePlan& plan,
                Index activeRows, Mat<T>& dX, T* gradBlock, Mat<T>* dmod, Mat<T>& dXres, Mat<T>& dV,
                Arena<T>& ar, bool wantParams = true) const {
    const Index w = c_.width, dh = c_.headDim(), blockSize = s_.end - s_.begin, sets = segs_.count;
    T* slabGrad = slabBuffers(ar, "block.grad", plan, gradBlock, blockSize);
    std::vector<Mat<T>> dP(size_t(plan.slabs * sets));  // [slab * sets + set], zero when first met
    // Pass A: MLP, LPI and projection backward per tile; dP sums; dV per token.
    forTiles(plan, [&](Index slab, Index b, Index e) {
      const Index eA = std::min(e, activeRows);
      if (eA < e) {
        dXres.middleRows(std::max(b, eA), e - std::max(b, eA)).setZero();
        dV.middleRows(std::max(b, eA), e - std::max(b, eA)).setZero();
      }
      if (eA <= b) return;
      const Index n = eA - b;
      Work<T>& W = ar.pool.get(plan.chunk);
      GradView<T> G{slabGrad + slab * blockSize, s_.begin};
      gatherInput(X, b, b, n, mod, W.xin);
      // Kept: V, z and the LPI's output are read twice here (by the restore, then by the
      // attention's and the scaled branches' backward), so they are copied into the tile's
      // work buffers first and the second read finds them in cache; the other kept rows
      // are read once, in place.
      const TileOut t = stash_ ? cachedOut(W, b, n) : workOut(W, n);
      if (stash_)
        restoreTile(W, n, att, b, t);
      else
        forwardTile(W, b, n, att, t, W.out.topRows(n));
      auto d = W.d.topRows(n);
      d = dX.middleRows(b, n);
      residualBranchBackward(W, n, d, t.u2, W.xh2, W.rs2, t.a2, stash_ ? &W.t2 : nullptr, W.h2, W.y2, s_.gamma2,
                             s_.mlp0, s_.mlp1, s_.norm2, G, wantParams);
      residualBranchBackward(W, n, d, t.u3, W.xh3, W.rs3, t.a3, stash_ ? &W.t3 : nullptr, W.h3, W.y3, s_.gamma3,
                             s_.lpi0, s_.lpi1, s_.norm3, G, wantParams);
      // attention: x1 = xin + gamma1 * (O Wp^T + bp)
      auto dz = W.du.topRows(n);
      VecMap<T> dgamma1 = G.v(s_.gamma1, w), dbProj = G.b(s_.proj);
      ops::scaleRowsBackward<T>(d, t.z, vecOf(P_, s_.gamma1, w), wantParams ? &dgamma1 : nullptr, dz,
                                wantParams ? &dbProj : nullptr);
      if (wantParams) ops::linearBackwardWeight<T>(W.o.topRows(n), dz, G.W(s_.proj));
      auto dO = W.dy.topRows(n);
      ops::linearBackwardInput<T>(dz, weightOf(P_, s_.proj), dO);
      segs_.runs(b, eA, [&](Index rb, Index re, int32_t set) {
        Mat<T>& p = dP[size_t(slab * sets + set)];
        if (p.size() == 0) p = Mat<T>::Zero(w, dh);
        ops::xcaBackwardTile<T>(dO.middleRows(rb - b, re - rb), t.v.middleRows(rb - b, re - rb), att[set].A, p,
                                dV.middleRows(rb, re - rb));
      });
      dXres.middleRows(b, n) = d;
    });
    std::vector<XcaBackwardSums<T>> sums(static_cast<size_t>(sets));
    tbb::parallel_for(Index(0), sets, [&](Index set) {  // sets are independent
      Mat<T> total = Mat<T>::Zero(w, dh);  // a set whose tokens are all inactive gets no attention gradient
      bool first = true;
      for (Index sl = 0; sl < plan.slabs; ++sl) {
        const Mat<T>& p = dP[size_t(sl * sets + set)];
        if (p.size() == 0) continue;
        if (first)
          total = p;
        else
          total += p;
        first = false;
      }
      sums[size_t(set)] = ops::xcaBackwardReduce(att[set], total);
    });
    const bool perToken = mod.perToken();
    std::vector<RowVec<T>> dm(plan.slabs, RowVec<T>::Zero(w));
    // Pass B: dQ, dK, the qkv layer and LN1 per tile; the input gradient.
    forTiles(plan, [&](Index slab, Index b, Index e) {
      const Index n = e - b;
      Work<T>& W = ar.pool.get(plan.chunk);
      GradView<T> G{slabGrad + slab * blockSize, s_.begin};
      gatherInput(X, b, b, n, mod, W.xin);
      norm1(W, n);
      MatRef<T> qk = stash_ ? keptQK(b, n) : W.qk.topRows(n);
      if (!stash_) qkOf(W, n, qk);
      auto dqkv = W.dqkv.topRows(n);
      segs_.runs(b, e, [&](Index rb, Index re, int32_t set) {
        const Index r = rb - b, m = re - rb;
        ops::xcaBackwardQK<T>(qk.middleRows(r, m).leftCols(w), qk.middleRows(r, m).rightCols(w), att[set],
                              sums[size_t(set)], dqkv.middleRows(r, m).leftCols(w),
                              dqkv.middleRows(r, m).middleCols(w, w), W.qkhat.middleRows(r, m).leftCols(w),
                              W.qkhat.middleRows(r, m).rightCols(w));
      });
      dqkv.rightCols(w) = dV.middleRows(b, n);
      if (wantParams) ops::linearBackwardParams<T>(W.y1.topRows(n), dqkv, G.W(s_.qkv), G.b(s_.qkv));
      auto dy1 = W.dy.topRows(n);
      ops::linearBackwardInput<T>(dqkv, weightOf(P_, s_.qkv), dy1);
      auto g1 = G.v(s_.norm1.weight, w);
      auto b1 = G.v(s_.norm1.bias, w);
      ops::layerNormBackward<T>(W.xh1.topRows(n), W.rs1.head(n), vecOf(P_, s_.norm1.weight, w), dy1, g1, b1, dy1);
      auto dxin = W.d.topRows(n);
      dxin = dXres.middleRows(b, n) + dy1;
      if (!mod.table) {
        dX.middleRows(b, n) = dxin;
      } else if (!perToken) {
        ops::addColumnDots(dm[slab], dxin, X.middleRows(b, n));
        dX.middleRows(b, n) = dxin.array().rowwise() * mod.table->row(0).array();
      } else {
        // per-token contributions go to dXres (consumed above), scattered in order below
        dXres.middleRows(b, n) = dxin.cwiseProduct(X.middleRows(b, n));
        for (Index i = 0; i < n; ++i) dX.row(b + i) = dxin.row(i).cwiseProduct(mod.row(b + i));
      }
    });
    for (Index s = 1; s < plan.slabs; ++s) dm[0] += dm[s];
    finishSlabs(plan, gradBlock, slabGrad, blockSize, SlabOrder::SlabsFirst);
    // temperature: dtau = sum dS * Ghat (over the sets in order)
    for (const XcaBackwardSums<T>& sm : sums)
      for (int h = 0; h < c_.heads; ++h) gradBlock[s_.temperature - s_.begin + h] += sm.dtau[h];
    if (mod.table && dmod) {
      if (!perToken)
        dmod->row(0) += dm[0];
      else
        for (Index t = 0; t < plan.n; ++t) dmod->row((*mod.index)[t]) += dXres.row(t);
    }
  }

 private:
  Index hidden() const { return Index(c_.mlpRatio) * c_.width; }

  /// A tile's GEMM outputs (V, z, the LPI's and MLP's pre-activations and outputs):
  /// the work buffers, where forwardTile writes them, or the block's kept rows
  /// [globalRow, globalRow + n), which backward's pass A reads in place.
  struct TileOut {
    MatRef<T> v, z, a3, u3, a2, u2;
  };
  TileOut workOut(Work<T>& W, Index n) const {
    return {W.v.topRows(n), W.z.topRows(n), W.a3.topRows(n), W.u3.topRows(n), W.a2.topRows(n), W.u2.topRows(n)};
  }
  TileOut keptOut(Index globalRow, Index n) const {
    const Index w = c_.width, r = hidden();
    return {kept(0, w, globalRow, n),     kept(w, w, globalRow, n),     kept(2 * w, w, globalRow, n),
            kept(3 * w, w, globalRow, n), kept(4 * w, r, globalRow, n), kept(4 * w + r, w, globalRow, n)};
  }
  /// keptOut with V, z and the LPI's output copied into the work buffers (pass A).
  TileOut cachedOut(Work<T>& W, Index globalRow, Index n) const {
    const TileOut k = keptOut(globalRow, n);
    W.v.topRows(n) = k.v;
    W.z.topRows(n) = k.z;
    W.u3.topRows(n) = k.u3;
    return {W.v.topRows(n), W.z.topRows(n), k.a3, W.u3.topRows(n), k.a2, k.u2};
  }
  /// The kept [Q K] rows.
  MatRef<T> keptQK(Index globalRow, Index n) const { return kept(5 * c_.width + hidden(), 2 * c_.width, globalRow, n); }
  /// Rows [globalRow, globalRow + n) of the kept N x width matrix at column `offset`: the
  /// buffer (N x stashWidth floats) holds the matrices one after the other, each
  /// contiguous, so that a tile's rows of each are one run of memory.
  MatRef<T> kept(Index offset, Index width, Index globalRow, Index n) const {
    return Eigen::Map<Mat<T>>(stash_->data() + stash_->rows() * offset + globalRow * width, n, width);
  }
  /// Whether the forward's products write the kept rows themselves: on gemm.h's kernel,
  /// which writes a destination once (3-4 % faster steps than a copy after the tile).
  /// Eigen's products zero their destination first, and on the cold kept rows that
  /// costs as much as the copy, so they write the work buffers and keepTile copies.
  static bool productsWriteKept() { return std::is_same_v<T, float> && gemm::available(); }
  /// The tile's GEMM outputs into its kept rows, with stores that bypass the caches:
  /// they are read back only in the backward pass, after every other block's forward.
  void keepTile(const TileOut& t, Index globalRow, Index n) const {
    const TileOut k = keptOut(globalRow, n);
    ops::copyStreaming<T>(k.v, t.v);
    ops::copyStreaming<T>(k.z, t.z);
    ops::copyStreaming<T>(k.a3, t.a3);
    ops::copyStreaming<T>(k.u3, t.u3);
    ops::copyStreaming<T>(k.a2, t.a2);
    ops::copyStreaming<T>(k.u2, t.u2);
    ops::streamFence();
  }

  /// What backward's pass A reads of forwardTile (W.xin given) besides the kept GEMM
  /// outputs `t`: the attention's apply, the residuals, LayerNorms and GELUs,
  /// recomputed by the same expressions as forwardTile's, so every value is its value.
  void restoreTile(Work<T>& W, Index n, const XcaAttention<T>* att, Index globalRow, const TileOut& t) const {
    const Index w = c_.width;
    const T eps = T(c_.layerNormEps);
    segs_.runs(globalRow, globalRow + n, [&](Index rb, Index re, int32_t set) {
      ops::xcaApply<T>(t.v.middleRows(rb - globalRow, re - rb), att[set].A, W.o.middleRows(rb - globalRow, re - rb));
    });
    W.x1.topRows(n) = W.xin.topRows(n) + (t.z.array().rowwise() * vecOf(P_, s_.gamma1, w).array()).matrix();
    ops::layerNormForward<T>(W.x1.topRows(n), vecOf(P_, s_.norm3.weight, w), vecOf(P_, s_.norm3.bias, w), eps,
                             W.xh3.topRows(n), W.rs3.head(n), W.y3.topRows(n));
    ops::geluForwardKeep<T>(t.a3, W.h3.topRows(n), W.t3.topRows(n));
    W.x2.topRows(n) = W.x1.topRows(n) + (t.u3.array().rowwise() * vecOf(P_, s_.gamma3, w).array()).matrix();
    ops::layerNormForward<T>(W.x2.topRows(n), vecOf(P_, s_.norm2.weight, w), vecOf(P_, s_.norm2.bias, w), eps,
                             W.xh2.topRows(n), W.rs2.head(n), W.y2.topRows(n));
    ops::geluForwardKeep<T>(t.a2, W.h2.topRows(n), W.t2.topRows(n));
  }

  /// W.y1 = LN1(W.xin).
  void norm1(Work<T>& W, Index n) const {
    const Index w = c_.width;
    ops::layerNormForward<T>(W.xin.topRows(n), vecOf(P_, s_.norm1.weight, w), vecOf(P_, s_.norm1.bias, w),
                             T(c_.layerNormEps), W.xh1.topRows(n), W.rs1.head(n), W.y1.topRows(n));
  }
  /// qk = [Q K] of the tile, from W.y1.
  void qkOf(Work<T>& W, Index n, MatRef<T> qk) const {
    const Index w = c_.width;
    auto Wqk = weightOf(P_, s_.qkv).topRows(2 * w);
    auto bqk = biasOf(P_, s_.qkv).head(2 * w);
    ops::linearForward<T>(W.y1.topRows(n), Wqk, bqk, qk);
  }

  /// The whole block on W.xin (n rows) -> out, keeping what backward needs (the GEMM
  /// outputs in `t`, the rest in W).
  void forwardTile(Work<T>& W, Index globalRow, Index n, const XcaAttention<T>* att, const TileOut& t,
                   MatRef<T> out) const {
    const Index w = c_.width;
    norm1(W, n);
    ops::linearForward<T>(W.y1.topRows(n), weightOf(P_, s_.qkv).bottomRows(w), biasOf(P_, s_.qkv).tail(w), t.v);
    segs_.runs(globalRow, globalRow + n, [&](Index rb, Index re, int32_t set) {
      ops::xcaApply<T>(t.v.middleRows(rb - globalRow, re - rb), att[set].A, W.o.middleRows(rb - globalRow, re - rb));
    });
    ops::linearForward<T>(W.o.topRows(n), weightOf(P_, s_.proj), biasOf(P_, s_.proj), t.z);
    W.x1.topRows(n) = W.xin.topRows(n) + (t.z.array().rowwise() * vecOf(P_, s_.gamma1, w).array()).matrix();
    residualBranch(n, W.x1, W.xh3, W.rs3, W.y3, t.a3, W.h3, t.u3, W.x2.topRows(n), s_.norm3, s_.lpi0, s_.lpi1,
                   s_.gamma3);
    residualBranch(n, W.x2, W.xh2, W.rs2, W.y2, t.a2, W.h2, t.u2, out, s_.norm2, s_.mlp0, s_.mlp1, s_.gamma2);
  }

  /// xout = xin + gamma * L1(GELU(L0(LN(xin)))); a, u, xout are the tile's n rows.
  void residualBranch(Index n, const Mat<T>& xin, Mat<T>& xh, RowVec<T>& rs, Mat<T>& y, MatRef<T> a, Mat<T>& h,
                      MatRef<T> u, MatRef<T> xout, const NormSlot& norm, const LinearSlot& l0, const LinearSlot& l1,
                      Index gamma) const {
    const Index w = c_.width;
    ops::layerNormForward<T>(xin.topRows(n), vecOf(P_, norm.weight, w), vecOf(P_, norm.bias, w), T(c_.layerNormEps),
                             xh.topRows(n), rs.head(n), y.topRows(n));
    ops::linearForward<T>(y.topRows(n), weightOf(P_, l0), biasOf(P_, l0), a);
    ops::geluForward<T>(a, h.topRows(n));
    ops::linearForward<T>(h.topRows(n), weightOf(P_, l1), biasOf(P_, l1), u);
    xout = xin.topRows(n) + (u.array().rowwise() * vecOf(P_, gamma, w).array()).matrix();
  }

  /// d: in dL/dxout, out dL/dxin of residualBranch; u, a: the tile's n rows; th: the
  /// GELU's kept derivative for a (restoreTile's, ops::geluForwardKeep), or null to compute it.
  void residualBranchBackward(Work<T>& W, Index n, Eigen::Ref<Mat<T>> d, CMatRef<T> u, const Mat<T>& xh,
                              const RowVec<T>& rs, CMatRef<T> a, const Mat<T>* th, const Mat<T>& h, const Mat<T>& y,
                              Index gamma,
                              const LinearSlot& l0, const LinearSlot& l1, const NormSlot& norm,
                              const GradView<T>& G, bool wantParams) const {
    const Index w = c_.width, hid = l0.out;
    auto du = W.du.topRows(n);
    VecMap<T> dgamma = G.v(gamma, w), db1 = G.b(l1);
    ops::scaleRowsBackward<T>(d, u, vecOf(P_, gamma, w), wantParams ? &dgamma : nullptr, du,
                              wantParams ? &db1 : nullptr);
    if (wantParams) ops::linearBackwardWeight<T>(h.topRows(n), du, G.W(l1));
    auto dh = W.dhid.topRows(n).leftCols(hid);
    ops::linearBackwardInput<T>(du, weightOf(P_, l1), dh);
    auto da = dh;
    const std::optional<CMatRef<T>> gate = th ? std::optional<CMatRef<T>>(th->topRows(n)) : std::nullopt;
    VecMap<T> db0 = G.b(l0);
    ops::geluBackwardSums<T>(a, gate ? &*gate : nullptr, dh, da, wantParams ? &db0 : nullptr);
    if (wantParams) ops::linearBackwardWeight<T>(y.topRows(n), da, G.W(l0));
    auto dy = W.dy.topRows(n);
    ops::linearBackwardInput<T>(da, weightOf(P_, l0), dy);
    auto gg = G.v(norm.weight, w);
    auto gb = G.v(norm.bias, w);
    ops::layerNormBackward<T>(xh.topRows(n), rs.head(n), vecOf(P_, norm.weight, w), dy, gg, gb, dy);
    d += dy;
  }

  const T* P_;
  const BlockSlot& s_;
  Mat<T>* stash_ = nullptr;
  const ModelConfig& c_;
  Segments segs_;
};

/// How many of a network's `blocks` keep their activations for `rows` tokens within the
/// options' budget (the first ones).
template <class T>
Index stashedBlocks(const ModelConfig& c, Index rows, Index blocks, const ChunkOptions& opt) {
  const double perBlock = double(rows) * double(Block<T>::stashWidth(c)) * double(sizeof(T));
  return std::min(blocks, Index(double(opt.activationBudget) / std::max(perBlock, 1.0)));
}

/// The stash matrices of `count` blocks, from the arena (`name`.k, rows x stashWidth).
template <class T>
std::vector<Mat<T>*> stashOf(Arena<T>& ar, const std::string& name, Index rows, Index count) {
  std::vector<Mat<T>*> out;
  for (Index k = 0; k < count; ++k) out.push_back(&ar.mat(name + std::to_string(k), rows, Block<T>::stashWidth(ar.config)));
  return out;
}

// ------------------------------------------------------------------ style
/// s = ReLU-MLP(table) with cached pre-activations; m_b = style_b(s).
template <class T>
struct StyleForward {
  std::array<Mat<T>, 4> pre;  // K x w pre-activations of the 4 layers
  Mat<T> s;                   // K x w
};

template <class T>
StyleForward<T> styleForward(const T* P, const ParameterLayout& L, const Mat<T>& table) {
  StyleForward<T> f;
  Mat<T> cur = table;
  for (int i = 0; i < 4; ++i) {
    f.pre[i].resize(table.rows(), L.config().width);
    ops::linearForward<T>(cur, weightOf(P, L.decStyle[i]), biasOf(P, L.decStyle[i]), f.pre[i]);
    cur = f.pre[i].array().max(T(0));
  }
  f.s = cur;
  return f;
}

/// ds -> parameter gradients (optional) and dtable.
template <class T>
Mat<T> styleBackward(const T* P, const ParameterLayout& L, const Mat<T>& table, const StyleForward<T>& f,
                     const Mat<T>& ds, const GradView<T>* G) {
  Mat<T> d = ds;
  for (int i = 3; i >= 0; --i) {
    Mat<T> da = (f.pre[i].array() > T(0)).select(d.array(), T(0));
    const Mat<T> in = i == 0 ? table : Mat<T>(f.pre[i - 1].array().max(T(0)));
    if (G) ops::linearBackwardParams<T>(in, da, G->W(L.decStyle[i]), G->b(L.decStyle[i]));
    d.resize(da.rows(), L.decStyle[i].in);
    ops::linearBackwardInput<T>(da, weightOf(P, L.decStyle[i]), d);
  }
  return d;
}

// ------------------------------------------------------------------ encoder
/// Several token sets in one token array (a training batch): the set of each
/// token, and each set's size. A single set needs none.
struct SetLayout {
  std::vector<int32_t> of;   ///< per token
  std::vector<Index> size;   ///< per set
  Segments segments() const { return Segments{&of, Index(size.size())}; }
};

template <class T>
struct EncoderRun {
  std::vector<Mat<T>> own;  // (an EncoderPass) the storage X points into; else X is the arena's
  std::vector<Mat<T>*> X;  // block inputs X[0..L-1] (+ X[L] rows [0, S) hold the final query tokens), in the arena
  std::vector<Mat<T>*> stash;  // the first blocks' kept activations (Block::keep), in the arena
  std::vector<std::vector<XcaAttention<T>>> att;  // per block, per set
  Mat<T> xhat;             // S x w: final LN of the query tokens
  std::vector<T> rstd;
  Mat<T> code;             // S x C
  std::optional<SetLayout> sets;  // S > 1: rows [0, S) are the queries, then each set's points in order
};

template <class T>
void checkSet(const Mat<T>& positions, const Mat<T>& offsets, const char* what) {
  if (positions.cols() != 3 || offsets.cols() != 3 || positions.rows() != offsets.rows())
    throw ShapeError(std::string(what) + ": positions and offsets must both be N x 3 (got " +
                     std::to_string(positions.rows()) + " x " + std::to_string(positions.cols()) + " and " +
                     std::to_string(offsets.rows()) + " x " + std::to_string(offsets.cols()) + ")");
  if (positions.rows() < 1) throw ShapeError(std::string(what) + ": the point set is empty");
}

/// Embedding tile: rows [b, e) of the N input points -> e1 (position), e2 (offset), cat, merged (n x w).
template <class T>
void encoderEmbedTile(const T* P, const ParameterLayout& L, const Mat<T>& pos, const Mat<T>& off, Index b, Index n,
                      Work<T>& W) {
  const ModelConfig& c = L.config();
  const T s = T(1) / T(c.positionScale), os = T(1) / T(c.offsetScale);
  for (int k = 0; k < 3; ++k) W.in3.col(k).head(n) = (pos.col(k).segment(b, n).array() - T(c.positionCenter[k])) * s;
  mlp4Forward(P, L.encPosition, W.in3.topRows(n), n, W.ma, W.mh, W.e1.topRows(n));
  W.in3.topRows(n) = off.middleRows(b, n) * os;
  mlp4Forward(P, L.encOffset, W.in3.topRows(n), n, W.na, W.nh, W.e2.topRows(n));
  W.cat.topRows(n).leftCols(c.width) = W.e1.topRows(n);
  W.cat.topRows(n).rightCols(c.width) = W.e2.topRows(n);
}

/// The encoder over S point sets at once: `counts` (empty: one set) splits the
/// N input points into consecutive sets. Token rows: the S query tokens, then
/// each set's points in order (for one set: the query, then its points).
template <class T>
EncoderRun<T> encoderRunForward(const Parameters<T>& params, const Mat<T>& pos, const Mat<T>& off, const ChunkOptions& opt,
                             bool keepAll, Arena<T>& ar, const std::vector<Index>& counts = {},
                             bool owned = false, Index stashed = 0) {
  checkSet(pos, off, "encode");
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const Index N = pos.rows(), w = c.width, nb = c.encoderBlocks, S = counts.empty() ? 1 : Index(counts.size());
  EncoderRun<T> run;
  if (S > 1) {
    SetLayout& sl = run.sets.emplace();
    sl.size = counts;
    sl.of.reserve(size_t(N + S));
    for (Index k = 0; k < S; ++k) sl.of.push_back(int32_t(k));
    for (Index k = 0; k < S; ++k) sl.of.insert(sl.of.end(), size_t(counts[size_t(k)]), int32_t(k));
    if (Index(sl.of.size()) != N + S) throw ShapeError("encode: the set sizes do not add up to the point count");
  }
  const Segments segs = S > 1 ? run.sets->segments() : Segments{};
  if (owned) {
    run.own.reserve(size_t(nb + 1));  // X points into it: no reallocation
    for (Index k = 0; k <= nb; ++k) run.X.push_back(&run.own.emplace_back(N + S, w));
  } else {
    for (Index k = 0; k < (keepAll ? nb + 1 : 1); ++k) run.X.push_back(&ar.mat("enc.X" + std::to_string(k), N + S, w));
  }
  Mat<T>& X0 = *run.X[0];
  for (Index k = 0; k < S; ++k) X0.row(k) = vecOf(P, L.encQuery, w);
  TilePlan ep(N, opt.chunk);
  forTiles(ep, [&](Index, Index b, Index e) {
    const Index n = e - b;
    Work<T>& W = ar.pool.get(ep.chunk);
    encoderEmbedTile(P, L, pos, off, b, n, W);
    auto out = X0.middleRows(b + S, n);
    ops::linearForward<T>(W.cat.topRows(n), weightOf(P, L.encMerge), biasOf(P, L.encMerge), out);
  });
  TilePlan plan(N + S, opt.chunk);
  Modulation<T> none;
  run.stash = stashOf(ar, "enc.S", N + S, keepAll && !owned ? stashed : 0);
  const auto block = [&](Index bi) {
    Block<T> blk(P, L.encBlocks[size_t(bi)], c, &segs);
    if (bi < Index(run.stash.size())) blk.keep(run.stash[size_t(bi)]);
    return blk;
  };
  // Block k's output pass also gathers block k + 1's sums; the last one is applied to
  // the query tokens alone (only they are read after it).
  if (nb > 0) run.att.push_back(block(0).attentionSets(*run.X[0], none, plan, ar));
  for (Index bi = 0; bi < nb; ++bi) {
    const Block<T> blk = block(bi);
    const Mat<T>& Xin = keepAll ? *run.X[size_t(bi)] : *run.X[0];
    Mat<T>& Xout = keepAll ? *run.X[size_t(bi) + 1] : *run.X[0];
    if (bi + 1 < nb)
      run.att.push_back(blk.applyThenStats(Xin, none, run.att.back().data(), plan, Xout, block(bi + 1), none, ar));
    else
      blk.apply(Xin, none, run.att.back().data(), plan, S, Xout, ar);
  }
  run.xhat.resize(S, w);
  run.code.resize(S, c.codeSize);
  for (Index k = 0; k < S; ++k) {
    const RowVec<T> q = run.X.back()->row(k);
    const T mean = q.sum() / T(w);
    const T var = (q.array() - mean).square().sum() / T(w);
    run.rstd.push_back(T(1) / std::sqrt(var + T(c.layerNormEps)));
    const RowVec<T> xhat = (q.array() - mean) * run.rstd.back();
    run.xhat.row(k) = xhat;
    RowVec<T> y = xhat.cwiseProduct(vecOf(P, L.encNorm.weight, w)) + vecOf(P, L.encNorm.bias, w);
    run.code.row(k) = y * weightOf(P, L.encCode).transpose() + biasOf(P, L.encCode);
  }
  return run;
}

/// Backward of encoderForward given dcode (S x C, one row per set).
template <class T>
void encoderRunBackward(const Parameters<T>& params, const Mat<T>& pos, const Mat<T>& off, const EncoderRun<T>& run,
                     const Mat<T>& dcode, T* grad, const ChunkOptions& opt, Arena<T>& ar) {
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const Index N = pos.rows(), w = c.width, nb = c.encoderBlocks, S = run.xhat.rows();
  GradView<T> G{grad, 0};
  Mat<T>& dX = ar.mat("dX", N + S, w);
  dX.topRows(N + S).setZero();
  for (Index k = 0; k < S; ++k) {
    const RowVec<T> xhat = run.xhat.row(k), dk = dcode.row(k);
    RowVec<T> y = xhat.cwiseProduct(vecOf(P, L.encNorm.weight, w)) + vecOf(P, L.encNorm.bias, w);
    G.W(L.encCode).noalias() += dk.transpose() * y;
    G.b(L.encCode) += dk;
    RowVec<T> dy = dk * weightOf(P, L.encCode);
    G.v(L.encNorm.weight, w) += dy.cwiseProduct(xhat);
    G.v(L.encNorm.bias, w) += dy;
    RowVec<T> g = dy.cwiseProduct(vecOf(P, L.encNorm.weight, w));
    const T mg = g.sum() / T(w), mgx = g.dot(xhat) / T(w);
    dX.row(k) = (g.array() - mg - xhat.array() * mgx) * run.rstd[size_t(k)];
  }
  const Segments segs = run.sets ? run.sets->segments() : Segments{};
  TilePlan plan(N + S, opt.chunk);
  Mat<T>& dXres = ar.mat("dXres", N + S, w);
  Mat<T>& dV = ar.mat("dV", N + S, w);
  Modulation<T> none;
  for (Index bi = nb - 1; bi >= 0; --bi) {
    const BlockSlot& s = L.encBlocks[size_t(bi)];
    Block<T> blk(P, s, c, &segs);
    if (bi < Index(run.stash.size())) blk.keep(run.stash[size_t(bi)]);
    const Index active = bi + 1 == nb ? S : N + S;
    blk.backward(*run.X[size_t(bi)], none, run.att[size_t(bi)].data(), plan, active, dX, grad + s.begin, nullptr,
                 dXres, dV, ar);
  }
  for (Index k = 0; k < S; ++k) G.v(L.encQuery, w) += dX.row(k);
  TilePlan ep(N, opt.chunk);
  // The embedding's parameters precede the blocks in the layout: accumulate per slab over that prefix only.
  const Index prefix = L.encQuery;
  T* slabGrad = slabBuffers(ar, "embed.grad", ep, grad, prefix);
  forTiles(ep, [&](Index slab, Index b, Index e) {
    const Index n = e - b;
    Work<T>& W = ar.pool.get(ep.chunk);
    GradView<T> SG{slabGrad + slab * prefix, 0};
    encoderEmbedTile(P, L, pos, off, b, n, W);
    auto dm = dX.middleRows(b + S, n);
    ops::linearBackwardParams<T>(W.cat.topRows(n), dm, SG.W(L.encMerge), SG.b(L.encMerge));
    auto dcat = W.dcat.topRows(n);
    ops::linearBackwardInput<T>(dm, weightOf(P, L.encMerge), dcat);
    // offset branch, then position branch (W.in3 holds each branch's normalised input in turn)
    const T s = T(1) / T(c.positionScale), os = T(1) / T(c.offsetScale);
    W.in3.topRows(n) = off.middleRows(b, n) * os;
    mlp4Backward(P, L.encOffset, W.in3.topRows(n), n, W.na, W.nh, dcat.rightCols(w), SG, W.e2, nullptr);
    for (int k = 0; k < 3; ++k) W.in3.col(k).head(n) = (pos.col(k).segment(b, n).array() - T(c.positionCenter[k])) * s;
    mlp4Backward(P, L.encPosition, W.in3.topRows(n), n, W.ma, W.mh, dcat.leftCols(w), SG, W.e1, nullptr);
  });
  finishSlabs(ep, grad, slabGrad, prefix, SlabOrder::InTurn);
}

// ------------------------------------------------------------------ decoder
template <class T>
struct DecoderStyle {
  std::vector<StyleForward<T>> perTable;  // one per code table
  std::vector<Mat<T>> mod;                // per block: K x w modulation table
};

template <class T>
DecoderStyle<T> decoderStyle(const Parameters<T>& params, const DecoderCodes<T>& codes) {
  const ParameterLayout& L = *params.layout;
  const T* P = params.data();
  DecoderStyle<T> st;
  for (const Mat<T>& t : codes.tables) st.perTable.push_back(styleForward(P, L, t));
  for (size_t b = 0; b < L.decBlocks.size(); ++b) {
    const StyleForward<T>& f = st.perTable[codes.tables.size() == 1 ? 0 : b];
    Mat<T> m(f.s.rows(), L.config().width);
    ops::linearForward<T>(f.s, weightOf(P, L.decBlocks[b].style), biasOf(P, L.decBlocks[b].style), m);
    st.mod.push_back(std::move(m));
  }
  return st;
}

template <class T>
void decoderPositionTile(const T* P, const ParameterLayout& L, PointsRef<T> pos, Index b, Index n, Work<T>& W) {
  const ModelConfig& c = L.config();
  const T s = T(1) / T(c.positionScale);
  for (int k = 0; k < 3; ++k) W.in3.col(k).head(n) = (pos.col(k).segment(b, n).array() - T(c.positionCenter[k])) * s;
  mlp4Forward(P, L.decPosition, W.in3.topRows(n), n, W.ma, W.mh, W.e1.topRows(n));
}

/// Head on rows [b, b+n) of X: LN -> MLP4 -> W.head (raw, normalised offsets).
template <class T>
void decoderHeadTile(const T* P, const ParameterLayout& L, const Mat<T>& X, Index b, Index n, Work<T>& W) {
  const ModelConfig& c = L.config();
  const Index w = c.width;
  ops::layerNormForward<T>(X.middleRows(b, n), vecOf(P, L.decNorm.weight, w), vecOf(P, L.decNorm.bias, w),
                           T(c.layerNormEps), W.xh1.topRows(n), W.rs1.head(n), W.y1.topRows(n));
  mlp4Forward(P, L.decOffset, W.y1.topRows(n), n, W.ma, W.mh, W.head.topRows(n));
}

template <class T>
void checkDecodeInput(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions) {
  if (positions.cols() != 3)
    throw ShapeError("decode: positions must be N x 3 (got " + std::to_string(positions.cols()) + " columns)");
  codes.validate(params.config(), positions.rows());
}

template <class T>
Modulation<T> modulationOf(const DecoderStyle<T>& st, const DecoderCodes<T>& codes, size_t block) {
  Modulation<T> m;
  m.table = &st.mod[block];
  m.index = &codes.tokenCode;
  return m;
}

/// Offsets of `pos` with every block's attention given: per tile, the blocks
/// applied in turn to the tile's tokens, then the head. No sums, O(chunk) memory.
template <class T>
Mat<T> decodeWithAttention(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> pos,
                           const std::vector<XcaAttention<T>>& att, const ChunkOptions& opt, Arena<T>& ar) {
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const DecoderStyle<T> st = decoderStyle(params, codes);
  TilePlan plan(pos.rows(), opt.chunk);
  Mat<T> out(pos.rows(), 3);
  forTiles(plan, [&](Index, Index b, Index e) {
    const Index n = e - b;
    Work<T>& W = ar.pool.get(plan.chunk);
    Mat<T>& tileX = W.e2;  // the tile's tokens, rows [0, n)
    decoderPositionTile(P, L, pos, b, n, W);
    tileX.topRows(n) = W.e1.topRows(n);
    for (size_t j = 0; j < att.size(); ++j) {
      Block<T> blk(P, L.decBlocks[j], c);
      blk.applyTile(tileX, 0, b, n, modulationOf(st, codes, j), &att[j], W, tileX.topRows(n));
    }
    decoderHeadTile(P, L, tileX, 0, n, W);
    out.middleRows(b, n) = W.head.topRows(n) * T(c.offsetScale);
  });
  return out;
}

/// Every decoder block's attention over `pos`, with block inputs recomputed per
/// tile instead of stored: stage k recomputes block k's input tile by tile (the
/// blocks before it applied with their known attention) and gathers its sums.
template <class T>
std::vector<XcaAttention<T>> attentionRecompute(const Parameters<T>& params, const DecoderCodes<T>& codes,
                                                PointsRef<T> pos, const ChunkOptions& opt, Arena<T>& ar) {
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const Index w = c.width, nb = c.decoderBlocks;
  const DecoderStyle<T> st = decoderStyle(params, codes);
  TilePlan plan(pos.rows(), opt.chunk);
  std::vector<XcaAttention<T>> att;
  for (Index k = 0; k < nb; ++k) {
    XcaSums sums(plan.slabs, w, c.headDim());
    forTiles(plan, [&](Index slab, Index b, Index e) {
      const Index n = e - b;
      Work<T>& W = ar.pool.get(plan.chunk);
      Mat<T>& tileX = W.e2;
      decoderPositionTile(P, L, pos, b, n, W);
      tileX.topRows(n) = W.e1.topRows(n);
      for (Index j = 0; j < k; ++j) {
        Block<T> blk(P, L.decBlocks[size_t(j)], c);
        blk.applyTile(tileX, 0, b, n, modulationOf(st, codes, size_t(j)), &att[size_t(j)], W, tileX.topRows(n));
      }
      Block<T>(P, L.decBlocks[size_t(k)], c).statsTile(tileX, 0, b, n, modulationOf(st, codes, size_t(k)), W, sums,
                                                       slab);
    });
    att.push_back(std::move(sums.attention<T>(Block<T>(P, L.decBlocks[size_t(k)], c).temperature())[0]));
  }
  return att;
}

/// The streaming decoder: block inputs are recomputed per tile instead of stored.
template <class T>
Mat<T> decodeRecompute(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> pos,
                       const ChunkOptions& opt, Arena<T>& ar) {
  return decodeWithAttention(params, codes, pos, attentionRecompute(params, codes, pos, opt, ar), opt, ar);
}

/// Decoding with the block inputs kept in one N x w buffer (updated in place).
/// (attentions: when not null, receives every block's attention)
template <class T>
Mat<T> decodeStored(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> pos,
                    const ChunkOptions& opt, Arena<T>& ar, std::vector<XcaAttention<T>>* attentions = nullptr) {
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const Index N = pos.rows(), w = c.width;
  const DecoderStyle<T> st = decoderStyle(params, codes);
  TilePlan plan(N, opt.chunk);
  Mat<T>& X = ar.mat("X", N, w);
  Mat<T> out(N, 3);
  forTiles(plan, [&](Index, Index b, Index e) {
    Work<T>& W = ar.pool.get(plan.chunk);
    decoderPositionTile(P, L, pos, b, e - b, W);
    X.middleRows(b, e - b) = W.e1.topRows(e - b);
  });
  const size_t nb = L.decBlocks.size();
  // Block k's output pass also gathers block k + 1's sums.
  XcaAttention<T> att;
  if (nb > 0) att = Block<T>(P, L.decBlocks[0], c).attention(X, modulationOf(st, codes, 0), plan, ar);
  for (size_t bi = 0; bi < nb; ++bi) {
    const Block<T> blk(P, L.decBlocks[bi], c);
    const Modulation<T> mod = modulationOf(st, codes, bi);
    if (attentions) {
      attentions->push_back(att);
      if (bi + 1 == nb) return out;  // the context needs no last apply or head
    }
    if (bi + 1 < nb) {
      att = std::move(blk.applyThenStats(X, mod, &att, plan, X, Block<T>(P, L.decBlocks[bi + 1], c),
                                         modulationOf(st, codes, bi + 1), ar)[0]);
    } else {
      blk.apply(X, mod, &att, plan, N, X, ar);
    }
  }
  forTiles(plan, [&](Index, Index b, Index e) {
    Work<T>& W = ar.pool.get(plan.chunk);
    decoderHeadTile(P, L, X, b, e - b, W);
    out.middleRows(b, e - b) = W.head.topRows(e - b) * T(c.offsetScale);
  });
  return out;
}

/// The decoder's forward pass over every block with the block inputs stored:
/// X[k] is block k's input, X[nb] the head's. The buffers are the arena's, or
/// `own`'s (a DecoderPass keeps them).
template <class T>
struct DecoderRun {
  DecoderStyle<T> style;
  std::vector<Mat<T>> own;
  std::vector<Mat<T>*> X;
  std::vector<Mat<T>*> stash;  // the first blocks' kept activations (Block::keep), in the arena
  std::vector<std::vector<XcaAttention<T>>> att;  // per block, per set
};

template <class T>
DecoderRun<T> decoderRun(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> pos,
                         const TilePlan& plan, const Segments& segs, Arena<T>& ar, bool owned, Index stashed = 0) {
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const Index N = pos.rows(), w = c.width, nb = c.decoderBlocks;
  DecoderRun<T> run;
  run.style = decoderStyle(params, codes);
  if (owned) {
    run.own.reserve(size_t(nb + 1));  // X points into it: no reallocation
    for (Index k = 0; k <= nb; ++k) run.X.push_back(&run.own.emplace_back(N, w));
  } else {
    for (Index k = 0; k <= nb; ++k) run.X.push_back(&ar.mat("dec.X" + std::to_string(k), N, w));
  }
  auto X = [&](size_t k) -> Mat<T>& { return *run.X[k]; };
  forTiles(plan, [&](Index, Index b, Index e) {
    Work<T>& W = ar.pool.get(plan.chunk);
    decoderPositionTile(P, L, pos, b, e - b, W);
    X(0).middleRows(b, e - b) = W.e1.topRows(e - b);
  });
  run.stash = stashOf(ar, "dec.S", N, owned ? 0 : stashed);
  const auto block = [&](size_t bi) {
    Block<T> blk(P, L.decBlocks[bi], c, &segs);
    if (bi < run.stash.size()) blk.keep(run.stash[bi]);
    return blk;
  };
  // Block k's output pass also gathers block k + 1's sums.
  if (nb > 0) run.att.push_back(block(0).attentionSets(X(0), modulationOf(run.style, codes, 0), plan, ar));
  for (size_t bi = 0; bi < size_t(nb); ++bi) {
    const Block<T> blk = block(bi);
    const Modulation<T> mod = modulationOf(run.style, codes, bi);
    if (bi + 1 < size_t(nb))
      run.att.push_back(blk.applyThenStats(X(bi), mod, run.att.back().data(), plan, X(bi + 1), block(bi + 1),
                                           modulationOf(run.style, codes, bi + 1), ar));
    else
      blk.apply(X(bi), mod, run.att.back().data(), plan, N, X(bi + 1), ar);
  }
  return run;
}

/// The head per tile of the run's last buffer; seed(slab, b, e, head, r) reads the
/// tile's raw output and writes r = dL/d(raw) (n x 3; it may also accumulate a loss).
/// When backward, the head's gradients go to slab buffers (reduced into
/// paramGrad) and dL/d(head input) to dX (N x w).
template <class T, class Seed>
void decoderHeadPass(const Parameters<T>& params, const DecoderRun<T>& run, const TilePlan& plan, bool backward,
                     bool wantParams, T* paramGrad, Mat<T>& dX, Arena<T>& ar, Seed&& seed) {
  const ParameterLayout& L = *params.layout;
  const T* P = params.data();
  const Index w = L.config().width;
  const Mat<T>& Xh = *run.X.back();
  const Index headBegin = L.decNorm.weight, headSize = L.size() - headBegin;
  T* slabGrad = backward ? slabBuffers(ar, "head.grad", plan, paramGrad + headBegin, headSize) : nullptr;
  forTiles(plan, [&](Index slab, Index b, Index e) {
    const Index n = e - b;
    Work<T>& W = ar.pool.get(plan.chunk);
    decoderHeadTile(P, L, Xh, b, n, W);
    auto r = W.dhead.topRows(n);
    seed(slab, b, e, W.head.topRows(n), r);
    if (!backward) return;
    GradView<T> G{slabGrad + slab * headSize, headBegin};
    auto dy = W.dy.topRows(n);
    MatRef<T> dyRef(dy);
    mlp4Backward(P, L.decOffset, W.y1.topRows(n), n, W.ma, W.mh, r, G, W.e2, &dyRef, wantParams);
    auto gg = G.v(L.decNorm.weight, w);
    auto gb = G.v(L.decNorm.bias, w);
    ops::layerNormBackward<T>(W.xh1.topRows(n), W.rs1.head(n), vecOf(P, L.decNorm.weight, w), dy, gg, gb, dy);
    dX.middleRows(b, n) = dy;
  });
  if (backward) finishSlabs(plan, paramGrad + headBegin, slabGrad, headSize, SlabOrder::InTurn);
}

/// Code table t's gradient accumulator: zero when it does not have the table's shape yet.
template <class T>
Mat<T>& codeGradOf(std::vector<Mat<T>>& codeGrad, size_t t, const Mat<T>& table) {
  Mat<T>& g = codeGrad[t];
  if (g.rows() != table.rows() || g.cols() != table.cols()) g = Mat<T>::Zero(table.rows(), table.cols());
  return g;
}

/// The blocks' backward pass, last to first, from dX = dL/d(head input), then the
/// position MLP and the style layers down to the codes. paramGrad: the whole
/// buffer (a scratch one when !wantParams: terms still computed land there).
template <class T>
void decoderBlocksBackward(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> pos,
                           const DecoderRun<T>& run, const TilePlan& plan, const Segments& segs, Mat<T>& dX,
                           T* paramGrad, std::vector<Mat<T>>* codeGrad, bool wantParams, Arena<T>& ar) {
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const T* P = params.data();
  const Index N = pos.rows(), w = c.width, nb = c.decoderBlocks;
  const DecoderStyle<T>& st = run.style;
  Mat<T>& dXres = ar.mat("dXres", N, w);
  Mat<T>& dV = ar.mat("dV", N, w);
  std::vector<Mat<T>> dmod(static_cast<size_t>(nb));
  for (Index bi = nb - 1; bi >= 0; --bi) {
    const BlockSlot& s = L.decBlocks[size_t(bi)];
    Block<T> blk(P, s, c, &segs);
    if (bi < Index(run.stash.size())) blk.keep(run.stash[size_t(bi)]);
    dmod[size_t(bi)] = Mat<T>::Zero(st.mod[size_t(bi)].rows(), w);
    blk.backward(*run.X[size_t(bi)], modulationOf(st, codes, size_t(bi)), run.att[size_t(bi)].data(), plan, N, dX,
                 paramGrad + s.begin, &dmod[size_t(bi)], dXres, dV, ar, wantParams);
  }
  // Position MLP (its gradient only feeds its own parameters).
  if (wantParams) {
    const Index pBegin = L.decPosition[0].weight, pEnd = L.decStyle[0].weight;
    const Index pSize = pEnd - pBegin;
    T* pg = slabBuffers(ar, "position.grad", plan, paramGrad + pBegin, pSize);
    forTiles(plan, [&](Index slab, Index b, Index e) {
      const Index n = e - b;
      Work<T>& W = ar.pool.get(plan.chunk);
      decoderPositionTile(P, L, pos, b, n, W);
      GradView<T> G{pg + slab * pSize, pBegin};
      mlp4Backward(P, L.decPosition, W.in3.topRows(n), n, W.ma, W.mh, dX.middleRows(b, n), G, W.e2, nullptr);
    });
    finishSlabs(plan, paramGrad + pBegin, pg, pSize, SlabOrder::InTurn);
  }
  // Style layers and the shared style MLP, down to the codes.
  GradView<T> G{paramGrad, 0};
  std::vector<Mat<T>> ds(st.perTable.size());
  for (size_t t = 0; t < ds.size(); ++t) ds[t] = Mat<T>::Zero(st.perTable[t].s.rows(), w);
  for (size_t bi = 0; bi < size_t(nb); ++bi) {
    const size_t t = codes.tables.size() == 1 ? 0 : bi;
    const LinearSlot& sl = L.decBlocks[bi].style;
    if (wantParams) ops::linearBackwardParams<T>(st.perTable[t].s, dmod[bi], G.W(sl), G.b(sl));
    ds[t].noalias() += dmod[bi] * weightOf(P, sl);
  }
  if (codeGrad) codeGrad->resize(codes.tables.size());
  for (size_t t = 0; t < ds.size(); ++t) {
    Mat<T> dtable = styleBackward(P, L, codes.tables[t], st.perTable[t], ds[t], wantParams ? &G : nullptr);
    if (codeGrad) codeGradOf(*codeGrad, t, codes.tables[t]) += dtable;
  }
}

/// Per slab and set, the loss terms of the raw output tile `head` against `target`
/// rows [b, e) (model units), and r = seed * dLoss/d(raw) when `backward` (the
/// mean over a set's own points: `sizes`, or N for one set).
template <class T>
struct LossSeed {
  const Mat<T>& target;
  const Segments& segs;
  const std::vector<Index>* sizes;  // per set, or null: one set of N points
  Index N;
  T weight, invScale;
  DecoderLoss kind;
  bool backward;
  std::vector<double>& slabLoss;  // [slab * sets + set]

  template <class H, class R>
  void operator()(Index slab, Index b, Index e, const H& head, R& r) const {
    const bool distance = kind == DecoderLoss::MeanDistance;
    r = head - target.middleRows(b, e - b) * invScale;
    segs.runs(b, e, [&](Index rb, Index re, int32_t set) {
      auto rr = r.middleRows(rb - b, re - rb);
      double& acc = slabLoss[size_t(slab * segs.count + set)];
      const Index n = sizes ? (*sizes)[size_t(set)] : N;
      const T sd = distance ? weight / T(n) : T(2) * weight / T(3 * n);
      if (distance) {
        for (Index i = 0; i < rr.rows(); ++i) {
          const T d = std::sqrt(rr.row(i).squaredNorm() + T(1e-12));
          acc += double(d);
          if (backward) rr.row(i) *= sd / d;  // d|r|/dr = r / |r|
        }
      } else {
        acc += double(rr.squaredNorm());
        if (backward) rr *= sd;
      }
    });
  }
  /// The sum over the sets of each one's mean, the slabs added in order.
  double total(Index slabs) const {
    const bool distance = kind == DecoderLoss::MeanDistance;
    double loss = 0;
    if (!sizes) {
      for (double l : slabLoss) loss += l;
      return loss / (distance ? double(N) : double(3 * N));
    }
    for (Index set = 0; set < segs.count; ++set) {
      double l = 0;
      for (Index sl = 0; sl < slabs; ++sl) l += slabLoss[size_t(sl * segs.count + set)];
      loss += l / (distance ? double((*sizes)[size_t(set)]) : double(3 * (*sizes)[size_t(set)]));
    }
    return loss;
  }
};

template <class T>
void checkDecoderTarget(PointsRef<T> pos, const Mat<T>& target) {
  if (target.rows() != pos.rows() || target.cols() != 3)
    throw ShapeError("decoder loss: target offsets must be " + std::to_string(pos.rows()) + " x 3 (got " +
                     std::to_string(target.rows()) + " x " + std::to_string(target.cols()) + ")");
  if (pos.rows() < 1) throw ShapeError("decoder loss: the point set is empty");
}

/// The decoder's offset head (the last Linear of its MLP) is zero, weights and bias, and the
/// positions are finite (the codes are checked already): every offset is then exactly 0,
/// whatever the blocks compute (a format-2 model of train's default recipe, which takes no
/// network steps, is its basis alone). Non-finite positions take the full path.
template <class T>
bool offsetsAreZero(const Parameters<T>& params, PointsRef<T> positions) {
  const LinearSlot& head = params.layout->decOffset[3];
  const T* p = params.data();
  if (std::any_of(p + head.weight, p + head.weight + Index(head.in) * head.out, [](T v) { return v != T(0); }) ||
      std::any_of(p + head.bias, p + head.bias + head.out, [](T v) { return v != T(0); }))
    return false;
  return positions.allFinite();
}

/// Decoder forward, loss, and (when asked) backward, fused: the head's output is
/// never stored. With `sets` (several point sets decoded at once, codes.tokenCode
/// the set of each point): attention per set, and the sum over the sets of each
/// one's loss.
template <class T>
T decoderTrain(const Parameters<T>& params, const DecoderCodes<T>& codes, const Mat<T>& pos, const Mat<T>& target,
               T* paramGrad, std::vector<Mat<T>>* codeGrad, T weight, const ChunkOptions& opt, Arena<T>& ar,
               DecoderLoss kind = DecoderLoss::MeanSquared, Mat<T>* outputGrad = nullptr,
               const SetLayout* sets = nullptr) {
  checkDecodeInput(params, codes, pos);
  checkDecoderTarget<T>(pos, target);
  const ParameterLayout& L = *params.layout;
  const ModelConfig& c = L.config();
  const Index N = pos.rows(), w = c.width;
  const bool backward = paramGrad || codeGrad || outputGrad;
  if (outputGrad) outputGrad->resize(N, 3);
  TilePlan plan(N, opt.chunk);
  const Segments segs = sets ? sets->segments() : Segments{};
  if (!paramGrad && offsetsAreZero(params, pos)) {
    // No parameter gradients (fitting) and a zero head: the network's offsets are exactly 0
    // and pass the codes no gradient. The loss of that zero output, tile by tile in the
    // same slabs as the full pass below, which gives the same loss and outputGrad.
    std::vector<double> slabLoss(size_t(plan.slabs * segs.count), 0.0);
    const T invScale = T(1) / T(c.offsetScale);
    const LossSeed<T> seed{target, segs, sets ? &sets->size : nullptr, N, weight, invScale, kind, backward, slabLoss};
    forTiles(plan, [&](Index slab, Index b, Index e) {
      Mat<T> r(e - b, 3);
      seed(slab, b, e, Mat<T>::Zero(e - b, 3), r);
      if (outputGrad) outputGrad->middleRows(b, e - b) = r * invScale;
    });
    if (codeGrad) {
      codeGrad->resize(codes.tables.size());
      for (size_t t = 0; t < codes.tables.size(); ++t) codeGradOf(*codeGrad, t, codes.tables[t]);
    }
    return T(seed.total(plan.slabs));
  }
  const DecoderRun<T> run = decoderRun<T>(params, codes, pos, plan, segs, ar, false,
                                          backward ? stashedBlocks<T>(c, N, c.decoderBlocks, opt) : 0);
  const bool wantParams = paramGrad != nullptr;  // false: code gradients only (fitting)
  if (backward && !paramGrad)  // the parameter terms still computed on this path land in a scratch buffer
    paramGrad = ar.zeros("scratch.grad", size_t(L.size()));
  std::vector<double> slabLoss(size_t(plan.slabs * segs.count), 0.0);
  const T invScale = T(1) / T(c.offsetScale);
  const LossSeed<T> seed{target, segs, sets ? &sets->size : nullptr, N, weight, invScale, kind, backward, slabLoss};
  Mat<T>& dX = ar.mat("dX", backward ? N : 0, w);
  decoderHeadPass(params, run, plan, backward, wantParams, paramGrad, dX, ar,
                  [&](Index slab, Index b, Index e, const auto& head, auto& r) {
                    seed(slab, b, e, head, r);
                    if (outputGrad) outputGrad->middleRows(b, e - b) = r * invScale;  // the head's output is offset / offset_scale
                  });
  const double loss = seed.total(plan.slabs);
  if (backward) decoderBlocksBackward<T>(params, codes, pos, run, plan, segs, dX, paramGrad, codeGrad, wantParams, ar);
  return T(loss);
}

}  // namespace network_internal

using namespace network_internal;

template <class T>
struct Workspace<T>::Impl : Arena<T> {
  using Arena<T>::Arena;
};
template <class T>
Workspace<T>::Workspace() = default;
template <class T>
Workspace<T>::~Workspace() = default;
template <class T>
Workspace<T>::Workspace(Workspace&&) noexcept = default;
template <class T>
Workspace<T>& Workspace<T>::operator=(Workspace&&) noexcept = default;
template <class T>
typename Workspace<T>::Impl& Workspace<T>::impl(const ModelConfig& c) {
  const auto same = [](const ModelConfig& a, const ModelConfig& b) {
    return a.width == b.width && a.heads == b.heads && a.mlpRatio == b.mlpRatio && a.codeSize == b.codeSize;
  };
  if (!impl_ || !same(impl_->config, c)) impl_ = std::make_unique<Impl>(c);
  return *impl_;
}

namespace {
/// The caller's workspace, or a call-local one.
template <class T>
struct ArenaFor {
  ArenaFor(const ModelConfig& c, Workspace<T>* ws) {
    if (!ws) {
      local.emplace();
      ws = &*local;
    }
    arena = &ws->impl(c);
  }
  std::optional<Workspace<T>> local;
  Arena<T>* arena;
};
}  // namespace

template <class T>
void DecoderCodes<T>::validate(const ModelConfig& config, Index points) const {
  if (tables.empty()) throw ShapeError("decoder codes: no code given");
  if (tables.size() != 1 && tables.size() != size_t(config.decoderBlocks))
    throw ShapeError("decoder codes: " + std::to_string(tables.size()) + " code tables for " +
                     std::to_string(config.decoderBlocks) + " decoder blocks (give 1 or one per block)");
  const Index K = tables[0].rows();
  for (const Mat<T>& t : tables) {
    if (t.cols() != config.codeSize)
      throw ShapeError("decoder codes: code size " + std::to_string(t.cols()) + ", the model expects " +
                       std::to_string(config.codeSize));
    if (t.rows() != K || K < 1) throw ShapeError("decoder codes: every table must have the same, positive row count");
    if (!t.allFinite()) throw NonFiniteError("decoder codes: a code holds NaN or Inf");
  }
  if (tokenCode.empty()) {
    if (K != 1) throw ShapeError("decoder codes: " + std::to_string(K) + " codes per table but no per-point index");
    return;
  }
  if (Index(tokenCode.size()) != points)
    throw ShapeError("decoder codes: " + std::to_string(tokenCode.size()) + " per-point code indices for " +
                     std::to_string(points) + " points");
  for (int32_t i : tokenCode)
    if (i < 0 || i >= K) throw ShapeError("decoder codes: per-point code index " + std::to_string(i) + " out of range");
}

template <class T>
RowVec<T> encode(const Parameters<T>& params, const Mat<T>& positions, const Mat<T>& offsets,
                 const ChunkOptions& options, Workspace<T>* workspace) {
  ArenaFor<T> a(params.config(), workspace);
  return encoderRunForward(params, positions, offsets, options, false, *a.arena).code.row(0);
}

template <class T>
Mat<T> decode(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
              const ChunkOptions& options, Workspace<T>* workspace) {
  checkDecodeInput(params, codes, positions);
  if (positions.rows() == 0) return Mat<T>(0, 3);
  if (offsetsAreZero(params, positions)) return Mat<T>::Zero(positions.rows(), 3);
  ArenaFor<T> a(params.config(), workspace);
  Arena<T>& ar = *a.arena;
  const double stored = double(positions.rows()) * params.config().width * sizeof(T);
  if (stored <= double(options.memoryBudget)) return decodeStored(params, codes, positions, options, ar);
  return decodeRecompute(params, codes, positions, options, ar);
}

template <class T>
DecoderContext<T> decoderContext(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
                                 const ChunkOptions& options, Workspace<T>* workspace) {
  checkDecodeInput(params, codes, positions);
  if (positions.rows() == 0) throw ShapeError("decoder context: the context point set is empty");
  ArenaFor<T> a(params.config(), workspace);
  Arena<T>& ar = *a.arena;
  std::vector<XcaAttention<T>> att;
  const double stored = double(positions.rows()) * params.config().width * sizeof(T);
  if (stored <= double(options.memoryBudget))
    decodeStored(params, codes, positions, options, ar, &att);
  else
    att = attentionRecompute(params, codes, positions, options, ar);
  DecoderContext<T> ctx;
  ctx.points = positions.rows();
  for (XcaAttention<T>& x : att) ctx.attention.push_back(std::move(x.A));
  return ctx;
}

template <class T>
Mat<T> decode(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
              const DecoderContext<T>& context, const ChunkOptions& options, Workspace<T>* workspace) {
  checkDecodeInput(params, codes, positions);
  const ModelConfig& c = params.config();
  if (context.attention.size() != size_t(c.decoderBlocks))
    throw ShapeError("decode: the context holds " + std::to_string(context.attention.size()) +
                     " block attentions, the model has " + std::to_string(c.decoderBlocks) + " decoder blocks");
  std::vector<XcaAttention<T>> att(context.attention.size());
  for (size_t b = 0; b < att.size(); ++b) {
    const Mat<T>& A = context.attention[b];
    if (A.rows() != c.width || A.cols() != c.headDim())
      throw ShapeError("decode: a context attention of " + std::to_string(A.rows()) + " x " +
                       std::to_string(A.cols()) + ", the model's is " + std::to_string(c.width) + " x " +
                       std::to_string(c.headDim()));
    if (!A.allFinite()) throw NonFiniteError("decode: the context's attention holds NaN or Inf");
    att[b].A = A;
  }
  if (positions.rows() == 0) return Mat<T>(0, 3);
  if (offsetsAreZero(params, positions)) return Mat<T>::Zero(positions.rows(), 3);
  ArenaFor<T> a(c, workspace);
  return decodeWithAttention(params, codes, positions, att, options, *a.arena);
}

template <class T>
T lossAndGradient(const Parameters<T>& params, const ShapeSample<T>& sample, Parameters<T>& grad, T weight,
                  const ChunkOptions& options, Workspace<T>* workspace, DecoderLoss kind, const RowVec<T>* fixedHead) {
  if (grad.values.size() != params.values.size()) throw ShapeError("lossAndGradient: gradient buffer size mismatch");
  const Index C = params.config().codeSize, L = fixedHead ? fixedHead->size() : 0;
  if (L > C)
    throw ShapeError("lossAndGradient: a fixed code head of " + std::to_string(L) + " entries for a code of " +
                     std::to_string(C));
  ArenaFor<T> a(params.config(), workspace);
  Arena<T>& ar = *a.arena;
  const ModelConfig& c = params.config();
  const EncoderRun<T> run =
      encoderRunForward(params, sample.encoderPositions, sample.encoderOffsets, options, true, ar, {}, false,
                        stashedBlocks<T>(c, sample.encoderPositions.rows() + 1, c.encoderBlocks, options));
  RowVec<T> code = run.code.row(0);
  if (L > 0) code.head(L) = *fixedHead;
  std::vector<Mat<T>> dcode;
  const T loss = decoderTrain(params, DecoderCodes<T>::global(code), sample.decoderPositions, sample.decoderOffsets,
                              grad.data(), &dcode, weight, options, ar, kind);
  Mat<T> dz = dcode[0].row(0);
  if (L > 0) dz.leftCols(L).setZero();
  encoderRunBackward(params, sample.encoderPositions, sample.encoderOffsets, run, dz, grad.data(), options, ar);
  return loss;
}

template <class T>
T batchLossAndGradient(const Parameters<T>& params, const std::vector<ShapeSample<T>>& shapes, Parameters<T>& grad,
                       T weight, const ChunkOptions& options, Workspace<T>* workspace, DecoderLoss kind,
                       const std::vector<RowVec<T>>* fixedHeads) {
  const Index S = Index(shapes.size()), C = params.config().codeSize;
  if (S < 1) throw ShapeError("batchLossAndGradient: no shapes");
  if (grad.values.size() != params.values.size()) throw ShapeError("batchLossAndGradient: gradient buffer size mismatch");
  if (fixedHeads && Index(fixedHeads->size()) != S)
    throw ShapeError("batchLossAndGradient: " + std::to_string(fixedHeads->size()) + " fixed code heads for " +
                     std::to_string(S) + " shapes");
  bool decoderOnly = fixedHeads != nullptr;
  if (fixedHeads)
    for (const RowVec<T>& h : *fixedHeads) {
      if (h.size() > C)
        throw ShapeError("batchLossAndGradient: a fixed code head of " + std::to_string(h.size()) +
                         " entries for a code of " + std::to_string(C));
      decoderOnly = decoderOnly && h.size() == C;
    }
  Index ne = 0, nd = 0;
  for (const ShapeSample<T>& sh : shapes) {
    if (!decoderOnly) checkSet(sh.encoderPositions, sh.encoderOffsets, "batchLossAndGradient (encoder)");
    checkSet(sh.decoderPositions, sh.decoderOffsets, "batchLossAndGradient (decoder)");
    ne += sh.encoderPositions.rows();
    nd += sh.decoderPositions.rows();
  }
  ArenaFor<T> a(params.config(), workspace);
  Arena<T>& ar = *a.arena;
  // the shapes' points, concatenated
  SetLayout dec;
  Mat<T> dpos(nd, 3), dtarget(nd, 3), epos(decoderOnly ? 0 : ne, 3), eoff(decoderOnly ? 0 : ne, 3);
  std::vector<Index> encCounts;
  for (Index s = 0, rd = 0, re = 0; s < S; ++s) {
    const ShapeSample<T>& sh = shapes[size_t(s)];
    const Index n = sh.decoderPositions.rows();
    dpos.middleRows(rd, n) = sh.decoderPositions;
    dtarget.middleRows(rd, n) = sh.decoderOffsets;
    dec.size.push_back(n);
    dec.of.insert(dec.of.end(), size_t(n), int32_t(s));
    rd += n;
    if (!decoderOnly) {
      const Index m = sh.encoderPositions.rows();
      epos.middleRows(re, m) = sh.encoderPositions;
      eoff.middleRows(re, m) = sh.encoderOffsets;
      encCounts.push_back(m);
      re += m;
    }
  }
  ChunkOptions eo = options, dopt = options;
  eo.chunk = batchChunk(ne + S, options.chunk);
  dopt.chunk = batchChunk(nd, options.chunk);
  DecoderCodes<T> codes;
  std::optional<EncoderRun<T>> run;
  if (decoderOnly) {
    codes.tables.emplace_back(S, C);
    for (Index s = 0; s < S; ++s) codes.tables[0].row(s) = (*fixedHeads)[size_t(s)];
  } else {
    run.emplace(encoderRunForward(params, epos, eoff, eo, true, ar, encCounts, false,
                                  stashedBlocks<T>(params.config(), ne + S, params.config().encoderBlocks, eo)));
    codes.tables.push_back(run->code);
    if (fixedHeads)
      for (Index s = 0; s < S; ++s) {
        const RowVec<T>& h = (*fixedHeads)[size_t(s)];
        codes.tables[0].row(s).head(h.size()) = h;
      }
  }
  codes.tokenCode = dec.of;
  std::vector<Mat<T>> dcode;
  const T loss = decoderTrain(params, codes, dpos, dtarget, grad.data(), &dcode, weight, dopt, ar, kind,
                              static_cast<Mat<T>*>(nullptr),
                              S > 1 ? &dec : nullptr);
  if (run) {
    if (fixedHeads)
      for (Index s = 0; s < S; ++s) dcode[0].row(s).head((*fixedHeads)[size_t(s)].size()).setZero();
    encoderRunBackward(params, epos, eoff, *run, dcode[0], grad.data(), eo, ar);
  }
  return loss;
}

template <class T>
T decoderLossAndGradient(const Parameters<T>& params, const DecoderCodes<T>& codes, const Mat<T>& positions,
                         const Mat<T>& targetOffsets, Parameters<T>* paramGrad, std::vector<Mat<T>>* codeGrad, T weight,
                         const ChunkOptions& options, Workspace<T>* workspace, DecoderLoss loss,
                         Mat<T>* outputGrad) {
  if (paramGrad && paramGrad->values.size() != params.values.size())
    throw ShapeError("decoderLossAndGradient: gradient buffer size mismatch");
  ArenaFor<T> a(params.config(), workspace);
  return decoderTrain(params, codes, positions, targetOffsets, paramGrad ? paramGrad->data() : nullptr, codeGrad,
                      weight, options, *a.arena, loss, outputGrad);
}

// ------------------------------------------------------------------ passes
template <class T>
struct EncoderPass<T>::Impl {
  ModelConfig config;
  Index parameters = 0;
  ChunkOptions options;
  Mat<T> positions, offsets;
  EncoderRun<T> run;
  RowVec<T> code;
};
template <class T>
EncoderPass<T>::EncoderPass() = default;
template <class T>
EncoderPass<T>::EncoderPass(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
template <class T>
EncoderPass<T>::~EncoderPass() = default;
template <class T>
EncoderPass<T>::EncoderPass(EncoderPass&&) noexcept = default;
template <class T>
EncoderPass<T>& EncoderPass<T>::operator=(EncoderPass&&) noexcept = default;
template <class T>
const RowVec<T>& EncoderPass<T>::code() const {
  if (!impl_) throw ShapeError("encoder pass: empty (not the result of encoderForward)");
  return impl_->code;
}

template <class T>
struct DecoderPass<T>::Impl {
  ModelConfig config;
  Index parameters = 0;
  ChunkOptions options;
  DecoderCodes<T> codes;
  Mat<T> positions;
  DecoderRun<T> run;
  Mat<T> normalised, offsets;
};
template <class T>
DecoderPass<T>::DecoderPass() = default;
template <class T>
DecoderPass<T>::DecoderPass(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
template <class T>
DecoderPass<T>::~DecoderPass() = default;
template <class T>
DecoderPass<T>::DecoderPass(DecoderPass&&) noexcept = default;
template <class T>
DecoderPass<T>& DecoderPass<T>::operator=(DecoderPass&&) noexcept = default;
template <class T>
const Mat<T>& DecoderPass<T>::offsets() const {
  if (!impl_) throw ShapeError("decoder pass: empty (not the result of decoderForward)");
  return impl_->offsets;
}
template <class T>
const Mat<T>& DecoderPass<T>::normalisedOffsets() const {
  if (!impl_) throw ShapeError("decoder pass: empty (not the result of decoderForward)");
  return impl_->normalised;
}

namespace {
/// A pass's parameters: the same model shape as the forward's (the values cannot be checked).
template <class T, class Impl>
void checkPassModel(const Parameters<T>& params, const Impl* pass, const char* what) {
  if (!pass) throw ShapeError(std::string(what) + ": an empty pass (not the result of a forward call)");
  const ModelConfig &a = params.config(), &b = pass->config;
  if (Index(params.values.size()) != pass->parameters || a.width != b.width || a.heads != b.heads ||
      a.encoderBlocks != b.encoderBlocks || a.decoderBlocks != b.decoderBlocks || a.codeSize != b.codeSize)
    throw ShapeError(std::string(what) + ": the parameters are of another model shape than the forward pass's");
}
template <class T>
void prepareGradient(const Parameters<T>& params, Parameters<T>& grad, GradientMode mode, const char* what) {
  if (grad.values.size() != params.values.size()) throw ShapeError(std::string(what) + ": gradient buffer size mismatch");
  if (mode == GradientMode::Overwrite) std::fill(grad.values.begin(), grad.values.end(), T(0));
}
}  // namespace

template <class T>
EncoderPass<T> encoderForward(const Parameters<T>& params, const Mat<T>& positions, const Mat<T>& offsets,
                              const ChunkOptions& options, Workspace<T>* workspace) {
  ArenaFor<T> a(params.config(), workspace);
  auto impl = std::make_unique<typename EncoderPass<T>::Impl>();
  impl->run = encoderRunForward(params, positions, offsets, options, true, *a.arena, {}, true);
  impl->config = params.config();
  impl->parameters = Index(params.values.size());
  impl->options = options;
  impl->positions = positions;
  impl->offsets = offsets;
  impl->code = impl->run.code.row(0);
  return EncoderPass<T>(std::move(impl));
}

template <class T>
void encoderBackward(const Parameters<T>& params, const EncoderPass<T>& pass, const std::type_identity_t<RowVec<T>>& dCode,
                     Parameters<T>& grad, GradientMode mode, Workspace<T>* workspace) {
  checkPassModel(params, pass.implOrNull(), "encoderBackward");
  if (dCode.size() != params.config().codeSize)
    throw ShapeError("encoderBackward: the code gradient has " + std::to_string(dCode.size()) + " entries, the code " +
                     std::to_string(params.config().codeSize));
  prepareGradient(params, grad, mode, "encoderBackward");
  const auto& p = pass.impl();
  ArenaFor<T> a(params.config(), workspace);
  encoderRunBackward(params, p.positions, p.offsets, p.run, Mat<T>(dCode), grad.data(), p.options, *a.arena);
}

template <class T>
DecoderPass<T> decoderForward(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
                              const ChunkOptions& options, Workspace<T>* workspace) {
  checkDecodeInput(params, codes, positions);
  if (positions.rows() < 1) throw ShapeError("decoderForward: the point set is empty");
  ArenaFor<T> a(params.config(), workspace);
  Arena<T>& ar = *a.arena;
  const ParameterLayout& L = *params.layout;
  auto impl = std::make_unique<typename DecoderPass<T>::Impl>();
  impl->config = params.config();
  impl->parameters = Index(params.values.size());
  impl->options = options;
  impl->codes = codes;
  impl->positions = positions;
  const Index N = positions.rows();
  const TilePlan plan(N, options.chunk);
  impl->run = decoderRun<T>(params, impl->codes, impl->positions, plan, Segments{}, ar, true);
  impl->normalised.resize(N, 3);
  impl->offsets.resize(N, 3);
  const T scale = T(L.config().offsetScale);
  Mat<T> unused;
  decoderHeadPass(params, impl->run, plan, false, false, static_cast<T*>(nullptr), unused, ar,
                  [&](Index, Index b, Index e, const auto& head, auto&) {
                    impl->normalised.middleRows(b, e - b) = head;
                    impl->offsets.middleRows(b, e - b) = head * scale;  // as decode's
                  });
  return DecoderPass<T>(std::move(impl));
}

template <class T>
void decoderBackward(const Parameters<T>& params, const DecoderPass<T>& pass,
                     const std::type_identity_t<Mat<T>>& dNormalised,
                     const DecoderGradients<T>& out, Workspace<T>* workspace) {
  checkPassModel(params, pass.implOrNull(), "decoderBackward");
  const auto& p = pass.impl();
  const Index N = p.positions.rows();
  if (dNormalised.rows() != N || dNormalised.cols() != 3)
    throw ShapeError("decoderBackward: the gradient must be " + std::to_string(N) + " x 3 (got " +
                     std::to_string(dNormalised.rows()) + " x " + std::to_string(dNormalised.cols()) + ")");
  if (out.params) prepareGradient(params, *out.params, out.mode, "decoderBackward");
  if (out.codes && out.mode == GradientMode::Overwrite) out.codes->clear();
  if (!out.params && !out.codes) return;
  ArenaFor<T> a(params.config(), workspace);
  Arena<T>& ar = *a.arena;
  const TilePlan plan(N, p.options.chunk);
  const bool wantParams = out.params != nullptr;
  T* paramGrad = wantParams ? out.params->data() : ar.zeros("scratch.grad", size_t(params.layout->size()));
  Mat<T>& dX = ar.mat("dX", N, params.config().width);
  decoderHeadPass(params, p.run, plan, true, wantParams, paramGrad, dX, ar,
                  [&](Index, Index b, Index e, const auto&, auto& r) { r = dNormalised.middleRows(b, e - b); });
  decoderBlocksBackward<T>(params, p.codes, p.positions, p.run, plan, Segments{}, dX, paramGrad, out.codes, wantParams,
                           ar);
}

template <class T>
DecoderLossValue<T> decoderLoss(const DecoderPass<T>& pass, const std::type_identity_t<Mat<T>>& targetOffsets,
                                DecoderLoss kind, std::type_identity_t<T> weight) {
  const Mat<T>& raw = pass.normalisedOffsets();  // (throws for an empty pass)
  const auto& p = pass.impl();
  checkDecoderTarget<T>(p.positions, targetOffsets);
  const Index N = raw.rows();
  const TilePlan plan(N, p.options.chunk);
  const Segments one;
  std::vector<double> slabLoss(size_t(plan.slabs), 0.0);
  const LossSeed<T> seed{targetOffsets, one, nullptr, N, weight, T(1) / T(p.config.offsetScale), kind, true,
                         slabLoss};
  DecoderLossValue<T> v;
  v.gradient.resize(N, 3);
  // the fused calls' tiles and slabs, in order (the loss sums are per slab)
  for (Index slab = 0; slab < plan.slabs; ++slab)
    for (Index t = plan.slabFirst(slab); t < plan.slabLast(slab); ++t) {
      const Index b = plan.begin(t), e = plan.end(t);
      auto r = v.gradient.middleRows(b, e - b);
      seed(slab, b, e, raw.middleRows(b, e - b), r);
    }
  v.loss = T(seed.total(plan.slabs));
  return v;
}

namespace {
template <class T>
void checkExpressionInput(const Parameters<T>& params, const Mat<T>& e, const char* what) {
  const ModelConfig& c = params.config();
  if (!c.disentangled()) throw ShapeError(std::string(what) + ": the model is not disentangled (no expression MLP)");
  if (e.cols() != c.expressionInputs)
    throw ShapeError(std::string(what) + ": " + std::to_string(e.cols()) + " blend weights per row, the model takes " +
                     std::to_string(c.expressionInputs));
  if (!e.allFinite()) throw ValueError(std::string(what) + ": blend weights hold NaN or Inf");
}
}  // namespace

template <class T>
Mat<T> expressionCodes(const Parameters<T>& params, const Mat<T>& e) {
  checkExpressionInput(params, e, "expression codes");
  const ParameterLayout& L = *params.layout;
  const Index K = e.rows();
  std::array<Mat<T>, 3> a, h;
  for (int i = 0; i < 3; ++i) {
    a[size_t(i)].resize(K, L.config().width);
    h[size_t(i)].resize(K, L.config().width);
  }
  Mat<T> out(K, L.config().expressionCodeSize());
  mlp4Forward(params.data(), L.decExpression, e, K, a, h, out);
  return out;
}

template <class T>
void expressionCodesBackward(const Parameters<T>& params, const Mat<T>& e, const Mat<T>& dCodes, Parameters<T>& grad,
                             T weight) {
  checkExpressionInput(params, e, "expression codes backward");
  const ParameterLayout& L = *params.layout;
  if (grad.values.size() != params.values.size()) throw ShapeError("expression codes backward: gradient size mismatch");
  if (dCodes.rows() != e.rows() || dCodes.cols() != L.config().expressionCodeSize())
    throw ShapeError("expression codes backward: one gradient row of the expression code size per input row");
  const Index K = e.rows(), w = L.config().width;
  std::array<Mat<T>, 3> a, h;
  for (int i = 0; i < 3; ++i) {
    a[size_t(i)].resize(K, w);
    h[size_t(i)].resize(K, w);
  }
  Mat<T> out(K, L.config().expressionCodeSize()), scratch(K, w);
  mlp4Forward(params.data(), L.decExpression, e, K, a, h, out);
  const Mat<T> d = weight * dCodes;
  mlp4Backward(params.data(), L.decExpression, e, K, a, h, d, GradView<T>{grad.data(), 0}, scratch, nullptr);
}

template <class T>
RowVec<T> disentangledCode(const Parameters<T>& params, const RowVec<T>& identity, const RowVec<T>& e) {
  const ModelConfig& c = params.config();
  if (!c.disentangled()) throw ShapeError("disentangled code: the model is not disentangled");
  if (identity.size() != c.identityCodeSize)
    throw ShapeError("disentangled code: the identity part has " + std::to_string(identity.size()) +
                     " entries, the model's " + std::to_string(c.identityCodeSize));
  RowVec<T> code(c.codeSize);
  code.head(c.identityCodeSize) = identity;
  code.tail(c.expressionCodeSize()) = expressionCodes(params, Mat<T>(e)).row(0);
  return code;
}

template <class T>
size_t keptActivationBytes(const ModelConfig& config, Index tokens, Index blocks, const ChunkOptions& options) {
  return size_t(stashedBlocks<T>(config, tokens, blocks, options)) * size_t(tokens) *
         size_t(Block<T>::stashWidth(config)) * sizeof(T);
}

template <class T>
size_t tileBufferBytes(const ModelConfig& config, Index rows) {
  Work<T> w;
  w.ensure(std::max<Index>(rows, 1), config);
  return w.floats() * sizeof(T);
}

#define ST_INSTANTIATE(T)                                                                                            \
  template struct DecoderCodes<T>;                                                                                   \
  template class Workspace<T>;                                                                                       \
  template RowVec<T> encode<T>(const Parameters<T>&, const Mat<T>&, const Mat<T>&, const ChunkOptions&,              \
                               Workspace<T>*);                                                                       \
  template Mat<T> decode<T>(const Parameters<T>&, const DecoderCodes<T>&, PointsRef<T>, const ChunkOptions&,        \
                            Workspace<T>*);                                                                          \
  template struct DecoderContext<T>;                                                                                 \
  template DecoderContext<T> decoderContext<T>(const Parameters<T>&, const DecoderCodes<T>&, PointsRef<T>,          \
                                               const ChunkOptions&, Workspace<T>*);                                  \
  template Mat<T> decode<T>(const Parameters<T>&, const DecoderCodes<T>&, PointsRef<T>, const DecoderContext<T>&,   \
                            const ChunkOptions&, Workspace<T>*);                                                     \
  template T lossAndGradient<T>(const Parameters<T>&, const ShapeSample<T>&, Parameters<T>&, T, const ChunkOptions&, \
                                Workspace<T>*, DecoderLoss, const RowVec<T>*);                                       \
  template T batchLossAndGradient<T>(const Parameters<T>&, const std::vector<ShapeSample<T>>&, Parameters<T>&, T,   \
                                      const ChunkOptions&, Workspace<T>*, DecoderLoss, const std::vector<RowVec<T>>*); \
  template T decoderLossAndGradient<T>(const Parameters<T>&, const DecoderCodes<T>&, const Mat<T>&, const Mat<T>&,   \
                                       Parameters<T>*, std::vector<Mat<T>>*, T, const ChunkOptions&, Workspace<T>*,   \
                                       DecoderLoss, Mat<T>*);                                                        \
  template class EncoderPass<T>;                                                                                     \
  template EncoderPass<T> encoderForward<T>(const Parameters<T>&, const Mat<T>&, const Mat<T>&, const ChunkOptions&, \
                                            Workspace<T>*);                                                          \
  template void encoderBackward<T>(const Parameters<T>&, const EncoderPass<T>&, const RowVec<T>&, Parameters<T>&,    \
                                   GradientMode, Workspace<T>*);                                                     \
  template class DecoderPass<T>;                                                                                     \
  template DecoderPass<T> decoderForward<T>(const Parameters<T>&, const DecoderCodes<T>&, PointsRef<T>,              \
                                            const ChunkOptions&, Workspace<T>*);                                     \
  template void decoderBackward<T>(const Parameters<T>&, const DecoderPass<T>&, const Mat<T>&,                       \
                                   const DecoderGradients<T>&, Workspace<T>*);                                       \
  template DecoderLossValue<T> decoderLoss<T>(const DecoderPass<T>&, const Mat<T>&, DecoderLoss, T);                 \
  template size_t keptActivationBytes<T>(const ModelConfig&, Index, Index, const ChunkOptions&);                  \
  template size_t tileBufferBytes<T>(const ModelConfig&, Index);                                                     \
  template Mat<T> expressionCodes<T>(const Parameters<T>&, const Mat<T>&);                                          \
  template void expressionCodesBackward<T>(const Parameters<T>&, const Mat<T>&, const Mat<T>&, Parameters<T>&, T);  \
  template RowVec<T> disentangledCode<T>(const Parameters<T>&, const RowVec<T>&, const RowVec<T>&);
}  // namespace st
