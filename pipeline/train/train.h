// `train`: the dataset store -> a trained model, through the step graph of
// pipeline/train/step_graph.h:
//
//   plans (which scans, which rows; a pure function of seed and step)
//     ─► limiter (items in flight from --memory-limit) ─► batch assembly (pread
//     from the store: encoder targets at the fixed samples, a decoder window
//     per scan) ─► trainer (chunked forward/backward of every scan, AdamW,
//     validation) ─► progress, --log-json and checkpoint sinks.
//
// The encoder set: `--encoder-samples` Poisson-disk samples on the canonical
// surface (geometry/surface_samples.h), stored in the model; a scan's targets
// there are barycentric interpolations of its offsets. Scans of another
// topology (mapped onto the canonical by prepare) use a fixed random subset of
// their own vertices. The decoder set: per step and per scan, a window of
// `--decoder-points` consecutive rows of the store's random vertex order;
// within a cycle of ceil(V / points) visits the windows tile every row, and
// each cycle starts at a new random phase. Every scan is visited once per
// epoch, in a fresh random order per epoch.
//
// Because every batch is a function of (seed, step), a resumed run continues
// exactly: checkpoints hold the weights, the AdamW moments and the step.
// The learning rate: linear warm-up, then halving every --lr-half-life steps
// (independent of --steps, so 30 steps + resume to 60 equals 60 steps).
#pragma once
#include <atomic>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "model/network.h"
#include "pipeline/apps/model_input.h"
#include "pipeline/report.h"

namespace st::pipeline {

/// One assembled batch as a test sees it (TrainOptions::inspectBatch).
struct BatchView {
  long step = 0;
  const std::vector<size_t>& scans;            ///< the store's scan of each shape
  const std::vector<size_t>& groups;           ///< disentangled: shapes per subject group; else empty
  const std::vector<ShapeSample<float>>& shapes;
  const Mat<float>& blendweights;              ///< disentangled: the blend weights each shape is trained with
  const std::vector<long>& blendPartner;       ///< --augment-blend: the partner scan of each shape (-1: not blended)
  const std::vector<double>& blendAngle;       ///< ... and its angle t
  /// --vary-sampling: the area-uniform decoder points of each shape (corners in store rows; empty:
  /// a vertex window)
  const std::vector<std::vector<SurfacePoint>>& decoderSurface;
};

/// One step's report, as train prints it (TrainOptions::onStep).
struct TrainProgress {
  long step = 0, steps = 0;  ///< steps completed (1-based) and the run's step limit
  double loss = 0, lr = 0;
  double valMm = -1;         ///< this step's validation error in mm; -1 when it did not validate
  double elapsed = 0, stepsPerSecond = 0;
};

struct TrainOptions {
  std::string data, out, config, checkpointDir, logJson;
  /// The canonical topology with UVs: the model carries them (export-offsets then needs no --uv-mesh).
  std::string uvMesh;
  /// Start from this model's weights (fine-tuning) instead of a fresh model; a fresh
  /// optimizer and step 0. A checkpoint found by --resume takes precedence.
  std::string init;
  long steps = 2000;
  double timeLimit = 0;  ///< seconds; 0: none
  uint64_t seed = 0;
  bool resume = false;
  long batch = 8;                ///< scans per step
  long encoderSamples = 20000;   ///< the fixed dart-thrown encoder set
  long decoderPoints = 20000;    ///< decoder points per scan per step (all when fewer)
  double learningRate = 3e-4;
  long warmup = 100;
  double lrHalfLife = 3000;      ///< steps
  double weightDecay = 0;
  /// The training loss on normalised offsets: false, the mean squared difference
  /// per coordinate; true, the mean per-point distance (what `evaluate` reports).
  bool distanceLoss = false;
  /// Steps between validations; 0: automatic, every 100 steps or, where one validation's
  /// arithmetic (its scans' encodes and full decodes) is more than a tenth of that of the
  /// steps between, as many hundreds of steps as bring it to a tenth. Counted from the
  /// model's FLOPs, not timed, so the schedule (and --patience) is the same on any machine.
  long valEvery = 0;
  long valScans = 32;            ///< validation scans used during training (0: all)
  long checkpointEvery = 100;
  long keep = 3;                 ///< checkpoints kept
  long patience = 0;             ///< stop after this many validations without improvement (0: never)
  double memoryLimitMiB = 0;     ///< 0: no limit (2 batches in flight)
  /// The encoder targets of the canonical topology's scans (barycentric at the encoder samples,
  /// computed from most of a scan's rows) are kept once computed, up to this many MiB in all
  /// and never beyond what memoryLimitMiB leaves beside two batches; -1: automatic (up to 1 GiB,
  /// and a quarter of memoryLimitMiB when that is set); 0: recomputed on every visit. The
  /// weights do not depend on it.
  double targetCacheMiB = -1;
  long chunk = 256;
  /// The step's fixed reduction units: its scans (subjects when disentangled) are split into this
  /// many consecutive groups, each group's gradient is computed on its own and the groups' gradients
  /// are summed in group order, so that the weights do not depend on how the groups are spread over
  /// threads or MPI ranks (docs/CLUSTER.md). 0: automatic, from the step's shape alone: for plain
  /// and linear-basis training 4 to 8 groups of a step of at least 4 scans (about one per 1,536
  /// tokens), else one batched engine call; 8 groups for the others; under mpirun, 8 groups always.
  long gradientGroups = 0;
  bool disentangle = false;
  /// Per scan and step, the encoder gets the fixed samples or a random vertex window (half and
  /// half), the decoder a vertex window or area-uniform surface points: robustness to densities.
  bool varySampling = false;
  /// A learned code per training scan (per subject with --disentangle: its identity part),
  /// as in an auto-decoder: the decoder is trained on the table's codes, the encoder to
  /// estimate them; validation and every command use the encoder. Checkpoints hold the table.
  bool codeTable = false;
  /// The probability that a training scan of a step is replaced by a blend of it with another
  /// training scan of its topology: mean + cos t (a - mean) + sin t (b - mean), t ~ U(0, pi/2), per
  /// row (the variance-preserving blend: Gaussian shapes stay Gaussian); 0: off.
  /// With --disentangle the two scans of a subject group are blended with two scans of one other
  /// subject at one t, so that they still share an identity, and their blend weights are blended
  /// the same way (mean + cos t (e_a - mean) + sin t (e_b - mean)).
  double augmentBlend = 0;
  /// --disentangle: the weight of the expression-delta term (engine: disentangledLossAndGradient):
  /// the two scans of a subject group are decoded at the same points, and the decoded change
  /// between them is trained towards the change between their targets; 0: off.
  double expressionDelta = 0;
  double codeLr = 3e-2;          ///< the table's Adam rate (same warm-up and decay as --lr)
  /// A fresh model of format 2 (MODEL-SPEC "Linear basis"): the code's first `linear` entries
  /// are the coefficients of the principal modes of the training scans (baseline pca's, with
  /// `linearSimilarity` its --similarity), fitted to each scan's offsets; the network learns
  /// the residual, from a decoder head that starts at zero (step 0 decodes the linear model
  /// exactly). 0: a format-1 model. The basis of an --init model or a checkpoint is kept.
  long linear = 0;
  bool linearSimilarity = false;
  long linearRegions = 1;          ///< baseline pca --regions: a local basis
  double linearSoftness = 0.2;     ///< baseline pca --region-softness
  bool linearMirror = false;       ///< baseline pca --mirror: the scans' mirror images join them
  long linearRegionSeed = -1;      ///< the regions' k-means seed (baseline pca --seed); -1: --seed
  /// No recipe flags were given: choose them from the store (chooseRecipe) and say so.
  bool autoRecipe = false;
  /// Why the recipe is what it is (chooseRecipe's lines), recorded in the model with the options.
  std::vector<std::string> recipeNotes;
  bool quiet = false;            ///< no progress lines (tests)
  Report report;                 ///< progress, the recipe and the summary (rank 0 only under MPI)
  std::atomic<bool>* stop = nullptr;  ///< set (e.g. by SIGINT) to stop after the step in progress
  /// Called after every step from the step graph's serial reporting node (one call at a
  /// time, in step order; not from the calling thread). It must not throw.
  std::function<void(const TrainProgress&)> onStep;
  /// Tests: called with every assembled batch, from the batch-assembly node (possibly from
  /// several threads at once: the callee synchronises).
  std::function<void(const BatchView&)> inspectBatch;
};

struct TrainResult {
  long steps = 0;              ///< steps completed in total (including before a resume)
  double finalLoss = 0;
  double finalValMm = -1;      ///< -1 when nothing was validated
  double dataWaitFraction = 0;
  size_t maxInFlight = 0;
  uint64_t storeBytesRead = 0; ///< offset bytes read from the store (this rank's)
  uint64_t targetCacheBytes = 0;  ///< encoder targets kept in memory at the end
  bool interrupted = false;    ///< stopped by options.stop: no --out written
  bool earlyStopped = false;
  long valEvery = 0;            ///< the steps between validations used
  double validationSeconds = 0; ///< time spent validating (this rank's)
};

TrainResult runTrain(const TrainOptions& options);

/// The recipe `train` uses when it is given none (TrainOptions::autoRecipe), from the
/// store: one topology gets a linear basis of code-size modes (format 2) and no network
/// steps (on the project's benchmarks the network's corrective over the basis only
/// overfits: docs/RESULTS.md); the basis is split into regions when the training scans
/// are too few to fill the code (ceil(C / (scans - 1)) regions), and it takes the
/// similarity directions when a held-out check over the training subjects (half
/// against half, both ways) says they generalise better. Several topologies train the
/// network alone with the README's recipe. Returns the options and, in `why`, one line
/// per choice, which it also says (given.report, unless quiet) as it makes them. Before each
/// basis of its checks it shows what it checks, and a set given.stop ends it there with
/// RecipeInterrupted (runTrain: an interrupted result, nothing written). The trainer throws it
/// too when a stop comes while it builds a linear basis (train --linear, the recipe's basis).
struct RecipeInterrupted {
  const char* during = "choosing the recipe";  ///< what was stopped, for runTrain's line
};
TrainOptions chooseRecipe(const TrainOptions& given, std::vector<std::string>& why);

/// The first row and the row count of scan `scan`'s decoder window on its
/// `visit`-th visit (rows wrap around modulo V). Exposed for the coverage test.
struct RowWindow {
  long begin = 0, count = 0;
};
RowWindow decoderWindow(uint64_t seed, size_t scan, long visit, long rows, long points);

}  // namespace st::pipeline
