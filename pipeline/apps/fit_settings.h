// The numeric settings of code fitting (pipeline/apps/applications.h, fitCodes): plain
// numbers, so that the command line's flag table can bind to them without the
// engine's headers.
#pragma once
#include <cstdint>

namespace st::pipeline {

struct FitSettings {
  long iterations = 300;
  double timeLimit = 0;      ///< seconds; 0: none
  double tolerance = 1e-4;   ///< stop when the loss improved by less than this fraction over 20 iterations
  double learningRate = 0.03;       ///< Adam step of the global code
  double localLearningRate = 0.1;   ///< of per-region and per-vertex codes (each sees only its points' gradient)
  /// Per-region and per-vertex stages minimise the distance plus
  /// localPrior x the mean over the K codes of |code - global code|^2: each code
  /// is pulled toward the global fit it started from (0: free). The codes then
  /// keep more of what one code decodes well (an expression change), at some cost
  /// in fit. The stages' `error` stays the distance alone.
  double localPrior = 0;
  /// The global stage fits on a fixed random subset of this many points (0 or >= N: all),
  /// which is also its decoding context: an iteration costs about points / N of a full
  /// one. The per-region and per-vertex stages, and the caller's final decode, use every
  /// point. `error` of that stage is the subset's. The default is the command line's and
  /// the Python module's: on ICT faces (11,248 vertices) within 0.2 % of the fit on all
  /// of them at 2.6 times the speed (docs/PERFORMANCE.md, "Fitting").
  long points = 4096;
  uint64_t pointsSeed = 0;

  /// ParameterError for a value out of range. The fit functions check; a caller can check
  /// before its own work (reading and encoding the targets).
  void check() const;
};

}  // namespace st::pipeline
