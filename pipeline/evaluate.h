// `evaluate`: a model's reconstruction error on the scans of a manifest.
// Every scan (in the model's canonical topology) is encoded with the model's
// encoder set and decoded at every canonical vertex; the error of a vertex is
// the Euclidean distance to the scan's vertex, in mm. Statistics run over all
// vertices of all selected scans; the JSON holds them and a row per scan.
#pragma once
#include <string>

namespace st::pipeline {

struct EvaluateOptions {
  std::string model, manifest, split = "all", json;
  long chunk = 256;
};

struct EvaluateResult {
  size_t scans = 0, vertices = 0;
  double meanMm = 0, medianMm = 0, stdMm = 0, p95Mm = 0, maxMm = 0;
};

EvaluateResult runEvaluate(const EvaluateOptions& options);

}  // namespace st::pipeline
