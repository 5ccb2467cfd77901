// `evaluate`: a model's reconstruction error on the scans of a manifest.
// Every scan (in the model's canonical topology) is encoded with the model's
// encoder set and decoded at every canonical vertex; the error of a vertex is
// the Euclidean distance to the scan's vertex, in mm. Statistics run over all
// vertices of all selected scans; the JSON holds them and a row per scan.
// The encoder input can be partial (--mask: then the error is also split into
// the visible and the hidden vertices), sparse (--landmarks, --markers) or a
// subset (--points); codes can be refined by fitting (--fit) and decoding can
// use the paper's fixed-size groups (--context-size). The baselines (PCA, the
// implicit MLP) are fitted on the vertices, or with --encoder-set at a
// transformer's encoder samples: the same input as that transformer.
#pragma once
#include <string>

#include "pipeline/report.h"

namespace st::pipeline {

struct EvaluateOptions {
  std::string model, manifest, split = "all", json;
  Report report;   ///< progress
  Report summary;  ///< the results, one line each (the command line prints them on stdout)
  long chunk = 256;
  long limit = 0;  ///< at most this many scans, evenly spread (0: all)
  // What the encoder sees (as for encode; applications.h's EncoderSelection)
  std::string mask, landmarks;
  long markers = 0, markerSeed = 0, points = 0, pointsSeed = 0;
  long fitIterations = 0;  ///< > 0: refine each code by fit (global) for this many iterations
  long contextSize = 0;    ///< > 0: decode in random groups of this size (the paper's chunked decoding)
  /// Disentangled models on a synth manifest: the expression swap check instead (below).
  /// Writes PREFIX.mean.ply / .png (the per-vertex error averaged over the scans) and
  /// PREFIX.worst.ply / .png (the scan with the largest mean error) on the model's canonical.
  std::string errorMap;
  /// > 0: the spatial context experiment (paper Fig. 10): `probes` vertices per
  /// scan, each decoded with only the canonical points within this radius
  /// (model units) as the decoder's context; the error is over the probes.
  double contextRadius = 0;
  long probes = 200;
  /// Canonical perturbation (paper Fig. 16): "scale=S" (about position_center),
  /// "rotate=DEG" (about the vertical axis through it), "noise=A" (a smooth
  /// non-rigid field of amplitude A, model units); the encoder and decoder get
  /// the perturbed canonical positions, the targets stay the scans.
  std::string perturb;
  /// Topology transfer: the scans resampled to another topology before encoding,
  /// "subdivide" (every triangle split in four at its edge midpoints) or
  /// "poisson=N" (N Poisson-disk samples of the canonical surface); the encoder
  /// sees all the new points, the decoder decodes them, the error is at them.
  std::string resample;
  /// Baselines only: a transformer model file whose encoder set (its fixed
  /// surface samples, within --mask) the baseline is fitted on instead of the
  /// vertices, so that both see the same input.
  std::string encoderSet;
  double maxError = -1;  ///< top of the colour scale, mm (default: the p95 of the mean map)
  bool swapExpressions = false;
  /// --swap-expressions: A's identity is the mean of the encoder's identity parts
  /// over every scan of A's subject in the split, as training pools a subject's scans.
  bool poolIdentity = false;
  /// --swap-expressions --fit N: after the global identity fit, N iterations of per-vertex identity codes
  /// (A's expression held); the swap then gives every vertex's code B's expression part
  bool fitPerVertex = false;
  double localPrior = 0;  ///< --fit-per-vertex: FitOptions::localPrior
  /// --swap-expressions --fit N: A's identity fitted jointly to every scan of A's subject in the split, each at its
  /// own blend weights (fitCodesJointly), instead of to A alone
  bool fitSubject = false;
  double staticThreshold = 0;  ///< --swap-expressions' held scores (<= 0: the model's default)
  std::string faceModel;  ///< the generator (default: the bundled ICT-FaceKit model)
};

struct EvaluateResult {
  size_t scans = 0, vertices = 0;
  double meanMm = 0, medianMm = 0, stdMm = 0, p95Mm = 0, maxMm = 0;
  double visibleMeanMm = -1, hiddenMeanMm = -1;  ///< with a mask: over the masked-in / -out vertices
  double encoderPoints = 0;                       ///< mean tokens per encode
  double fitSecondsPerScan = 0;
};

EvaluateResult runEvaluate(const EvaluateOptions& options);

/// The disentanglement check on data whose true coefficients are known (synth
/// ict): for every selected scan A and the one half-way round the list from it,
/// B (in synth's order, another subject), decode
/// [A's encoded identity ; decoder.expression(B's blend weights)] and compare it
/// with the generator's mesh for (A's identity coefficients, B's blend weights).
/// Also: how far the swap moves the vertices that no blendshape of the face
/// model moves (should be ~0), against decoding A with its own blend weights.
struct SwapResult {
  size_t pairs = 0;
  double meanMm = 0, medianMm = 0, p95Mm = 0;
  double staticMoveMm = 0;  ///< mean |swap - own| over the vertices no blendshape moves
  double staticShiftMm = 0; ///< mean over pairs of |mean of (swap - own)| there: the part that is a translation
  size_t staticVertices = 0;
  double ownMeanMm = 0;           ///< mean error of A decoded with its own blend weights against its scan
  /// Transfer onto A's scan: A + (swap - own), i.e. only the decoded change of expression, against the
  /// generator's (identity A, expression B)
  double transferMeanMm = 0, transferMedianMm = 0, transferP95Mm = 0;
  /// The same transfer when A's blend weights are not known: A's own decode takes the encoder's expression part
  double transferEncodedMeanMm = 0;
  double pooledScans = 1;  ///< the mean number of scans A's identity is pooled over (1 without --pool-identity)
  double changeMeanMm = 0;  ///< mean |generator (identity A, expression B) - A's scan|: how far the swap must move
  double fitSecondsPerScan = 0;   ///< with --fit
  /// With the model's expression support (decode --hold-static at the default threshold): the swap as
  /// own + w (swap - own), its static vertices' movement and the transfer onto A's scan, A + w (swap - own)
  bool held = false;
  double heldMeanMm = 0, heldMedianMm = 0, heldP95Mm = 0, heldStaticMoveMm = 0, heldTransferMeanMm = 0;
};
SwapResult runExpressionSwap(const EvaluateOptions& options);

}  // namespace st::pipeline
