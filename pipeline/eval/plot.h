// Pictures of results that people would rather look at than read, as SVG
// (any browser shows them; no image library needed).
#pragma once
#include <string>
#include <vector>

namespace st::pipeline {

/// Training loss (log scale, left axis) and validation error (right axis)
/// against the step. Written atomically.
void writeTrainingCurves(const std::string& path, const std::vector<double>& steps, const std::vector<double>& loss,
                         const std::vector<double>& valSteps, const std::vector<double>& valMm,
                         const std::string& valLabel);

}  // namespace st::pipeline
