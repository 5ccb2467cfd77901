// The implicit per-point MLP baseline: a DeepSDF-style auto-decoder (Park et al.
// 2019) for offsets instead of signed distances. No attention, no encoder: each
// point is decoded on its own from its canonical position and the shape code,
//
//   offset(p, z) = offset_scale * f([ (p - position_center) / position_scale ; z ])
//
// f: `layers` Linear layers (default 8, width 256, ReLU after all but the last,
// which is Linear(width -> 3)); layer `skip` (default 4) takes the previous
// layer's output concatenated with the input again ([h ; x0]), so the layer
// before it is narrower by 3 + C (DeepSDF's latent skip). Codes are free
// per-scan parameters during training and fitted by gradient descent for new
// scans (pipeline/baselines/baselines.h); the loss is the transformer's training loss, the
// mean over points and coordinates of the squared normalised offset error.
//
// Parameters live in one flat buffer, layer by layer, each weight [out, in]
// (row-major, PyTorch's convention) followed by its bias [out]. Evaluation is
// tiled over points (kImplicitTile rows); tiles are grouped into a fixed number
// of groups whose gradients add up in order, so results do not depend on the
// number of threads.
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

#include "model/tensor.h"

namespace st {

struct ImplicitConfig {
  int codeSize = 64, width = 256, layers = 8, skip = 4;  ///< skip 0: no skip connection
  double positionCenter[3] = {0, 0, 0};
  double positionScale = 1, offsetScale = 1;
  std::string units = "mm";
  int inputs() const { return 3 + codeSize; }
  /// Throws ValueError naming the field when the sizes do not make a network.
  void validate() const;
};

struct ImplicitLayer {
  int in = 0, out = 0;
  size_t weight = 0, bias = 0;  ///< offsets in the flat buffer
};

/// The layers' shapes and offsets for a config (validated).
std::vector<ImplicitLayer> implicitLayers(const ImplicitConfig& c);

template <class T>
struct ImplicitNet {
  ImplicitConfig config;
  std::vector<ImplicitLayer> layers;
  std::vector<T> values;  ///< zeros after construction
  explicit ImplicitNet(const ImplicitConfig& c);
  size_t size() const { return values.size(); }
  template <class U>
  ImplicitNet<U> cast() const {
    ImplicitNet<U> r(config);
    for (size_t i = 0; i < values.size(); ++i) r.values[i] = U(values[i]);
    return r;
  }
};

/// Seeded weights: He-normal (std sqrt(2 / fan_in)) for the ReLU layers, std
/// 0.1 / sqrt(fan_in) for the last one (offsets start near zero), biases 0.
ImplicitNet<float> initializeImplicit(const ImplicitConfig& c, uint64_t seed);

/// Offsets (model units, N x 3) of canonical positions (model units, N x 3) for one code.
template <class T>
Mat<T> implicitDecode(const ImplicitNet<T>& net, const Mat<T>& positions, const RowVec<T>& code);

/// The loss of one shape: mean over points and coordinates of
/// (f(p, z) - offset / offset_scale)^2. Adds weight * its gradient to paramGrad
/// (if not null; sized like net.values) and to codeGrad (if not null; 1 x C).
template <class T>
T implicitLossAndGradient(const ImplicitNet<T>& net, const Mat<T>& positions, const Mat<T>& offsets,
                          const RowVec<T>& code, std::type_identity_t<std::vector<T>>* paramGrad,
                          std::type_identity_t<RowVec<T>>* codeGrad, std::type_identity_t<T> weight);
}  // namespace st
