#include "model/implicit.h"

#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>

#include "model/errors.h"
#include "model/init.h"

namespace st {

namespace {

constexpr Index kImplicitTile = 512;  ///< points per tile
constexpr Index kImplicitGroups = 8;  ///< gradient accumulators (fixed: thread-count independent)

/// The network's input rows [p~ ; z] for positions[first, first + n).
template <class T>
Mat<T> inputRows(const ImplicitConfig& c, const Mat<T>& positions, Index first, Index n, const RowVec<T>& code) {
  Mat<T> x(n, c.inputs());
  const T inv = T(1.0 / c.positionScale);
  for (Index i = 0; i < n; ++i) {
    for (int k = 0; k < 3; ++k) x(i, k) = (positions(first + i, k) - T(c.positionCenter[k])) * inv;
    x.row(i).tail(c.codeSize) = code;
  }
  return x;
}

/// Forward over one tile; in[l] is layer l's input (kept for the backward pass).
template <class T>
void forwardTile(const ImplicitNet<T>& net, Mat<T> x0, std::vector<Mat<T>>& in, Mat<T>& out) {
  const std::vector<ImplicitLayer>& L = net.layers;
  const size_t n = L.size();
  in.resize(n);
  in[0] = std::move(x0);
  for (size_t l = 0; l < n; ++l) {
    const CMatMap<T> W(net.values.data() + L[l].weight, L[l].out, L[l].in);
    const CVecMap<T> b(net.values.data() + L[l].bias, L[l].out);
    Mat<T> y = in[l] * W.transpose();
    y.rowwise() += b;
    if (l + 1 == n) {
      out = std::move(y);
      return;
    }
    y = y.cwiseMax(T(0));
    if (int(l + 1) == net.config.skip) {
      Mat<T>& next = in[l + 1];
      next.resize(y.rows(), L[l + 1].in);
      next.leftCols(y.cols()) = y;
      next.rightCols(net.config.inputs()) = in[0];
      continue;
    }
    in[l + 1] = std::move(y);
  }
}

/// Backward over one tile from dOut (n x 3): adds to gParams (flat) and gCode.
template <class T>
void backwardTile(const ImplicitNet<T>& net, const std::vector<Mat<T>>& in, Mat<T> d, T* gParams, RowVec<T>* gCode) {
  const std::vector<ImplicitLayer>& L = net.layers;
  const int C = net.config.codeSize;
  for (size_t l = L.size(); l-- > 0;) {
    const CMatMap<T> W(net.values.data() + L[l].weight, L[l].out, L[l].in);
    if (gParams) {
      MatMap<T> dW(gParams + L[l].weight, L[l].out, L[l].in);
      VecMap<T> db(gParams + L[l].bias, L[l].out);
      dW.noalias() += d.transpose() * in[l];
      for (Index i = 0; i < d.rows(); ++i) db += d.row(i);
    }
    if (l == 0 && !gCode) return;
    Mat<T> dIn = d * W;
    if (l == 0) {
      for (Index i = 0; i < dIn.rows(); ++i) *gCode += dIn.row(i).tail(C);
      return;
    }
    if (int(l) == net.config.skip) {
      const Index h = L[l - 1].out;
      if (gCode)
        for (Index i = 0; i < dIn.rows(); ++i) *gCode += dIn.row(i).tail(C);
      Mat<T> dh = dIn.leftCols(h);
      dIn = std::move(dh);
    }
    // ReLU: the previous layer's output is in[l] (its first columns at the skip)
    const auto prev = in[l].leftCols(dIn.cols());
    d = (prev.array() > T(0)).select(dIn.array(), T(0)).matrix();
  }
}

}  // namespace

void ImplicitConfig::validate() const {
  if (codeSize < 1) throw ValueError("implicit model: code_size must be at least 1");
  if (layers < 2) throw ValueError("implicit model: layers must be at least 2");
  if (width <= inputs()) throw ValueError("implicit model: width must exceed 3 + code_size");
  if (skip != 0 && (skip < 1 || skip > layers - 2))
    throw ValueError("implicit model: skip must be 0 or between 1 and layers - 2");
  if (!(positionScale > 0) || !(offsetScale > 0) || !std::isfinite(positionScale) || !std::isfinite(offsetScale))
    throw ValueError("implicit model: position_scale and offset_scale must be positive");
  for (double x : positionCenter)
    if (!std::isfinite(x)) throw ValueError("implicit model: position_center must be finite");
}

std::vector<ImplicitLayer> implicitLayers(const ImplicitConfig& c) {
  c.validate();
  std::vector<ImplicitLayer> L(size_t(c.layers));
  size_t at = 0;
  for (int l = 0; l < c.layers; ++l) {
    ImplicitLayer& y = L[size_t(l)];
    y.in = l == 0 ? c.inputs() : c.width;
    y.out = l + 1 == c.layers ? 3 : (l + 1 == c.skip ? c.width - c.inputs() : c.width);
    y.weight = at;
    at += size_t(y.in) * size_t(y.out);
    y.bias = at;
    at += size_t(y.out);
  }
  return L;
}

template <class T>
ImplicitNet<T>::ImplicitNet(const ImplicitConfig& c) : config(c), layers(implicitLayers(c)) {
  values.assign(layers.back().bias + size_t(layers.back().out), T(0));
}

ImplicitNet<float> initializeImplicit(const ImplicitConfig& c, uint64_t seed) {
  ImplicitNet<float> net(c);
  Rng rng(seed);
  for (size_t l = 0; l < net.layers.size(); ++l) {
    const ImplicitLayer& y = net.layers[l];
    const double std = (l + 1 == net.layers.size() ? 0.1 : std::sqrt(2.0)) / std::sqrt(double(y.in));
    for (size_t i = 0; i < size_t(y.in) * size_t(y.out); ++i)
      net.values[y.weight + i] = float(rng.truncatedNormal(std));
  }
  return net;
}

template <class T>
Mat<T> implicitDecode(const ImplicitNet<T>& net, const Mat<T>& positions, const RowVec<T>& code) {
  if (positions.cols() != 3 || code.size() != net.config.codeSize)
    throw ShapeError("implicit decode: positions must be N x 3 and the code " + std::to_string(net.config.codeSize) +
                     " values");
  const Index N = positions.rows(), tiles = (N + kImplicitTile - 1) / kImplicitTile;
  Mat<T> out(N, 3);
  tbb::parallel_for(Index(0), tiles, [&](Index t) {
    const Index first = t * kImplicitTile, n = std::min(kImplicitTile, N - first);
    std::vector<Mat<T>> in;
    Mat<T> y;
    forwardTile(net, inputRows(net.config, positions, first, n, code), in, y);
    out.middleRows(first, n) = y * T(net.config.offsetScale);
  });
  return out;
}

template <class T>
T implicitLossAndGradient(const ImplicitNet<T>& net, const Mat<T>& positions, const Mat<T>& offsets,
                          const RowVec<T>& code, std::type_identity_t<std::vector<T>>* paramGrad,
                          std::type_identity_t<RowVec<T>>* codeGrad, std::type_identity_t<T> weight) {
  const ImplicitConfig& c = net.config;
  if (positions.cols() != 3 || offsets.cols() != 3 || offsets.rows() != positions.rows() || code.size() != c.codeSize)
    throw ShapeError("implicit loss: positions and offsets must both be N x 3 and the code " +
                     std::to_string(c.codeSize) + " values");
  if (paramGrad && paramGrad->size() != net.values.size()) throw ShapeError("implicit loss: gradient buffer size");
  const Index N = positions.rows();
  if (N == 0) return T(0);
  const Index tiles = (N + kImplicitTile - 1) / kImplicitTile, groups = std::min(tiles, kImplicitGroups);
  std::vector<double> loss(size_t(groups), 0.0);
  std::vector<std::vector<T>> gp(static_cast<size_t>(groups));
  std::vector<RowVec<T>> gz(size_t(groups), RowVec<T>::Zero(c.codeSize));
  const T scale = T(2) * weight / T(3 * N), invOffset = T(1.0 / c.offsetScale);
  tbb::parallel_for(Index(0), groups, [&](Index g) {
    if (paramGrad) gp[size_t(g)].assign(net.values.size(), T(0));
    std::vector<Mat<T>> in;
    Mat<T> y;
    for (Index t = g * tiles / groups; t < (g + 1) * tiles / groups; ++t) {
      const Index first = t * kImplicitTile, n = std::min(kImplicitTile, N - first);
      forwardTile(net, inputRows(c, positions, first, n, code), in, y);
      const Mat<T> r = y - offsets.middleRows(first, n) * invOffset;
      loss[size_t(g)] += double(r.squaredNorm());
      if (paramGrad || codeGrad)
        backwardTile(net, in, Mat<T>(r * scale), paramGrad ? gp[size_t(g)].data() : nullptr,
                     codeGrad ? &gz[size_t(g)] : nullptr);
    }
  });
  double total = 0;
  for (Index g = 0; g < groups; ++g) {
    total += loss[size_t(g)];
    if (paramGrad)
      for (size_t i = 0; i < paramGrad->size(); ++i) (*paramGrad)[i] += gp[size_t(g)][i];
    if (codeGrad) {
      if (codeGrad->size() != c.codeSize) *codeGrad = RowVec<T>::Zero(c.codeSize);
      *codeGrad += gz[size_t(g)];
    }
  }
  return T(total / double(3 * N));
}

template struct ImplicitNet<float>;
template struct ImplicitNet<double>;
template Mat<float> implicitDecode(const ImplicitNet<float>&, const Mat<float>&, const RowVec<float>&);
template Mat<double> implicitDecode(const ImplicitNet<double>&, const Mat<double>&, const RowVec<double>&);
template float implicitLossAndGradient(const ImplicitNet<float>&, const Mat<float>&, const Mat<float>&,
                                       const RowVec<float>&, std::vector<float>*, RowVec<float>*, float);
template double implicitLossAndGradient(const ImplicitNet<double>&, const Mat<double>&, const Mat<double>&,
                                        const RowVec<double>&, std::vector<double>*, RowVec<double>*, double);

}  // namespace st
