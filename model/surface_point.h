// A point of a mesh's surface: the corners of its triangle and their barycentric weights.
#pragma once
#include "model/tensor.h"

namespace st {

/// A vertex is itself three times, weights 1, 0, 0.
struct SurfacePoint {
  Index corner[3];
  float weight[3];
  static SurfacePoint atVertex(Index v) { return {{v, v, v}, {1.0f, 0.0f, 0.0f}}; }
};

}  // namespace st
