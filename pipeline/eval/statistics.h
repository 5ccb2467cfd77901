// Summary statistics of error lists, one definition for every report.
#pragma once
#include <algorithm>
#include <cstddef>
#include <vector>

#include "model/errors.h"

namespace st::pipeline {

/// The q-quantile (q in [0, 1]) of `values` by the nearest rank: the value at
/// index round(q (n - 1)) of the sorted list (q = 0.5 of an even-sized list is
/// its upper middle). Reorders `values` (nth_element, O(n)). ValueError when empty.
inline double quantile(std::vector<float>& values, double q) {
  if (values.empty()) throw ValueError("quantile of an empty list");
  const double clamped = std::clamp(q, 0.0, 1.0);
  const size_t k = std::min(values.size() - 1, size_t(clamped * double(values.size() - 1) + 0.5));
  std::nth_element(values.begin(), values.begin() + long(k), values.end());
  return double(values[k]);
}

}  // namespace st::pipeline
