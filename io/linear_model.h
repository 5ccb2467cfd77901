// A linear (blendshape) shape model in one safetensors file, as vendored in
// data/ict-face/ict-face-model.safetensors by scripts/vendor_ict_data.py:
//   neutral     F32 [V, 3]      the neutral mesh (model units)
//   faces       I32 [F, 3]      its triangles
//   identity    F16|F32 [K, V, 3]  identity modes, offsets from the neutral
//   expression  F16|F32 [J, V, 3]  expression blendshapes, offsets from the neutral
//   __metadata__: "units", "identity_names", "expression_names" (JSON arrays)
// A mesh is neutral + sum_k a_k identity_k + sum_j b_j expression_j.
#pragma once
#include <string>
#include <vector>

#include "io/mesh.h"

namespace st::io {

struct LinearShapeModel {
  Mat<float> neutral;     ///< V x 3
  Faces faces;            ///< F x 3
  Mat<float> identity;    ///< K x 3V (row k: mode k, vertex-major x y z)
  Mat<float> expression;  ///< J x 3V
  std::vector<std::string> identityNames, expressionNames;
  std::string units = "mm";

  /// neutral + a^T identity + b^T expression, as V x 3. a: K (or fewer: the first modes), b: J.
  Mat<float> evaluate(const std::vector<double>& a, const std::vector<double>& b) const;
};

LinearShapeModel readLinearShapeModel(const std::string& path);

/// IEEE half -> float.
float halfToFloat(uint16_t h);

}  // namespace st::io
