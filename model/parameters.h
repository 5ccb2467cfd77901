// The parameter layout: every tensor of MODEL-SPEC.md, by name and shape, at
// a fixed offset in one flat buffer. Weights, gradients and both Adam moments
// share this layout, so optimisers and gradient checks walk one vector and the
// weight file walks the named slices.
//
// Tensor order is fixed (the order MODEL-SPEC.md lists them) and each XCiT
// block's tensors are contiguous, so one block's gradient is one sub-range.
// The decoder's shared style MLP (Linear(C->w) ReLU, 3 x (Linear(w->w) ReLU))
// is stored as `decoder.style.0` to `decoder.style.3`, like MLP4's `.0` to `.3`.
// The disentangled variant's expression MLP is an MLP4 (E -> C - C_id):
// `decoder.expression.0` to `.3`, the last tensors of the layout.
#pragma once
#include <array>
#include <memory>
#include <string>
#include <unordered_map>
#include <vector>

#include "model/config.h"
#include "model/tensor.h"

namespace st {

struct LinearSlot {
  Index weight = 0, bias = 0;  ///< offsets of W [out, in] and b [out]
  int in = 0, out = 0;
};
struct NormSlot {
  Index weight = 0, bias = 0;  ///< offsets of gamma [dim] and beta [dim]
  int dim = 0;
};
using Mlp4Slot = std::array<LinearSlot, 4>;

/// One XCiT block (decoder blocks also own the per-block style layer).
struct BlockSlot {
  NormSlot norm1, norm2, norm3;
  LinearSlot qkv, proj, lpi0, lpi1, mlp0, mlp1;
  LinearSlot style;  ///< decoder blocks only (hasStyle)
  bool hasStyle = false;
  Index temperature = 0, gamma1 = 0, gamma2 = 0, gamma3 = 0;
  Index begin = 0, end = 0;  ///< the block's contiguous range in the flat buffer
};

struct TensorSlot {
  std::string name;
  Index offset = 0;
  std::vector<int> shape;  ///< [n] or [rows, cols]
  Index size() const {
    Index s = 1;
    for (int d : shape) s *= d;
    return s;
  }
  /// Weight decay applies to matrices only (not biases, norms, scales, tokens).
  bool decays() const { return shape.size() == 2; }
};

class ParameterLayout {
 public:
  explicit ParameterLayout(const ModelConfig& config);

  const ModelConfig& config() const { return config_; }
  const std::vector<TensorSlot>& tensors() const { return tensors_; }
  Index size() const { return size_; }
  /// nullptr when the name is not a parameter of this layout.
  const TensorSlot* find(const std::string& name) const;

  Mlp4Slot encPosition, encOffset;
  LinearSlot encMerge;
  Index encQuery = 0;
  std::vector<BlockSlot> encBlocks;
  NormSlot encNorm;
  LinearSlot encCode;

  Mlp4Slot decPosition;
  std::array<LinearSlot, 4> decStyle;
  std::vector<BlockSlot> decBlocks;
  NormSlot decNorm;
  Mlp4Slot decOffset;
  /// Disentangled models only (after everything else): MLP4(E -> C - C_id) from blend weights.
  Mlp4Slot decExpression;

 private:
  Index add(const std::string& name, std::vector<int> shape);
  LinearSlot addLinear(const std::string& prefix, int in, int out);
  NormSlot addNorm(const std::string& prefix, int dim);
  Mlp4Slot addMlp4(const std::string& prefix, int in, int out);
  BlockSlot addBlock(const std::string& prefix, bool withStyle);

  ModelConfig config_;
  std::vector<TensorSlot> tensors_;
  std::unordered_map<std::string, size_t> byName_;
  Index size_ = 0;
};

/// Weights (or gradients) of a model: a layout and one flat buffer.
template <class T>
struct Parameters {
  std::shared_ptr<const ParameterLayout> layout;
  std::vector<T> values;

  Parameters() = default;
  explicit Parameters(std::shared_ptr<const ParameterLayout> l)
      : layout(std::move(l)), values(static_cast<size_t>(layout->size()), T(0)) {}

  const ModelConfig& config() const { return layout->config(); }
  const T* data() const { return values.data(); }
  T* data() { return values.data(); }

  template <class U>
  Parameters<U> cast() const {
    Parameters<U> out;
    out.layout = layout;
    out.values.assign(values.begin(), values.end());
    return out;
  }
};

// Views on a flat buffer (no copies).
template <class T>
CMatMap<T> weightOf(const T* base, const LinearSlot& s) {
  return CMatMap<T>(base + s.weight, s.out, s.in);
}
template <class T>
CVecMap<T> biasOf(const T* base, const LinearSlot& s) {
  return CVecMap<T>(base + s.bias, s.out);
}
template <class T>
MatMap<T> weightOf(T* base, const LinearSlot& s) {
  return MatMap<T>(base + s.weight, s.out, s.in);
}
template <class T>
VecMap<T> biasOf(T* base, const LinearSlot& s) {
  return VecMap<T>(base + s.bias, s.out);
}
template <class T>
CVecMap<T> vecOf(const T* base, Index offset, Index n) {
  return CVecMap<T>(base + offset, n);
}
template <class T>
VecMap<T> vecOf(T* base, Index offset, Index n) {
  return VecMap<T>(base + offset, n);
}

}  // namespace st
