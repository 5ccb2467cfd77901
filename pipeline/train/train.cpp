#include "pipeline/train/train.h"

#include <sys/resource.h>
#include <unistd.h>

#include <algorithm>
#include <set>
#include <map>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <numeric>
#include <optional>
#include <sstream>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include "geometry/surface_samples.h"
#include "io/atomic_file.h"
#include "io/dataset_store.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "io/safetensors.h"
#include "model/adamw.h"
#include "model/errors.h"
#include "model/implicit.h"
#include "model/init.h"
#include "model/linear_basis.h"
#include "model/memory.h"
#include "model/network.h"
#include "pipeline/apps/applications.h"
#include "pipeline/apps/model_codes.h"
#include "pipeline/apps/model_input.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/eval/plot.h"
#include "pipeline/train/distributed.h"
#include "pipeline/train/losses.h"
#include "pipeline/train/step_graph.h"

namespace st::pipeline {

namespace fs = std::filesystem;
using Json = nlohmann::json;
using Clock = std::chrono::steady_clock;

inline constexpr const char* kCheckpointFormat = "shape-transformer-checkpoint/1";

namespace {

double seconds(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

std::string duration(double s) {
  char b[32];
  if (s < 0 || !std::isfinite(s)) return "?";
  const long t = long(s + 0.5);
  if (t >= 3600)
    std::snprintf(b, sizeof b, "%ldh%02ldm", t / 3600, (t / 60) % 60);
  else if (t >= 60)
    std::snprintf(b, sizeof b, "%ldm%02lds", t / 60, t % 60);
  else
    std::snprintf(b, sizeof b, "%lds", t);
  return b;
}

/// What one topology contributes to every batch.
struct TopologyData {
  Index rows = 0;
  Mat<float> canonicalRows;     ///< V x 3 canonical positions in store row order
  Mat<float> encoderPositions;  ///< S x 3
  // topology 0: the encoder targets are interpolated from these store rows
  bool interpolated = false;
  std::vector<Index> needRows;                ///< sorted, unique
  std::vector<std::array<int32_t, 3>> corner; ///< per sample: indices into needRows
  Mat<float> bary;                            ///< S x 3
  // --vary-sampling: area-uniform points of the canonical surface, its triangles in store rows
  std::optional<geometry::AreaSampler> surface;
  std::vector<std::array<int32_t, 3>> rowFaces;
  // --augment-blend: the training scans of this topology, their mean offsets (store row order) and
  // the mean at the encoder set; disentangled: the mean of their blend weights and the subjects
  // whose training scans all have this topology (the partners of a group)
  std::vector<size_t> trainScans;
  Mat<float> meanRows, meanEncoder;
  // format 2 (topology 0 only): the encoder samples and every row as points of the rows
  std::vector<SurfacePoint> encoderAt, rowAt;
  RowVec<float> meanBlendweights;
  std::vector<size_t> blendSubjects;
};

struct HistoryRow {
  double step, loss, valMm;  ///< valMm NaN where no validation ran
};

struct CheckpointState {
  long step = 0;  ///< steps completed
  std::vector<float> params, m, v, best;
  long adamSteps = 0;
  std::vector<float> table, tableM, tableV;  ///< --code-table: the codes and their Adam moments
  long tableSteps = 0;
  double bestVal = -1;
  long sinceBest = 0;
  std::vector<HistoryRow> history;
};

struct Plan {
  long step = 0;
  std::vector<size_t> scans;
  std::vector<long> visits;
  std::vector<size_t> groups;  ///< disentangled: consecutive scans per subject (sizes); else empty
};

struct Batch {
  long step = 0;
  std::vector<size_t> scans;  ///< the store's scan of each shape
  std::vector<ShapeSample<float>> shapes;
  std::vector<size_t> groups;
  /// --expression-delta: per group, whether its scans share their decoder points (one topology)
  std::vector<char> sharedPoints;
  Mat<float> blendweights;  ///< disentangled: one row per shape
  std::vector<long> blendPartner;  ///< --augment-blend: per shape, the partner scan (-1: none)
  std::vector<double> blendAngle;
  /// format 2: per shape, the linear coefficients it is trained with (a blend's are the blend's)
  std::vector<RowVec<float>> linear;
  // where each shape's points were read, so that a blend partner and the mean are read at the same
  // points: the encoder's fixed samples or (--vary-sampling) a vertex window; the decoder's vertex
  // window or (--vary-sampling) area-uniform surface points, their corners in store rows
  std::vector<std::optional<RowWindow>> encoderWindow;
  std::vector<RowWindow> decoderWindow;
  std::vector<std::vector<SurfacePoint>> decoderSurface;  ///< non-empty: the decoder's points
};

/// Disentangled training: scans of one subject per group, two per subject.
constexpr size_t kScansPerSubject = 2;
/// Weight of the encoder's expression-estimate term (engine: disentangledLossAndGradient).
constexpr float kExpressionWeight = 1.0f;
/// --code-table: weight of the encoder's estimate of the table code (engine: tableLossAndGradient),
/// and DeepSDF's prior on the table codes (lambda |z|^2 per visit).
constexpr float kTableEncoderWeight = 1.0f;
constexpr float kTablePrior = 1e-4f;
/// Gradient groups of a step (see Trainer::trainStep) unless --gradient-groups says: fixed, so
/// that the sum order, and with it every weight, does not depend on the thread or rank count.
constexpr size_t kGradientGroups = 8;

/// How a step's shapes fall into units (a scan; a subject's scans when disentangled), the
/// units into gradient groups, and the groups onto ranks.
struct StepLayout {
  std::vector<size_t> unitFirst;  ///< unit u: shapes [unitFirst[u], unitFirst[u + 1])
  size_t units = 0, groups = 0;
  dist::Share mine;                ///< this rank's groups
  size_t unitBegin(size_t g) const { return g * units / groups; }
  size_t shapeBegin(size_t g) const { return unitFirst[unitBegin(g)]; }
  /// this rank's shapes
  dist::Share shapes() const { return {shapeBegin(mine.begin), shapeBegin(mine.end)}; }
};

struct StepReport {
  long step = 0;  ///< steps completed after this one (1-based)
  bool skipped = false;
  double loss = 0, lr = 0, valMm = -1, elapsed = 0, stepsPerSecond = 0;
  long valScans = 0;
  std::shared_ptr<const CheckpointState> checkpoint;
};

/// The checkpoint files of a folder, newest first.
std::vector<std::pair<long, std::string>> listCheckpoints(const std::string& dir) {
  std::vector<std::pair<long, std::string>> out;
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) return out;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    const std::string name = e.path().filename().string();
    if (name.size() == 25 && name.rfind("step-", 0) == 0 && name.substr(13) == ".safetensors") {
      const std::string digits = name.substr(5, 8);
      if (std::all_of(digits.begin(), digits.end(), [](char c) { return c >= '0' && c <= '9'; }))
        out.emplace_back(std::stol(digits), e.path().string());
    }
  }
  std::sort(out.begin(), out.end(), [](const auto& a, const auto& b) { return a.first > b.first; });
  return out;
}

class Trainer {
 public:
  explicit Trainer(const TrainOptions& o)
      : o_(o), store_(o.data), rank_(dist::rank()), ranks_(dist::size()) {
    if (rank_ > 0) o_.quiet = true;
    setUp();
  }
  TrainResult run();

 private:
  /// Plain and linear-basis steps run their shapes through batched engine calls
  /// (batchLossAndGradient); the disentangled and code-table losses per-unit calls.
  bool batchedSteps() const { return !o_.disentangle && !o_.codeTable; }
  /// Whether a step is split into gradient groups; otherwise (plain and linear-basis training,
  /// one process, no --gradient-groups) it is one batched call over all its shapes.
  bool groupedSteps() const {
    return !batchedSteps() || dist::initialised() || o_.gradientGroups > 0 || automaticGroups() > 1;
  }
  size_t gradientGroups() const {
    if (o_.gradientGroups > 0) return size_t(o_.gradientGroups);
    return batchedSteps() && !dist::initialised() ? automaticGroups() : kGradientGroups;
  }
  /// A plain or linear-basis step's groups in one process without --gradient-groups, from the
  /// step's shape alone (never the thread count, so the weights are the same on any machine):
  /// a step of at least 4 scans falls into 4 to 8 groups, about one per 1,536 tokens (4 for the
  /// README's ICT recipe, 8 for the dense actor's), the step's parallel units (a group of a few
  /// scans is one tile per network, adding straight into its gradient, with no barrier between
  /// threads inside it); a smaller step is one call over every scan.
  /// Under --memory-limit, where a step's scans do not fit in memory as the automatic groups
  /// would hold them, they are one group of calls of `callScans_` scans each, in turn.
  size_t automaticGroups() const {
    const size_t scans = size_t(std::max(o_.batch, 1L));
    if (scans < 4 || callScans_ > 0) return 1;
    const double tokens = double(scans) * double(o_.encoderSamples + 1 + o_.decoderPoints);
    return std::min({scans, size_t(8), std::max(size_t(4), size_t(std::ceil(tokens / 1536.0)))});
  }
  /// A step's units: its scans, or its subjects when disentangled.
  size_t stepUnits() const { return o_.disentangle ? size_t(o_.batch) / kScansPerSubject : size_t(o_.batch); }
  /// The layout of a step of `shapes` shapes in subject groups `subjectGroups` (disentangled).
  StepLayout layout(const std::vector<size_t>& subjectGroups, size_t shapes) const;
  /// Before a step: whether the run stops here (a stop request, the time limit, an early
  /// stop); under MPI decided by all ranks together, so that they stop at the same step.
  bool stopBeforeStep();
  /// Between the linear basis' stages (seconds to a minute on a dense store): a stop, on any
  /// rank, ends the setup there with RecipeInterrupted (runTrain: nothing written).
  void stopPoint() const;
  /// Under MPI: refuse to go on unless every rank set up the same run (weights, step, store).
  void checkRanksAgree() const;
  /// Under MPI each rank's AdamW updates its slice of the parameters (and keeps that slice's
  /// moments): this gathers the whole moments on every rank, before a checkpoint.
  void gatherMoments();
  void setUp();
  // setUp's stages, in order
  std::vector<std::string> setUpSplits();
  bool setUpModel(const std::vector<std::string>& expressionNames);
  // setUpModel's parts
  std::optional<std::string> resumeFromCheckpoint();
  void setUpFineTuning();
  ModelConfig freshConfig(const std::vector<std::string>& expressionNames) const;
  void setUpLinearBasis(ModelConfig& config);
  void setUpFreshModel(const ModelConfig& config, const std::vector<std::string>& expressionNames);
  /// The model's encoder set: --encoder-samples Poisson-disk samples of the canonical surface
  /// (seeded by --seed); returns their radius.
  double drawEncoderSamples();
  void setUpTopologies();
  void setUpCodeTable(bool resumed);
  void setUpBlend();
  void setUpMemoryLimit();
  void openLog();
  void checkOptions() const;
  Json trainingMeta(const CheckpointState& s) const;
  void loadCheckpoint(const std::string& path);
  void writeCheckpoint(const CheckpointState& s) const;
  std::shared_ptr<CheckpointState> snapshot() const;
  bool nextPlan(Plan& p);
  Batch assemble(const Plan& p) const;
  /// Rows of a window of the scan: canonical positions and offsets.
  void readWindow(size_t scan, const TopologyData& d, const RowWindow& w, Mat<float>& positions,
                  Mat<float>& offsets) const;
  /// --augment-blend: with that probability (a coin per step and batch slot), shape i of `scan`
  /// becomes the variance-preserving blend with another training scan of its topology.
  void blend(long step, size_t i, size_t scan, const TopologyData& d, Batch& b) const;
  /// --augment-blend with --disentangle: with that probability (a coin per step and group), the
  /// group's shapes [first, first + n) are blended with scans of one other subject at one angle.
  void blendGroup(long step, size_t g, size_t first, size_t n, Batch& b) const;
  /// Shape i of b becomes mean + c (itself - mean) + sn (partner - mean) at its own points;
  /// disentangled, its blend weights too.
  void mix(size_t i, size_t partner, double t, const TopologyData& d, Batch& b) const;
  /// n area-uniform points of the canonical surface (a triangle by area, a uniform barycentric point).
  std::vector<SurfacePoint> surfacePoints(const TopologyData& d, Index n, Rng& rng) const;
  StepReport trainStep(Batch&& b);
  /// The scan's offsets at the encoder set; `whole` (optional): all its rows, already read.
  /// The canonical topology's are kept once computed (TrainOptions::targetCacheMiB).
  void encoderTargets(size_t scan, Mat<float>& offsets, const Mat<float>* whole = nullptr) const;
  /// Mean per-vertex error in mm over the scans; adds its time to validationSeconds_.
  double validate(const std::vector<size_t>& scans);
  long automaticValEvery() const;
  /// The Gaussian of the codes of up to kDistributionScans training scans (evenly spread).
  std::optional<io::CodeDistribution> codeDistribution();
  double learningRate(long step) const;
  /// --code-table: the width of a table row (the code, or its identity part).
  Index tableColumns() const {
    return o_.disentangle ? Index(model_.config().identityCodeSize) : Index(model_.config().codeSize);
  }
  /// Disentangled: the scan's blend weights in the model's expression order.
  RowVec<float> blendweightsOf(size_t scan) const;
  /// The code a scan is decoded with during validation: the encoder's, or for a
  /// disentangled model [its identity part ; decoder.expression(the scan's blend weights)].
  RowVec<float> validationCode(size_t scan, const Mat<float>& encoderOffsets);
  void progress(const StepReport& r);
  void logJson(const StepReport& r);

  TrainOptions o_;
  io::DatasetStore store_;
  int rank_ = 0, ranks_ = 1;
  std::atomic<bool> collectiveStop_{false};  // under MPI: the ranks decided to stop (set by the trainer)
  std::string storeFingerprint_;
  io::Model model_;
  std::vector<TopologyData> topo_;
  std::vector<size_t> train_, val_, valAll_;
  std::vector<std::vector<size_t>> subjects_;  // disentangled: training scans by subject
  std::vector<long> subjectOf_;                // disentangled: store scan -> subject (-1: not training)
  bool valIsTrain_ = false;
  std::unique_ptr<AdamW<float>> adam_;
  /// A fresh AdamW (zero moments) over the model's parameters with the run's rate and decay.
  void newOptimiser() {
    adam_ = std::make_unique<AdamW<float>>(*model_.params.layout,
                                           AdamWOptions{o_.learningRate, 0.9, 0.999, 1e-8, o_.weightDecay});
  }
  Parameters<float> grad_;
  Mat<float> table_;                // --code-table: one row per training scan (subject), row-major
  Adam<float> tableAdam_;
  std::vector<long> tableRow_;      // store scan -> its table row (-1: none)
  // format 2: the linear basis in store row order, each training scan's coefficients and those of
  // the training mean (--augment-blend)
  std::optional<LinearBasis<float>> linRows_;
  std::vector<RowVec<float>> linCode_;
  RowVec<float> linMeanCode_;
  /// format 2: the basis in store row order, each training scan's coefficients; returns the RMS
  /// per coordinate of what the basis leaves of the training scans (the network's offset_scale)
  double setUpLinear(const LinearBasis<float>& basis);
  /// format 2: the code of a scan whose rows (all of them) and encoder targets are given
  RowVec<float> linearCode(size_t scan, const Mat<float>& rows, const Mat<float>& encoderOffsets);
  std::vector<std::unique_ptr<LinearFit<float>>> linFitOf_;  // per topology: the fit at its rows (linearCode)
  Workspace<float> ws_;                      // validation
  // encoder targets kept once computed (from any batch-assembly thread): store scan -> targets,
  // up to targetBudget_ bytes (set by setUpMemoryLimit; 0 until then)
  mutable std::mutex targetMutex_;
  mutable std::vector<std::shared_ptr<const Mat<float>>> targetOf_;
  mutable size_t targetBytes_ = 0;
  size_t targetBudget_ = 0;
  std::vector<Parameters<float>> groupGrad_;  // per gradient group of a step
  size_t callScans_ = 0;      // > 0: a step's scans in calls of this many, in turn (setUpMemoryLimit)
  bool groupsInTurn_ = false;  // a step's gradient groups one after another, on one workspace (setUpMemoryLimit)
  std::vector<Workspace<float>> groupWs_;
  ChunkOptions chunk_;
  DecoderLoss lossKind_ = DecoderLoss::MeanSquared;
  long startStep_ = 0, done_ = 0;
  double bestVal_ = -1;
  long sinceBest_ = 0;
  long valEvery_ = 100;        // o_.valEvery, or the automatic interval
  double validationSeconds_ = 0;
  std::vector<float> best_;
  std::vector<HistoryRow> history_;
  // source state
  long nextStep_ = 0;
  long epochCached_ = -1;
  std::vector<size_t> epochOrder_;
  Clock::time_point start_;
  bool stopRequested_ = false, timeUp_ = false;   // the source's
  std::atomic<bool> earlyStopped_{false};          // set by the trainer, read by the source
  size_t inFlight_ = 2;
  double lastLoss_ = 0;
  // sinks
  std::unique_ptr<std::ofstream> log_;
  bool tty_ = false;
  double lastPrint_ = -1e9;
  double lastVal_ = -1;
};

void Trainer::checkOptions() const {
  auto atLeast = [](long v, long lo, const char* name) {
    if (v < lo) throw ParameterError(std::string(name) + " must be at least " + std::to_string(lo));
  };
  atLeast(o_.steps, o_.linear > 0 ? 0 : 1, "{steps}");  // 0 steps: the linear basis alone
  atLeast(o_.batch, 1, "{batch}");
  atLeast(o_.encoderSamples, 1, "{encoderSamples}");
  atLeast(o_.decoderPoints, 1, "{decoderPoints}");
  atLeast(o_.warmup, 0, "{warmup}");
  atLeast(o_.valEvery, 0, "{valEvery}");
  atLeast(o_.valScans, 0, "{valScans}");
  atLeast(o_.checkpointEvery, 1, "{checkpointEvery}");
  atLeast(o_.keep, 1, "{keep}");
  atLeast(o_.patience, 0, "{patience}");
  atLeast(o_.chunk, 1, "{chunk}");
  if (!(o_.learningRate > 0) || !std::isfinite(o_.learningRate)) throw ParameterError("{learningRate} must be positive");
  if (!(o_.lrHalfLife > 0)) throw ParameterError("{lrHalfLife} must be positive");
  if (!(o_.weightDecay >= 0)) throw ParameterError("{weightDecay} must be non-negative");
  if (!(o_.codeLr > 0) || !std::isfinite(o_.codeLr)) throw ParameterError("{codeLr} must be positive");
  if (!(o_.augmentBlend >= 0 && o_.augmentBlend <= 1)) throw ParameterError("{augmentBlend} must be in [0, 1]");
  if (o_.augmentBlend > 0 && o_.codeTable) throw ParameterError("{augmentBlend} does not combine with {codeTable} yet");
  if (!(o_.expressionDelta >= 0) || !std::isfinite(o_.expressionDelta))
    throw ParameterError("{expressionDelta} must be non-negative");
  if (o_.expressionDelta > 0 && !o_.disentangle) throw ParameterError("{expressionDelta} needs {disentangle}");
  if (o_.expressionDelta > 0 && o_.distanceLoss)
    throw ParameterError("{expressionDelta} needs {loss} squared (it is a squared difference of changes)");
  if (!(o_.timeLimit >= 0)) throw ParameterError("{timeLimit} must be non-negative");
  if (!(o_.memoryLimitMiB >= 0)) throw ParameterError("{memoryLimitMiB} must be non-negative");
  if (!(o_.targetCacheMiB >= 0 || o_.targetCacheMiB == -1))
    throw ParameterError("{targetCacheMiB} must be non-negative (or -1: automatic)");
  if (o_.resume && o_.checkpointDir.empty()) throw ParameterError("{resume} needs {checkpointDir}");
  if (o_.linear < 0) throw ParameterError("{linear} must be non-negative");
  if (o_.linearSimilarity && o_.linear == 0) throw ParameterError("{linearSimilarity} needs {linear}");
  if (o_.linearRegions < 1) throw ParameterError("{linearRegions} must be at least 1");
  if (o_.linearRegions > 1 && o_.linear == 0) throw ParameterError("{linearRegions} needs {linear}");
  if (o_.linearMirror && o_.linear == 0) throw ParameterError("{linearMirror} needs {linear}");
  if (o_.linearRegionSeed >= 0 && o_.linearRegions < 2)
    throw ParameterError("{linearRegionSeed} needs {linearRegions} of at least 2");
  if (!(o_.linearSoftness >= 0) || !std::isfinite(o_.linearSoftness))
    throw ParameterError("{linearSoftness} must be non-negative");
  if (o_.linear > 0 && o_.disentangle) throw ParameterError("{linear} does not combine with {disentangle} yet");
  if (o_.linear > 0 && o_.codeTable) throw ParameterError("{linear} does not combine with {codeTable} yet");
  if (o_.disentangle && o_.batch < long(kScansPerSubject))
    throw ParameterError("{disentangle} needs {batch} of at least 2 (two scans of a subject per group)");
  if (o_.out.empty()) throw ParameterError("{out} is required");
  if (o_.gradientGroups < 0) throw ParameterError("{gradientGroups} must be non-negative");
  if (ranks_ > 1) {
    const size_t units = stepUnits();
    if (units < size_t(ranks_))
      throw ParameterError("{batch} " + std::to_string(o_.batch) + " gives a step " + std::to_string(units) +
                       (o_.disentangle ? " subjects" : " scans") + " for " + std::to_string(ranks_) +
                       " ranks: raise {batch} or start fewer ranks");
    if (gradientGroups() < size_t(ranks_))
      throw ParameterError(std::to_string(ranks_) + " ranks but " + std::to_string(gradientGroups()) +
                       " gradient groups per step: give {gradientGroups} " + std::to_string(ranks_) +
                       " or more (any rank count up to it gives the same weights)");
  }
}

void Trainer::setUp() {
  checkOptions();
  std::optional<io::Mesh> uvs;  // checked against the store's canonical before any work, attached at the end
  if (!o_.uvMesh.empty()) {
    uvs = io::readMesh(o_.uvMesh);
    io::Mesh probe = store_.topologies()[0].canonical;
    attachUvs(probe, *uvs, o_.uvMesh);
  }
  storeFingerprint_ = store_.fingerprint();
  const std::vector<std::string> expressionNames = setUpSplits();
  const bool resumed = setUpModel(expressionNames);
  setUpTopologies();
  setUpCodeTable(resumed);
  setUpBlend();
  setUpMemoryLimit();
  if (uvs) attachUvs(model_.canonical, *uvs, o_.uvMesh);
  tty_ = o_.report.live && !o_.quiet;
  openLog();
  if (!o_.checkpointDir.empty()) {
    std::error_code ec;
    fs::create_directories(o_.checkpointDir, ec);
    if (ec) throw IoError(o_.checkpointDir + ": cannot create the checkpoint folder (" + ec.message() + ")");
  }
  if (ranks_ > 1) checkRanksAgree();
}

/// The training and validation scans and the subjects; returns the store's blend-weight names (--disentangle).
std::vector<std::string> Trainer::setUpSplits() {
  std::vector<std::string> expressionNames;
  for (size_t s = 0; s < store_.scans().size(); ++s) {
    const std::string& split = store_.scans()[s].split;
    if (split == "train") train_.push_back(s);
    if (split == "val") valAll_.push_back(s);
  }
  if (train_.empty()) throw ValueError(o_.data + ": the store has no training scans");
  if (o_.disentangle) {
    std::map<std::string, size_t> subjectIndex;
    subjectOf_.assign(store_.scans().size(), -1);
    for (size_t s : train_) {
      const io::StoreScan& sc = store_.scans()[s];
      if (sc.subject.empty())
        throw ParameterError(o_.data + ": {disentangle} needs a subject for every training scan; " + sc.path + " has none");
      const auto [it, fresh] = subjectIndex.emplace(sc.subject, subjects_.size());
      if (fresh) subjects_.emplace_back();
      subjects_[it->second].push_back(s);
      subjectOf_[s] = long(it->second);
    }
    std::set<std::string> names;
    for (const io::StoreScan& sc : store_.scans())
      for (const auto& [name, value] : sc.blendweights) names.insert(name);
    if (names.empty()) throw ParameterError(o_.data + ": {disentangle} needs blend weights, and no scan has any");
    expressionNames.assign(names.begin(), names.end());
  }
  if (valAll_.empty()) {  // no val split: report the error on (some) training scans
    valIsTrain_ = true;
    valAll_ = train_;
  }
  val_ = valAll_;
  if (o_.valScans > 0 && Index(val_.size()) > o_.valScans) {  // evenly spread: every subject has its share
    val_.clear();
    for (long k = 0; k < o_.valScans; ++k) val_.push_back(valAll_[size_t(k) * valAll_.size() / size_t(o_.valScans)]);
  }
  if (valIsTrain_) valAll_ = val_;  // a sample of the training scans, at the end too
  return expressionNames;
}

/// --resume: the newest readable checkpoint of the folder, loaded; none: a fresh start.
std::optional<std::string> Trainer::resumeFromCheckpoint() {
  for (const auto& [step, path] : listCheckpoints(o_.checkpointDir)) {
    try {
      loadCheckpoint(path);
      return path;
    } catch (const FormatError& e) {
      o_.report.say("train: skipping unreadable checkpoint %s (%s)", path.c_str(), e.what());
    } catch (const IoError& e) {
      o_.report.say("train: skipping unreadable checkpoint %s (%s)", path.c_str(), e.what());
    }
  }
  if (!o_.quiet) o_.report.say("train: no checkpoint in %s, starting at step 0", o_.checkpointDir.c_str());
  return std::nullopt;
}

/// --init: the model's weights, config, normalisation and canonical surface (which must be the
/// store's); a fresh optimizer.
void Trainer::setUpFineTuning() {
  const io::StoreTopology& main = store_.topologies()[0];
  if (!o_.config.empty()) throw ParameterError("{config} and {init} exclude each other (the model fixes the architecture)");
  model_ = io::loadModel(o_.init);
  if (model_.canonical.vertices.rows() != main.canonical.vertices.rows() ||
      model_.canonical.faces.rows() != main.canonical.faces.rows())
    throw ValueError(o_.init + ": its canonical surface (" + std::to_string(model_.canonical.vertices.rows()) +
                     " vertices, " + std::to_string(model_.canonical.faces.rows()) + " triangles) is not the store's (" +
                     std::to_string(main.canonical.vertices.rows()) + ", " +
                     std::to_string(main.canonical.faces.rows()) + ")");
  const double gap = (model_.canonical.vertices - main.canonical.vertices).cwiseAbs().maxCoeff();
  const double extent = (main.canonical.vertices.colwise().maxCoeff() - main.canonical.vertices.colwise().minCoeff())
                            .cwiseAbs()
                            .maxCoeff();
  if (!(gap <= 1e-4 * std::max(extent, 1.0)))
    throw ValueError(o_.init + ": its canonical surface differs from the store's (vertices up to " +
                     std::to_string(gap) + " " + store_.units() + " apart)");
  if (!model_.samples || Index(model_.samples->face.size()) != o_.encoderSamples) drawEncoderSamples();
  model_.codeDistribution.reset();
  newOptimiser();
  if (!o_.quiet)
    o_.report.say("train: starting from the weights of %s (%ld encoder samples)", o_.init.c_str(),
                 long(model_.samples->face.size()));
}

/// A fresh model's config: the store's normalisation and units, --config, and with --disentangle
/// the identity part (default half the code) and the store's blend weights as inputs.
ModelConfig Trainer::freshConfig(const std::vector<std::string>& expressionNames) const {
  ModelConfig defaults;
  const io::StoreNormalisation& n = store_.normalisation();
  for (int k = 0; k < 3; ++k) defaults.positionCenter[size_t(k)] = n.positionCenter[k];
  defaults.positionScale = n.positionScale;
  defaults.offsetScale = n.offsetScale;
  defaults.units = store_.units();
  ModelConfig config = defaults;
  // --disentangle completes the config before it is validated: the identity part defaults to half
  // the code, and the inputs are the store's blend weights
  if (!o_.config.empty())
    config = io::configFromJson(io::readWholeFile(o_.config), o_.config, false, defaults, !o_.disentangle);
  if (o_.disentangle) {
    const int E = int(expressionNames.size());
    const std::string where = o_.config.empty() ? std::string("the model config") : o_.config;
    if (config.expressionInputs != 0 && config.expressionInputs != E)
      throw ValueError(where + ": expression_inputs " + std::to_string(config.expressionInputs) + ", the store has " +
                       std::to_string(E) + " blend-weight names");
    if (config.identityCodeSize == 0) config.identityCodeSize = config.codeSize / 2;
    config.expressionInputs = E;
    try {
      config.validate();
    } catch (const ValueError& e) {
      throw ValueError(where + ": " + e.what());
    }
  } else if (config.identityCodeSize || config.expressionInputs) {
    throw ParameterError(o_.config + ": identity_code_size / expression_inputs are for train {disentangle}");
  }
  if (config.linearCodeSize > 0 && o_.linear == 0)
    throw ParameterError(o_.config + ": linear_code_size is set by train {linear} (the basis is fitted to the store)");
  return config;
}

/// --linear: the training scans' basis (baseline pca's), which sets the config's linear code size
/// and offset_scale (the RMS of what the basis leaves).
void Trainer::setUpLinearBasis(ModelConfig& config) {
  const io::StoreTopology& main = store_.topologies()[0];
  if (o_.linear > config.codeSize)
    throw ParameterError("{linear} " + std::to_string(o_.linear) + " is above the code size " +
                     std::to_string(config.codeSize));
  if (store_.topologies().size() > 1)
    throw ParameterError(o_.data + ": {linear} needs a store of one topology (the basis lives on its vertices)");
  const auto t0 = Clock::now();
  PcaOptions po;
  po.data = o_.data;
  po.components = o_.linear;
  po.similarity = o_.linearSimilarity;
  po.regions = o_.linearRegions;
  po.regionSoftness = o_.linearSoftness;
  po.mirror = o_.linearMirror;
  po.seed = o_.linearRegionSeed >= 0 ? o_.linearRegionSeed : long(o_.seed);
  stopPoint();
  if (!o_.quiet)
    o_.report.show(false, "train: building the linear basis of %ld modes from %zu training scans", o_.linear,
                   train_.size());
  PcaResult pca = trainPca(po);
  stopPoint();
  // the modes are the identity rows of the PCA model (mode-major), transposed in blocks
  LinearBasis<float> basis =
      LinearBasis<float>::fromModeMajor(pca.model.neutral - main.canonical.vertices, pca.model.identity);
  pca.model.identity = Mat<float>();  // freed before the store-order copy below (a dense actor's: 0.5 GB)
  config.linearCodeSize = int(basis.size());
  const double rms = setUpLinear(basis);
  config.offsetScale = rms > 0 ? rms : config.offsetScale;
  model_.linear = std::move(basis);
  if (!o_.quiet)
    o_.report.say("train: a linear basis of %d modes (%sprincipal modes of %zu training scans%s%s, %.2f %% of the "
                 "variance); the network's offsets over it start at zero (its residual RMS %.4g %s) (%.1f s)",
                 config.linearCodeSize, o_.linearSimilarity ? "6 similarity directions and " : "", pca.scans,
                 o_.linearMirror ? " and their mirror images" : "", o_.linearRegions > 1 ? (" in " + std::to_string(o_.linearRegions) + " regions").c_str() : "",
                 100 * pca.explainedFraction, config.offsetScale, store_.units().c_str(), seconds(t0));
}

/// A fresh model: initial weights (a linear basis' network head at zero), the canonical surface
/// and the encoder samples.
void Trainer::setUpFreshModel(const ModelConfig& config, const std::vector<std::string>& expressionNames) {
  const io::StoreTopology& main = store_.topologies()[0];
  model_.params = initializeParameters(std::make_shared<const ParameterLayout>(config), o_.seed);
  if (config.linearCodeSize > 0) {  // the network's offsets start at zero: step 0 decodes the linear model
    const ParameterLayout& lay = *model_.params.layout;
    const LinearSlot& head = lay.decOffset[3];
    std::fill(model_.params.data() + head.weight, model_.params.data() + head.weight + Index(head.in) * head.out,
              0.0f);
    std::fill(model_.params.data() + head.bias, model_.params.data() + head.bias + head.out, 0.0f);
  }
  model_.expressionNames = expressionNames;
  model_.canonical = main.canonical;
  if (main.canonical.faces.rows() == 0)
    throw FormatError(store_.dir() + ": the canonical surface has no triangles (the encoder samples need them)");
  const double radius = drawEncoderSamples();
  if (!o_.quiet)
    o_.report.say("train: %ld encoder samples on the canonical surface (Poisson disk, radius %.4g %s)",
                 o_.encoderSamples, radius, store_.units().c_str());
  newOptimiser();
}

double Trainer::drawEncoderSamples() {
  const io::StoreTopology& main = store_.topologies()[0];
  const geometry::SurfaceSamples s =
      geometry::poissonDiskSamples(main.canonical.vertices, main.canonical.faces, o_.encoderSamples, mixSeed(o_.seed, 1));
  model_.samples = io::EncoderSamples{s.face, s.barycentric};
  return s.radius;
}

/// Returns whether the model came from a checkpoint.
bool Trainer::setUpModel(const std::vector<std::string>& expressionNames) {
  // The model: a checkpoint's, an --init model's, or a fresh one for the store's canonical surface.
  const std::optional<std::string> checkpoint = o_.resume ? resumeFromCheckpoint() : std::nullopt;
  if (checkpoint) {
    if (!o_.quiet) o_.report.say("train: resuming from %s at step %ld", checkpoint->c_str(), startStep_);
  } else if (!o_.init.empty()) {
    setUpFineTuning();
  } else {
    ModelConfig config = freshConfig(expressionNames);
    if (o_.linear > 0) setUpLinearBasis(config);
    setUpFreshModel(config, expressionNames);
  }
  const std::string source = checkpoint ? *checkpoint : o_.init;  // where the model came from, if not fresh
  if (model_.config().disentangled() != o_.disentangle)
    throw ParameterError(source + ": the model is " + (o_.disentangle ? "not " : "") + "disentangled; train it " +
                     (o_.disentangle ? "without" : "with") + " {disentangle}");
  if (o_.disentangle && model_.expressionNames != expressionNames)
    throw ValueError(o_.data + ": the store's blend-weight names differ from those of " + source);
  if (!o_.config.empty() && checkpoint) {
    const ModelConfig c = io::configFromJson(io::readWholeFile(o_.config), o_.config, false, model_.config());
    if (io::configToJson(c) != io::configToJson(model_.config()))
      throw ValueError(o_.config + ": differs from the config of checkpoint " + *checkpoint);
  }
  if (model_.config().linearCodeSize > 0 && !linRows_) {  // an --init model's or a checkpoint's basis
    if (o_.disentangle || o_.codeTable)
      throw ParameterError(source + ": a model with a linear basis does not train with {disentangle} or {codeTable} yet");
    if (store_.topologies().size() > 1)
      throw ValueError(o_.data + ": a model with a linear basis needs a store of one topology");
    setUpLinear(*model_.linear);
  } else if (o_.linear > 0 && model_.config().linearCodeSize == 0) {
    throw ParameterError(source + ": the model has no linear basis; {linear} starts a new model (without {init})");
  }
  grad_ = Parameters<float>(model_.params.layout);
  chunk_.chunk = o_.chunk;
  lossKind_ = o_.distanceLoss ? DecoderLoss::MeanDistance : DecoderLoss::MeanSquared;
  return bool(checkpoint);
}

void Trainer::setUpTopologies() {
  // Per topology: canonical rows, the encoder set and how to fill it.
  const Index S = Index(model_.samples->face.size());
  for (size_t t = 0; t < store_.topologies().size(); ++t) {
    const io::StoreTopology& top = store_.topologies()[t];
    TopologyData d;
    d.rows = top.vertices;
    d.canonicalRows = store_.canonicalRows(int(t));
    const std::vector<int32_t>& rowOf = top.rowOf;  // vertex -> store row
    if (t == 0) {
      d.interpolated = true;
      std::vector<Index> rows;
      for (int32_t f : model_.samples->face)
        for (int k = 0; k < 3; ++k) rows.push_back(rowOf[size_t(top.canonical.faces(f, k))]);
      std::sort(rows.begin(), rows.end());
      rows.erase(std::unique(rows.begin(), rows.end()), rows.end());
      d.needRows = rows;
      d.corner.resize(size_t(S));
      for (Index s = 0; s < S; ++s)
        for (int k = 0; k < 3; ++k) {
          const Index r = rowOf[size_t(top.canonical.faces(model_.samples->face[size_t(s)], k))];
          d.corner[size_t(s)][size_t(k)] = int32_t(std::lower_bound(rows.begin(), rows.end(), r) - rows.begin());
        }
      d.bary = model_.samples->barycentric;
      if (linRows_) {
        d.rowAt = vertexPoints(d.rows);
        for (Index s = 0; s < S; ++s) {
          SurfacePoint p;
          for (int k = 0; k < 3; ++k) {
            p.corner[k] = d.needRows[size_t(d.corner[size_t(s)][size_t(k)])];
            p.weight[k] = d.bary(s, k);
          }
          d.encoderAt.push_back(p);
        }
      }
      d.encoderPositions = geometry::samplePositions(top.canonical.vertices, top.canonical.faces,
                                           geometry::SurfaceSamples{model_.samples->face, model_.samples->barycentric, 0, 0});
    } else {
      d.encoderPositions = d.canonicalRows.topRows(std::min<Index>(S, top.vertices));
    }
    if (o_.varySampling) {
      d.surface.emplace(top.canonical.vertices, top.canonical.faces, store_.dir() + ": --vary-sampling");
      for (Index f = 0; f < top.canonical.faces.rows(); ++f)
        d.rowFaces.push_back({rowOf[size_t(top.canonical.faces(f, 0))], rowOf[size_t(top.canonical.faces(f, 1))],
                              rowOf[size_t(top.canonical.faces(f, 2))]});
    }
    topo_.push_back(std::move(d));
  }
  targetOf_.assign(store_.scans().size(), nullptr);  // none kept before setUpMemoryLimit sets the budget
}

void Trainer::setUpCodeTable(bool resumed) {
  // --code-table: one row per training scan, or per subject (its identity part). A fresh table
  // (a checkpoint brings its own) starts at the untrained encoder's codes (a subject: the mean
  // of its scans' identity parts), so that the decoder and the encoder start from the same codes.
  tableRow_.assign(store_.scans().size(), -1);
  if (o_.codeTable) {
    if (o_.disentangle) {
      for (size_t u = 0; u < subjects_.size(); ++u)
        for (size_t scan : subjects_[u]) tableRow_[scan] = long(u);
    } else {
      for (size_t i = 0; i < train_.size(); ++i) tableRow_[train_[i]] = long(i);
    }
    if (!resumed) {
      const Index rows = Index(o_.disentangle ? subjects_.size() : train_.size()), cols = tableColumns();
      table_ = Mat<float>::Zero(rows, cols);
      std::vector<long> members(size_t(rows), 0);
      Mat<float> enc;
      for (size_t scan : train_) {
        encoderTargets(scan, enc);
        const RowVec<float> z =
            encode(model_.params, topo_[size_t(store_.scans()[scan].topology)].encoderPositions, enc, chunk_, &ws_);
        table_.row(tableRow_[scan]) += z.head(cols);
        ++members[size_t(tableRow_[scan])];
      }
      for (Index r = 0; r < rows; ++r) table_.row(r) /= float(std::max(members[size_t(r)], 1L));
      tableAdam_ = Adam<float>(size_t(table_.size()));
    }
  }
}

void Trainer::setUpBlend() {
  // --augment-blend: the mean offsets of each topology's training scans (one pass over them).
  if (o_.augmentBlend > 0) {
    const auto t0 = Clock::now();
    for (size_t scan : train_) topo_[size_t(store_.scans()[scan].topology)].trainScans.push_back(scan);
    Mat<float> all;
    for (TopologyData& d : topo_) {
      if (d.trainScans.empty()) continue;
      Mat<double> sum = Mat<double>::Zero(d.rows, 3);
      all.resize(d.rows, 3);
      for (size_t scan : d.trainScans) {
        store_.readRows(scan, 0, d.rows, all.data());
        sum += all.cast<double>();
      }
      d.meanRows = (sum / double(d.trainScans.size())).cast<float>();
      encoderTargets(d.trainScans[0], d.meanEncoder, &d.meanRows);
      if (linRows_) linMeanCode_ = fitLinearCoefficients(*linRows_, d.rowAt, d.meanRows);
      if (o_.disentangle) {  // the same mean of the blend weights keeps a blend's weights consistent with its shape
        RowVec<double> e = RowVec<double>::Zero(model_.config().expressionInputs);
        for (size_t scan : d.trainScans) e += blendweightsOf(scan).cast<double>();
        d.meanBlendweights = (e / double(d.trainScans.size())).cast<float>();
      }
    }
    if (o_.disentangle)
      for (size_t u = 0; u < subjects_.size(); ++u) {
        const int t = store_.scans()[subjects_[u][0]].topology;
        if (std::all_of(subjects_[u].begin(), subjects_[u].end(),
                        [&](size_t scan) { return store_.scans()[scan].topology == t; }))
          topo_[size_t(t)].blendSubjects.push_back(u);
      }
    if (!o_.quiet)
      o_.report.say("train: mean offsets of %zu training scans for --augment-blend (%.1f s)", train_.size(),
                   seconds(t0));
  }
}

void Trainer::setUpMemoryLimit() {
  // Items in flight from the memory limit. Measured on the dense actor (w 64,
  // 4 + 4 blocks): about 1.8 KB per encoder or decoder token of a step (the
  // engine's stored activations), the canonical surface three times (store,
  // model, row order), whole-scan buffers for validation plus the decoder's
  // block-input budget, and ~32 MiB of program, libraries and model buffers;
  // the estimate came out 5-10 % above the measured peak RSS.
  const ModelConfig& c = model_.config();
  const io::StoreTopology& main = store_.topologies()[0];
  Index maxRows = 0;
  for (const TopologyData& d : topo_) maxRows = std::max(maxRows, d.rows);
  // a batch's points, and with --vary-sampling the whole scan an area-uniform decoder set is read from
  // (with --augment-blend, the partner's as well)
  // (--expression-delta: a subject's scans are decoded at the union of their points)
  const double decoderPoints = double(o_.decoderPoints) * (o_.expressionDelta > 0 ? double(kScansPerSubject) : 1.0);
  const double perBatch = double(o_.batch) * (double(o_.encoderSamples) + decoderPoints) * 6 * 4 +
                          (o_.varySampling ? double(maxRows) * 12 * (o_.augmentBlend > 0 ? 2 : 1) : 0.0);
  // per gradient group of a step: its engine workspace and its gradient buffer, for calls of
  // `callScans` scans (a batched step, plain and linear-basis training: a group's scans in one
  // call, unless callScans_ splits it; per rank under MPI: its share of the groups)
  const bool batched = batchedSteps();
  const auto groupBytes = [&](double groups, double callScans, const ChunkOptions& ch) {
    const double engine = (double(o_.encoderSamples) + decoderPoints) * double(c.width) * 4 *
                          double(c.encoderBlocks + c.decoderBlocks) * callScans;
    // the disentangled loss (losses.h) keeps its passes' block inputs until the backward passes,
    // in place of the workspace's: a subject's encoders (and, with --expression-delta, decoders) at once
    const double morePasses = o_.disentangle ? double(kScansPerSubject) - 1 : 0.0;
    const double passes = morePasses * double(c.width) * 4 *
                          ((double(o_.encoderSamples) + 1) * double(c.encoderBlocks + 1) +
                           (o_.expressionDelta > 0 ? decoderPoints * double(c.decoderBlocks + 1) : 0.0));
    // the engine's kept activations (ChunkOptions::activationBudget), per network; the
    // disentangled and code-table losses run on passes, which keep none
    const double kept =
        o_.disentangle || o_.codeTable
            ? 0.0
            : double(keptActivationBytes<float>(c, Index(callScans * double(o_.encoderSamples + 1)), c.encoderBlocks,
                                                ch) +
                     keptActivationBytes<float>(c, Index(callScans * decoderPoints), c.decoderBlocks, ch));
    // each group's workspace holds tile buffers for every thread that has run its tiles
    const double threads = double(tbb::this_task_arena::max_concurrency());
    const double tileBuffers = threads * double(tileBufferBytes<float>(c, ch.chunk * 5 / 4 + 16));
    return groups * (engine + passes + kept + tileBuffers + 4.0 * double(model_.params.values.size()));
  };
  const double allGroups =
      groupedSteps() ? double(std::min(size_t(std::max(o_.batch, 1L)), gradientGroups())) : 1.0;
  const double groups = std::ceil(allGroups / double(ranks_));
  const double scansPerGroup = batched ? std::ceil(double(std::max(o_.batch, 1L)) / allGroups) : 1.0;
  // the rest: AdamW's buffers, the program, the canonical surface and the per-topology data
  double fixed = 4.0 * double(model_.params.values.size()) * 8 + 32.0 * 1024 * 1024;
  for (const TopologyData& d : topo_) fixed += double(d.rows) * 12 * 4;
  fixed += double(main.canonical.faces.size()) * 4 * 2;
  fixed += double(table_.size()) * 4 * 4;  // --code-table: the codes, their moments and gradient
  if (linRows_)  // format 2: the basis in row order and the model's copy, the training scans' coefficients
    fixed += double(linRows_->modes.size() + linRows_->mean.size()) * 4 * 2 +
             double(train_.size() * size_t(linRows_->size())) * 4;
  for (const TopologyData& d : topo_) fixed += double(d.meanRows.size() + d.meanEncoder.size()) * 4;
  // the kept encoder targets: at most those of every training and validation scan of the
  // canonical topology (the others read as many bytes as a copy would hold)
  constexpr double MiB = 1024.0 * 1024.0;
  double targets = 0;
  {
    std::vector<char> counted(store_.scans().size(), 0);
    for (const std::vector<size_t>* scans : {&train_, &val_, &valAll_})
      for (size_t scan : *scans)
        if (!counted[scan] && topo_[size_t(store_.scans()[scan].topology)].interpolated) {
          counted[scan] = 1;
          targets += double(topo_[0].corner.size()) * 12;
        }
  }
  const bool automatic = o_.targetCacheMiB < 0;
  double cache = std::min(targets, automatic ? 1024 * MiB : o_.targetCacheMiB * MiB);
  if (o_.memoryLimitMiB > 0) {
    // under a limit of L bytes the engine keeps activations up to L / 10 per network, and
    // validation, which decodes whole scans, keeps block inputs up to 0.15 L (beyond that
    // budget it recomputes them)
    const ChunkOptions unlimited = chunk_;
    const auto budgets = [&](double L) {
      ChunkOptions ch = unlimited;
      ch.activationBudget = std::min(unlimited.activationBudget, size_t(0.1 * L));
      ch.memoryBudget = std::min(unlimited.memoryBudget, size_t(0.15 * L));
      return ch;
    };
    // what a run holds under L, with two batches in flight: the step's groups at once, or one
    // after another on one workspace (each keeping its gradient buffer), or (callScans > 0)
    // one group in calls of callScans scans
    const double P = double(model_.params.values.size());
    const auto need = [&](double L, bool inTurn, size_t callScans) {
      const ChunkOptions ch = budgets(L);
      const double engine = callScans > 0 ? groupBytes(1, double(callScans), ch)
                            : inTurn      ? groupBytes(1, scansPerGroup, ch) + (groups - 1) * 4.0 * P
                                          : groupBytes(groups, scansPerGroup, ch);
      return fixed + double(ch.memoryBudget) + engine + 2 * perBatch;
    };
    const double limit = o_.memoryLimitMiB * MiB;
    chunk_ = budgets(limit);
    double needed = need(limit, false, 0);
    // where the groups do not fit at once: one after another, the same arithmetic
    if (needed > limit && groups > 1) {
      groupsInTurn_ = true;
      needed = need(limit, true, 0);
    }
    // one process, plain or linear-basis steps, automatic groups: where a group does not
    // fit, one group whose scans go through the engine a few at a time, the most that fit
    // (none: the least need is that of one at a time)
    if (needed > limit && batched && ranks_ == 1 && o_.gradientGroups == 0) {
      groupsInTurn_ = false;
      for (size_t s = size_t(scansPerGroup); s >= 1; --s) {
        callScans_ = s;
        needed = need(limit, false, s);
        if (needed <= limit) break;
      }
    }
    if (needed > limit) {
      // the least limit that would do: the need grows with the limit (its budgets), by at
      // most 0.35 of it, so iterating it converges from below
      const auto leastFor = [&](bool inTurn, size_t callScans) {
        double least = limit;
        for (int i = 0; i < 200 && need(least, inTurn, callScans) > least; ++i) least = need(least, inTurn, callScans);
        return long(std::ceil(least / MiB));
      };
      // with --gradient-groups (one process, a batched step), splitting the step's scans into
      // calls would need less, but changes the arithmetic the option asks for: say so
      const bool couldSplit = batched && ranks_ == 1 && o_.gradientGroups > 0 && scansPerGroup > 1;
      const long split = couldSplit ? leastFor(false, 1) : 0;
      throw ParameterError("{memoryLimitMiB} " + std::to_string(long(o_.memoryLimitMiB)) + " MiB is below what training " +
                           "needs (about " + std::to_string(leastFor(groupsInTurn_, callScans_)) +
                           " MiB: the engine, the canonical surface and two batches); lower {batch} or the point counts" +
                           (couldSplit ? ", or leave out {gradientGroups} (about " + std::to_string(split) +
                                             " MiB: a step's scans through the engine one at a time)"
                                       : std::string()));
    }
    fixed = needed - 2 * perBatch;
    // automatic: a quarter of the limit at most; either way never at the expense of two batches
    if (automatic) cache = std::min(cache, 0.25 * limit);
    cache = std::min(cache, limit - fixed - 2 * perBatch);
    fixed += cache;
    inFlight_ = size_t(std::clamp((limit - fixed) / perBatch - 1, 1.0, 3.0));
  }
  targetBudget_ = size_t(std::max(cache, 0.0));
}

void Trainer::openLog() {
  if (!o_.logJson.empty() && rank_ == 0) {
    // On resume the log continues from the checkpoint's step: lines of steps
    // after it (a crash between checkpoints) and earlier summaries are dropped.
    std::string kept;
    std::error_code ec;
    if (startStep_ > 0 && fs::exists(o_.logJson, ec)) {
      std::istringstream in(io::readWholeFile(o_.logJson));
      std::string line;
      while (std::getline(in, line)) {
        const Json j = Json::parse(line, nullptr, false);
        if (j.is_object() && j.contains("step") && j["step"].is_number_integer() && j["step"].get<long>() <= startStep_ &&
            !j.contains("final"))
          kept += line + "\n";
      }
    }
    log_ = std::make_unique<std::ofstream>(o_.logJson, std::ios::trunc);
    if (*log_) *log_ << kept;
    if (!*log_) throw IoError(o_.logJson + ": cannot open for writing");
  }
}

void Trainer::checkRanksAgree() const {
  // what every rank must share: the store, the step it starts at, the weights, the AdamW moments
  // and the linear basis and codes (all of which it derived on its own)
  uint64_t h = io::fnv1a64(storeFingerprint_.data(), storeFingerprint_.size());
  h = io::fnv1a64(&startStep_, sizeof startStep_, h);
  h = io::fnv1a64(model_.params.data(), model_.params.values.size() * sizeof(float), h);
  h = io::fnv1a64(adam_->firstMoment().data(), adam_->firstMoment().size() * sizeof(float), h);
  h = io::fnv1a64(adam_->secondMoment().data(), adam_->secondMoment().size() * sizeof(float), h);
  h = io::fnv1a64(table_.data(), size_t(table_.size()) * sizeof(float), h);
  if (linRows_) {
    h = io::fnv1a64(linRows_->modes.data(), size_t(linRows_->modes.size()) * sizeof(float), h);
    for (const RowVec<float>& c : linCode_) h = io::fnv1a64(c.data(), size_t(c.size()) * sizeof(float), h);
  }
  const std::vector<uint64_t> all = dist::allgather(h);
  for (size_t r = 1; r < all.size(); ++r)
    if (all[r] != all[0])
      throw ParameterError("rank " + std::to_string(r) + " set up another run than rank 0 (store, checkpoint step, " +
                       "weights or linear basis differ): every rank must see the same {data} and {checkpointDir}");
}

StepLayout Trainer::layout(const std::vector<size_t>& subjectGroups, size_t shapes) const {
  StepLayout l;
  l.unitFirst.push_back(0);
  if (o_.disentangle)
    for (const size_t n : subjectGroups) l.unitFirst.push_back(l.unitFirst.back() + n);
  else
    for (size_t i = 0; i < shapes; ++i) l.unitFirst.push_back(i + 1);
  l.units = l.unitFirst.size() - 1;
  l.groups = groupedSteps() ? std::min(l.units, gradientGroups()) : 1;
  l.mine = dist::shareOf(l.groups, rank_, ranks_);
  return l;
}

bool Trainer::stopBeforeStep() {
  const bool timeUp = o_.timeLimit > 0 && seconds(start_) >= o_.timeLimit;
  const bool asked = o_.stop && o_.stop->load();
  if (ranks_ == 1) return asked || timeUp || earlyStopped_;
  // under MPI the ranks exchange their stop requests and time limits with each step's
  // losses (trainStep): a request seen during step k stops every rank before step k + 1
  return collectiveStop_ || earlyStopped_;
}

void Trainer::stopPoint() const {
  bool stop = o_.stop && o_.stop->load();
  if (ranks_ > 1) stop = dist::anyBits(stop ? 1u : 0u) != 0;
  if (stop) throw RecipeInterrupted{"building the linear basis"};
}

void Trainer::gatherMoments() {
  if (ranks_ == 1) return;
  dist::allgatherSlices(adam_->firstMoment().data(), adam_->firstMoment().size());
  dist::allgatherSlices(adam_->secondMoment().data(), adam_->secondMoment().size());
}

double Trainer::setUpLinear(const LinearBasis<float>& basis) {
  const io::StoreTopology& top = store_.topologies()[0];
  const Index V = top.vertices, L = basis.size();
  if (basis.vertices() != V)
    throw ValueError(o_.data + ": the linear basis has " + std::to_string(basis.vertices()) + " vertices, the store " +
                     std::to_string(V));
  LinearBasis<float> rows{Mat<float>(V, 3), Mat<float>(3 * V, L)};
  adviseHugePages(rows.modes.data(), size_t(rows.modes.size()) * sizeof(float));
  tbb::parallel_for(tbb::blocked_range<Index>(0, V, 4096), [&](const tbb::blocked_range<Index>& range) {
    for (Index r = range.begin(); r < range.end(); ++r) {
      const Index v = top.permutation[size_t(r)];
      rows.mean.row(r) = basis.mean.row(v);
      rows.modes.middleRows(3 * r, 3) = basis.modes.middleRows(3 * v, 3);
    }
  });
  linRows_ = std::move(rows);
  linFitOf_.clear();  // they point at the basis before
  // every training scan's coefficients, fitted to all its rows, and the RMS of what they leave
  // (one factorisation for all; the scans in batches that run in parallel, each batch's
  // scans fitted in one pass over the basis; their squares summed in scan order)
  const LinearFit<float> fit(*linRows_, vertexPoints(V));
  linCode_.assign(store_.scans().size(), RowVec<float>());
  std::vector<double> sq(train_.size(), 0.0);
  const size_t perScan = size_t(3 * V) * sizeof(float);
  const size_t threads = size_t(std::max(1, tbb::this_task_arena::max_concurrency()));
  const size_t batch = std::max<size_t>(
      1, std::min({size_t(64), (size_t(128) << 20) / perScan, (train_.size() + threads - 1) / threads}));
  const size_t batches = (train_.size() + batch - 1) / batch;
  tbb::parallel_for(size_t(0), batches, [&](size_t k) {
    const size_t i0 = k * batch, n = std::min(batch, train_.size() - i0);
    std::vector<Mat<float>> all(n, Mat<float>(V, 3));
    std::vector<const Mat<float>*> in;
    std::vector<Mat<float>*> out;
    for (size_t j = 0; j < n; ++j) {
      store_.readRows(train_[i0 + j], 0, V, all[j].data());
      in.push_back(&all[j]);
      out.push_back(&all[j]);
    }
    const std::vector<RowVec<float>> codes = fit(in);
    subtractLinearOffsets(*linRows_, fit.points(), codes, out);  // all[j] is its residual now
    for (size_t j = 0; j < n; ++j) {
      linCode_[train_[i0 + j]] = codes[j];
      sq[i0 + j] = double(all[j].cast<double>().squaredNorm());
    }
  });
  double sumSq = 0, count = 0;
  for (const double e : sq) {
    sumSq += e;
    count += double(3 * V);
  }
  return count > 0 ? std::sqrt(sumSq / count) : 0.0;
}

RowVec<float> Trainer::linearCode(size_t scan, const Mat<float>& rows, const Mat<float>& enc) {
  const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
  const Index L = model_.config().linearCodeSize, C = model_.config().codeSize;
  const int t = store_.scans()[scan].topology;
  if (linFitOf_.size() <= size_t(t)) linFitOf_.resize(size_t(t) + 1);
  if (!linFitOf_[size_t(t)]) linFitOf_[size_t(t)] = std::make_unique<LinearFit<float>>(*linRows_, d.rowAt);
  const RowVec<float> a = (*linFitOf_[size_t(t)])(rows);  // fitLinearCoefficients at d.rowAt
  if (L == C) return a;
  const Mat<float> residual = enc - linearOffsets(*linRows_, d.encoderAt, Mat<float>(a));
  RowVec<float> z = encode(model_.params, d.encoderPositions, residual, chunk_, &ws_);
  z.head(L) = a;
  return z;
}

Json Trainer::trainingMeta(const CheckpointState& s) const {
  return Json{{"format", kCheckpointFormat},
              {"step", s.step},
              {"adam_steps", s.adamSteps},
              {"seed", o_.seed},
              {"batch", o_.batch},
              {"encoder_samples", o_.encoderSamples},
              {"decoder_points", o_.decoderPoints},
              {"lr", o_.learningRate},
              {"warmup", o_.warmup},
              {"lr_half_life", o_.lrHalfLife},
              {"weight_decay", o_.weightDecay},
              {"vary_sampling", o_.varySampling},
              {"loss", o_.distanceLoss ? "distance" : "squared"},
              {"store", storeFingerprint_},
              {"best_val_mm", s.bestVal},
              {"validations_since_best", s.sinceBest},
              {"code_table", o_.codeTable},
              {"code_lr", o_.codeTable ? o_.codeLr : 0.0},
              {"code_adam_steps", s.tableSteps},
              {"augment_blend", o_.augmentBlend},
              {"expression_delta", o_.expressionDelta}};
}

void Trainer::loadCheckpoint(const std::string& path) {
  const io::SafetensorsFile f = io::readSafetensors(path);
  const auto meta = f.metadata.find("training");
  if (meta == f.metadata.end()) throw FormatError(path + ": not a training checkpoint (no training metadata)");
  io::Model m = io::modelFromSafetensors(f, path);
  Json j;
  try {
    j = Json::parse(meta->second);
    if (j.at("format").get<std::string>() != kCheckpointFormat) throw FormatError(path + ": unknown checkpoint format");
  } catch (const Json::exception& e) {
    throw FormatError(path + ": malformed training metadata (" + e.what() + ")");
  }
  if (!m.samples) throw FormatError(path + ": the checkpoint has no encoder samples");
  // Options that change the trajectory must match (a mismatch is a user error, not a corrupt file).
  auto same = [&](const char* key, const Json& now, const char* option) {
    if (j.at(key) != now)
      throw ParameterError(path + ": " + option + " " + now.dump() + " differs from the checkpoint's " + j.at(key).dump() +
                       " (resume with the same options, or start a new {checkpointDir})");
  };
  same("seed", o_.seed, "{seed}");
  same("batch", o_.batch, "{batch}");
  same("encoder_samples", o_.encoderSamples, "{encoderSamples}");
  same("decoder_points", o_.decoderPoints, "{decoderPoints}");
  same("lr", o_.learningRate, "{learningRate}");
  same("warmup", o_.warmup, "{warmup}");
  same("lr_half_life", o_.lrHalfLife, "{lrHalfLife}");
  same("weight_decay", o_.weightDecay, "{weightDecay}");
  if (j.value("vary_sampling", false) != o_.varySampling)  // absent in checkpoints from before the option: off
    throw ParameterError(path + ": the checkpoint was trained " + (o_.varySampling ? "without" : "with") +
                     " {varySampling} (resume with the same options, or start a new {checkpointDir})");
  const std::string loss = o_.distanceLoss ? "distance" : "squared";
  if (j.value("loss", std::string("squared")) != loss)  // absent in checkpoints from before the option: squared
    throw ParameterError(path + ": the checkpoint was trained with {loss} " + j.value("loss", std::string("squared")) +
                     ", not " + loss + " (resume with the same options, or start a new {checkpointDir})");
  if (j.at("store") != storeFingerprint_)
    throw ValueError(path + ": the checkpoint was trained on a different store than " + o_.data);
  const size_t P = m.params.values.size();
  auto tensor = [&](const char* name, std::vector<float>& dst) {
    const io::StTensor* t = f.find(name);
    if (!t || t->dtype != io::DType::F32 || t->elementCount() != int64_t(P))
      throw FormatError(path + ": tensor '" + name + "' is missing or has the wrong shape");
    dst = t->as<float>();
  };
  std::vector<float> mm, vv;
  tensor("training.adam_m", mm);
  tensor("training.adam_v", vv);
  if (f.find("training.best")) tensor("training.best", best_);
  if (const io::StTensor* h = f.find("training.history")) {
    if (h->dtype != io::DType::F64 || h->shape.size() != 2 || h->shape[1] != 3)
      throw FormatError(path + ": tensor 'training.history' has the wrong shape");
    const std::vector<double> v = h->as<double>();
    history_.clear();
    for (size_t i = 0; i + 2 < v.size(); i += 3) history_.push_back({v[i], v[i + 1], v[i + 2]});
  }
  if (j.value("augment_blend", 0.0) != o_.augmentBlend)  // absent in checkpoints from before the option: off
    throw ParameterError(path + ": {augmentBlend} " + Json(o_.augmentBlend).dump() + " differs from the checkpoint's " +
                     Json(j.value("augment_blend", 0.0)).dump() +
                     " (resume with the same options, or start a new {checkpointDir})");
  if (j.value("expression_delta", 0.0) != o_.expressionDelta)  // absent in checkpoints from before the option: off
    throw ParameterError(path + ": {expressionDelta} " + Json(o_.expressionDelta).dump() + " differs from the checkpoint's " +
                     Json(j.value("expression_delta", 0.0)).dump() +
                     " (resume with the same options, or start a new {checkpointDir})");
  if (j.value("code_table", false) != o_.codeTable)  // absent in checkpoints from before the option: off
    throw ParameterError(path + ": the checkpoint was trained " + (o_.codeTable ? "without" : "with") +
                     " {codeTable} (resume with the same options, or start a new {checkpointDir})");
  if (o_.codeTable) {
    same("code_lr", o_.codeLr, "{codeLr}");
    const Index rows = Index(o_.disentangle ? subjects_.size() : train_.size());
    const Index cols = o_.disentangle ? Index(m.config().identityCodeSize) : Index(m.config().codeSize);
    const io::StTensor* t = f.find("training.code_table");
    if (!t || t->dtype != io::DType::F32 || t->shape != std::vector<int64_t>{rows, cols})
      throw FormatError(path + ": tensor 'training.code_table' is missing or is not " + std::to_string(rows) + " x " +
                        std::to_string(cols));
    std::vector<float> codes, cm, cv;
    auto moments = [&](const char* name, std::vector<float>& dst) {
      const io::StTensor* x = f.find(name);
      if (!x || x->dtype != io::DType::F32 || x->elementCount() != rows * cols)
        throw FormatError(path + ": tensor '" + name + "' is missing or has the wrong shape");
      dst = x->as<float>();
    };
    codes = t->as<float>();
    moments("training.code_adam_m", cm);
    moments("training.code_adam_v", cv);
    table_ = Eigen::Map<const Mat<float>>(codes.data(), rows, cols);
    tableAdam_ = Adam<float>(size_t(rows * cols));
    tableAdam_.m = cm;
    tableAdam_.v = cv;
    tableAdam_.steps = j.at("code_adam_steps").get<long>();
  }
  model_ = std::move(m);
  newOptimiser();
  adam_->firstMoment() = mm;
  adam_->secondMoment() = vv;
  adam_->setSteps(j.at("adam_steps").get<long>());
  startStep_ = done_ = nextStep_ = j.at("step").get<long>();
  bestVal_ = j.at("best_val_mm").get<double>();
  sinceBest_ = j.at("validations_since_best").get<long>();
}

std::shared_ptr<CheckpointState> Trainer::snapshot() const {
  auto s = std::make_shared<CheckpointState>();
  s->step = done_;
  s->params.assign(model_.params.data(), model_.params.data() + model_.params.values.size());
  s->m = adam_->firstMoment();
  s->v = adam_->secondMoment();
  s->adamSteps = adam_->steps();
  s->table.assign(table_.data(), table_.data() + table_.size());
  s->tableM = tableAdam_.m;
  s->tableV = tableAdam_.v;
  s->tableSteps = tableAdam_.steps;
  s->best = best_;
  s->bestVal = bestVal_;
  s->sinceBest = sinceBest_;
  s->history = history_;
  return s;
}

void Trainer::writeCheckpoint(const CheckpointState& s) const {
  io::Model m;
  m.params = Parameters<float>(model_.params.layout);
  std::copy(s.params.begin(), s.params.end(), m.params.data());
  m.canonical = model_.canonical;
  m.samples = model_.samples;
  m.expressionNames = model_.expressionNames;
  m.linear = model_.linear;
  io::SafetensorsFile f = io::modelToSafetensors(m);
  f.metadata["training"] = trainingMeta(s).dump();
  const int64_t P = int64_t(s.params.size());
  f.add("training.adam_m", io::DType::F32, {P}, s.m.data());
  f.add("training.adam_v", io::DType::F32, {P}, s.v.data());
  if (!s.best.empty()) f.add("training.best", io::DType::F32, {P}, s.best.data());
  if (!s.table.empty()) {
    const int64_t cols = int64_t(tableColumns()), rows = int64_t(s.table.size()) / cols;
    f.add("training.code_table", io::DType::F32, {rows, cols}, s.table.data());
    f.add("training.code_adam_m", io::DType::F32, {rows * cols}, s.tableM.data());
    f.add("training.code_adam_v", io::DType::F32, {rows * cols}, s.tableV.data());
  }
  std::vector<double> h;
  for (const HistoryRow& r : s.history) h.insert(h.end(), {r.step, r.loss, r.valMm});
  if (!h.empty()) f.add("training.history", io::DType::F64, {int64_t(s.history.size()), 3}, h.data());
  char name[32];
  std::snprintf(name, sizeof name, "step-%08ld.safetensors", s.step);
  io::writeSafetensors((fs::path(o_.checkpointDir) / name).string(), f);
  const auto all = listCheckpoints(o_.checkpointDir);
  for (size_t i = size_t(o_.keep); i < all.size(); ++i) {
    std::error_code ec;
    fs::remove(all[i].second, ec);
  }
}

double Trainer::learningRate(long step) const {
  const double warm = o_.warmup > 0 ? std::min(1.0, double(step + 1) / double(o_.warmup)) : 1.0;
  return o_.learningRate * warm * std::exp2(-double(step) / o_.lrHalfLife);
}

bool Trainer::nextPlan(Plan& p) {
  if (ranks_ > 1) {  // the ranks stop together, at a step the trainer decides (stopBeforeStep)
    if (collectiveStop_ || earlyStopped_ || nextStep_ >= o_.steps) return false;
  } else {
    if (o_.stop && o_.stop->load()) stopRequested_ = true;
    if (o_.timeLimit > 0 && seconds(start_) >= o_.timeLimit) timeUp_ = true;
    if (stopRequested_ || timeUp_ || earlyStopped_ || nextStep_ >= o_.steps) return false;
  }
  p.step = nextStep_++;
  if (o_.disentangle) {  // subjects in a fresh order per epoch, two of each one's scans per group
    const size_t n = subjects_.size(), groups = size_t(o_.batch) / kScansPerSubject;
    for (size_t i = 0; i < groups; ++i) {
      const uint64_t g = uint64_t(p.step) * groups + i;
      const long epoch = long(g / n);
      if (epoch != epochCached_) {
        epochOrder_.resize(n);
        std::iota(epochOrder_.begin(), epochOrder_.end(), size_t(0));
        Rng r(mixSeed(o_.seed, 0x5ca7 + uint64_t(epoch)));
        shuffle(epochOrder_, r);
        epochCached_ = epoch;
      }
      std::vector<size_t> own = subjects_[epochOrder_[g % n]];
      Rng r(mixSeed(o_.seed, 0x5b1ec7 + g));
      const size_t take = std::min(kScansPerSubject, own.size());
      partialShuffle(own, take, r);  // `take` distinct scans
      for (size_t k = 0; k < take; ++k) {
        p.scans.push_back(own[k]);
        p.visits.push_back(epoch);
      }
      p.groups.push_back(take);
    }
    return true;
  }
  const size_t n = train_.size();
  for (long i = 0; i < o_.batch; ++i) {
    const uint64_t g = uint64_t(p.step) * uint64_t(o_.batch) + uint64_t(i);
    const long epoch = long(g / n);
    if (epoch != epochCached_) {  // a fresh order per epoch (Fisher-Yates, seeded by epoch)
      epochOrder_.resize(n);
      std::iota(epochOrder_.begin(), epochOrder_.end(), size_t(0));
      Rng r(mixSeed(o_.seed, 0x5ca7 + uint64_t(epoch)));
      shuffle(epochOrder_, r);
      epochCached_ = epoch;
    }
    p.scans.push_back(train_[epochOrder_[g % n]]);
    p.visits.push_back(epoch);
  }
  return true;
}

void Trainer::encoderTargets(size_t scan, Mat<float>& offsets, const Mat<float>* whole) const {
  const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
  if (!d.interpolated) {  // the first rows: one contiguous read, as many bytes as a kept copy
    offsets.resize(d.encoderPositions.rows(), 3);
    if (whole)
      offsets = whole->topRows(d.encoderPositions.rows());
    else
      store_.readRows(scan, 0, d.encoderPositions.rows(), offsets.data());
    return;
  }
  {
    const std::lock_guard<std::mutex> lock(targetMutex_);
    if (const std::shared_ptr<const Mat<float>>& kept = targetOf_[scan]) {
      offsets = *kept;
      return;
    }
  }
  // The needed rows: from the whole scan when the caller has it, else read block
  // by block, each block from its first needed row to its last (bounded memory,
  // contiguous reads).
  Mat<float> gathered(Index(d.needRows.size()), 3);
  if (whole) {
    for (size_t k = 0; k < d.needRows.size(); ++k) gathered.row(Index(k)) = whole->row(d.needRows[k]);
  } else {
    constexpr Index kBlock = 65536;
    Mat<float> block;
    for (size_t k = 0; k < d.needRows.size();) {
      const Index first = d.needRows[k], blockEnd = (first / kBlock + 1) * kBlock;
      size_t e = k;
      while (e < d.needRows.size() && d.needRows[e] < blockEnd) ++e;
      const Index count = d.needRows[e - 1] - first + 1;
      block.resize(count, 3);
      store_.readRows(scan, first, count, block.data());
      for (; k < e; ++k) gathered.row(Index(k)) = block.row(d.needRows[k] - first);
    }
  }
  const Index S = Index(d.corner.size());
  offsets.resize(S, 3);
  for (Index s = 0; s < S; ++s) {
    const auto& c = d.corner[size_t(s)];
    for (int j = 0; j < 3; ++j)
      offsets(s, j) = d.bary(s, 0) * gathered(c[0], j) + d.bary(s, 1) * gathered(c[1], j) +
                      d.bary(s, 2) * gathered(c[2], j);
  }
  const size_t bytes = size_t(offsets.size()) * sizeof(float);
  const std::lock_guard<std::mutex> lock(targetMutex_);
  if (!targetOf_[scan] && targetBytes_ + bytes <= targetBudget_) {
    targetOf_[scan] = std::make_shared<const Mat<float>>(offsets);
    targetBytes_ += bytes;
  }
}

Batch Trainer::assemble(const Plan& p) const {
  Batch b;
  b.step = p.step;
  b.scans = p.scans;
  b.groups = p.groups;
  if (o_.disentangle) {
    b.blendweights.resize(Index(p.scans.size()), model_.config().expressionInputs);
    for (size_t i = 0; i < p.scans.size(); ++i) b.blendweights.row(Index(i)) = blendweightsOf(p.scans[i]);
  }
  b.shapes.resize(p.scans.size());
  b.blendPartner.assign(p.scans.size(), -1);
  b.blendAngle.assign(p.scans.size(), 0.0);
  b.encoderWindow.assign(p.scans.size(), std::nullopt);
  b.decoderWindow.assign(p.scans.size(), RowWindow{});
  b.decoderSurface.assign(p.scans.size(), {});
  if (linRows_)
    for (size_t scan : p.scans) b.linear.push_back(linCode_[scan]);
  // --expression-delta: the term compares the decoded change between a subject's scans point by
  // point, so a group's scans of one topology share their decoder points: the first one draws
  // --decoder-points for each of them (as many distinct points per subject as without the term),
  // and every one of them is decoded at all of these
  std::vector<size_t> pointsOf(p.scans.size());
  std::iota(pointsOf.begin(), pointsOf.end(), size_t(0));
  std::vector<long> sharers(p.scans.size(), 1);
  b.sharedPoints.assign(p.groups.size(), 0);
  if (o_.disentangle && o_.expressionDelta > 0)
    for (size_t g = 0, first = 0; g < p.groups.size(); first += p.groups[g], ++g) {
      const size_t end = first + p.groups[g];
      const int t = store_.scans()[p.scans[first]].topology;
      if (!std::all_of(p.scans.begin() + long(first), p.scans.begin() + long(end),
                       [&](size_t scan) { return store_.scans()[scan].topology == t; }))
        continue;
      b.sharedPoints[g] = 1;
      for (size_t k = first + 1; k < end; ++k) pointsOf[k] = first;
      sharers[first] = long(p.groups[g]);
    }
  // under MPI this rank reads only its own gradient groups' shapes; the others stay empty
  const dist::Share own = layout(p.groups, p.scans.size()).shapes();
  for (size_t i = own.begin; i < own.end; ++i) {
    const size_t scan = p.scans[i];
    const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
    ShapeSample<float>& s = b.shapes[i];
    // --vary-sampling: per scan and step, a coin for each of the encoder (the fixed samples, or a
    // random vertex window: another density) and the decoder (a vertex window, or area-uniform points)
    Rng coin(mixSeed(mixSeed(o_.seed, 0x7a51), uint64_t(p.step) * 4096 + i));
    const bool encoderOnVertices = o_.varySampling && (coin.next() & 1);
    const bool decoderOnSurface = o_.varySampling && (coin.next() & 1);
    if (encoderOnVertices) {
      b.encoderWindow[i] = decoderWindow(mixSeed(o_.seed, 0xe4c0), scan, p.visits[i], long(d.rows),
                                         long(d.encoderPositions.rows()));
      readWindow(scan, d, *b.encoderWindow[i], s.encoderPositions, s.encoderOffsets);
    } else {
      s.encoderPositions = d.encoderPositions;
      encoderTargets(scan, s.encoderOffsets);
    }
    const size_t from = pointsOf[i];
    if (from != i ? !b.decoderSurface[from].empty() : decoderOnSurface) {  // the scan read whole, interpolated
      const std::vector<SurfacePoint>& pts = b.decoderSurface[i] =
          from != i ? b.decoderSurface[from]
                    : surfacePoints(d, std::min<Index>(o_.decoderPoints * sharers[i], d.rows), coin);
      Mat<float> whole(d.rows, 3);
      store_.readRows(scan, 0, d.rows, whole.data());
      s.decoderPositions = interpolateAt(d.canonicalRows, pts);
      s.decoderOffsets = interpolateAt(whole, pts);
    } else {
      b.decoderWindow[i] = from != i ? b.decoderWindow[from]
                                     : decoderWindow(o_.seed, scan, p.visits[i], long(d.rows),
                                                     o_.decoderPoints * sharers[i]);
      readWindow(scan, d, b.decoderWindow[i], s.decoderPositions, s.decoderOffsets);
    }
    if (o_.augmentBlend > 0 && !o_.disentangle && d.trainScans.size() > 1) blend(p.step, i, scan, d, b);
  }
  if (o_.augmentBlend > 0 && o_.disentangle)
    for (size_t g = 0, first = 0; g < p.groups.size(); first += p.groups[g], ++g)
      if (first >= own.begin && first < own.end) blendGroup(p.step, g, first, p.groups[g], b);
  if (linRows_)  // format 2: the network learns what the shape's linear part leaves
    for (size_t i = own.begin; i < own.end; ++i) {
      const TopologyData& d = topo_[size_t(store_.scans()[p.scans[i]].topology)];
      ShapeSample<float>& s = b.shapes[i];
      const Mat<float> a = b.linear[i];
      auto windowAt = [](const RowWindow& w, Index rows) {
        std::vector<SurfacePoint> at;
        for (Index k = 0; k < w.count; ++k) at.push_back(SurfacePoint::atVertex((w.begin + k) % rows));
        return at;
      };
      s.encoderOffsets -= linearOffsets(
          *linRows_, b.encoderWindow[i] ? windowAt(*b.encoderWindow[i], d.rows) : d.encoderAt, a);
      s.decoderOffsets -= linearOffsets(
          *linRows_, !b.decoderSurface[i].empty() ? b.decoderSurface[i] : windowAt(b.decoderWindow[i], d.rows), a);
    }
  if (o_.inspectBatch)
    o_.inspectBatch(
        BatchView{b.step, b.scans, b.groups, b.shapes, b.blendweights, b.blendPartner, b.blendAngle, b.decoderSurface});
  return b;
}

void Trainer::blend(long step, size_t i, size_t scan, const TopologyData& d, Batch& b) const {
  Rng r(mixSeed(mixSeed(o_.seed, 0xb1e4d), uint64_t(step) * 4096 + i));
  if (!(r.uniform() < o_.augmentBlend)) return;
  const size_t n = d.trainScans.size();
  size_t partner = d.trainScans[size_t(r.next() % uint64_t(n - 1))];
  if (partner == scan) partner = d.trainScans[n - 1];  // n - 1 draws over the others: never the scan itself
  mix(i, partner, r.uniform() * 1.5707963267948966, d, b);
}

void Trainer::blendGroup(long step, size_t g, size_t first, size_t n, Batch& b) const {
  Rng r(mixSeed(mixSeed(o_.seed, 0xb1e4d6), uint64_t(step) * 4096 + g));
  if (n == 0 || !(r.uniform() < o_.augmentBlend)) return;
  const int t = store_.scans()[b.scans[first]].topology;
  for (size_t k = first; k < first + n; ++k)
    if (store_.scans()[b.scans[k]].topology != t) return;  // a subject across topologies: left as it is
  const TopologyData& d = topo_[size_t(t)];
  const std::vector<size_t>& candidates = d.blendSubjects;
  const long own = subjectOf_[b.scans[first]];
  const auto at = std::find(candidates.begin(), candidates.end(), size_t(own));
  const size_t others = candidates.size() - (at != candidates.end() ? 1 : 0);
  if (others == 0) return;
  size_t pick = size_t(r.next() % uint64_t(others));  // over the other subjects: never the group's own
  if (at != candidates.end() && pick >= size_t(at - candidates.begin())) ++pick;
  std::vector<size_t> partners = subjects_[candidates[pick]];
  const double angle = r.uniform() * 1.5707963267948966;
  partialShuffle(partners, n, r);  // distinct scans of the partner while it has them
  for (size_t k = 0; k < n; ++k) mix(first + k, partners[k % partners.size()], angle, d, b);
}

namespace {
/// The rows of a window (it wraps around the end) of a row-ordered matrix.
Mat<float> windowRows(const Mat<float>& rows, const RowWindow& w) {
  const Index first = std::min<Index>(w.count, rows.rows() - w.begin);  // up to the wrap
  Mat<float> out(w.count, rows.cols());
  out.topRows(first) = rows.middleRows(w.begin, first);
  if (w.count > first) out.bottomRows(w.count - first) = rows.topRows(w.count - first);
  return out;
}
}  // namespace

void Trainer::mix(size_t i, size_t partner, double t, const TopologyData& d, Batch& b) const {
  ShapeSample<float>& s = b.shapes[i];
  const float c = float(std::cos(t)), sn = float(std::sin(t)), m = 1.0f - c - sn;
  Mat<float> other, positions;
  if (const std::optional<RowWindow>& e = b.encoderWindow[i]) {
    readWindow(partner, d, *e, positions, other);
    s.encoderOffsets = m * windowRows(d.meanRows, *e) + c * s.encoderOffsets + sn * other;
  } else {
    encoderTargets(partner, other);
    s.encoderOffsets = m * d.meanEncoder + c * s.encoderOffsets + sn * other;
  }
  if (const std::vector<SurfacePoint>& pts = b.decoderSurface[i]; !pts.empty()) {
    Mat<float> whole(d.rows, 3);
    store_.readRows(partner, 0, d.rows, whole.data());
    s.decoderOffsets = m * interpolateAt(d.meanRows, pts) + c * s.decoderOffsets + sn * interpolateAt(whole, pts);
  } else {
    readWindow(partner, d, b.decoderWindow[i], positions, other);
    s.decoderOffsets = m * windowRows(d.meanRows, b.decoderWindow[i]) + c * s.decoderOffsets + sn * other;
  }
  if (o_.disentangle) {
    const RowVec<float> own = b.blendweights.row(Index(i));
    b.blendweights.row(Index(i)) = m * d.meanBlendweights + c * own + sn * blendweightsOf(partner);
  }
  if (linRows_) b.linear[i] = m * linMeanCode_ + c * b.linear[i] + sn * linCode_[partner];  // the fit is linear
  b.blendPartner[i] = long(partner);
  b.blendAngle[i] = t;
}

void Trainer::readWindow(size_t scan, const TopologyData& d, const RowWindow& w, Mat<float>& positions,
                         Mat<float>& offsets) const {
  offsets.resize(w.count, 3);
  const Index first = std::min<Index>(w.count, d.rows - w.begin);  // up to the wrap
  store_.readRows(scan, w.begin, first, offsets.data());
  if (w.count > first) store_.readRows(scan, 0, w.count - first, offsets.data() + 3 * first);
  positions = windowRows(d.canonicalRows, w);
}

std::vector<SurfacePoint> Trainer::surfacePoints(const TopologyData& d, Index n, Rng& rng) const {
  std::vector<SurfacePoint> points(static_cast<size_t>(n));
  for (SurfacePoint& p : points) {
    int32_t f = 0;
    double w[3];
    d.surface->sample(rng, f, w);
    const auto& c = d.rowFaces[size_t(f)];
    p = {{c[0], c[1], c[2]}, {float(w[0]), float(w[1]), float(w[2])}};
  }
  return points;
}

long Trainer::automaticValEvery() const {
  constexpr long kEvery = 100;
  constexpr double kShare = 0.1;  // a validation's arithmetic against the steps' between
  const ModelConfig& c = model_.config();
  double val = 0;
  for (size_t scan : val_) {
    const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
    val += encoderForwardFlops(c, d.encoderPositions.rows()) + decoderForwardFlops(c, d.rows);
  }
  const TopologyData& d0 = topo_[0];  // a step's points as on the canonical topology (mixed stores: an estimate)
  const double step = 3.0 * double(o_.batch) *
                      (encoderForwardFlops(c, Index(model_.samples->face.size())) +
                       decoderForwardFlops(c, std::min<Index>(Index(o_.decoderPoints), d0.rows)));
  if (!(step > 0)) return kEvery;
  const double steps = val / (kShare * step);
  return std::max(kEvery, long(std::ceil(steps / double(kEvery))) * kEvery);
}

double Trainer::validate(const std::vector<size_t>& scans) {
  // Per scan: the sum of its per-vertex distances and its vertex count. Under MPI each rank
  // takes a consecutive share of the scans; the sums are added in scan order either way.
  const auto t0 = Clock::now();
  std::vector<double> part;
  Mat<float> enc, all;
  const dist::Share mine = dist::shareOf(scans.size(), rank_, ranks_);
  const auto diverged = [&] {  // the scans are finite (the store is checked): the weights are not usable
    return ParameterError("training diverged by step " + std::to_string(done_) +
                          " (the validation's codes or offsets are not finite): lower {learningRate}");
  };
  try {
    for (size_t k = mine.begin; k < mine.end; ++k) {
      const size_t scan = scans[k];
      const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
      all.resize(d.rows, 3);
      store_.readRows(scan, 0, d.rows, all.data());  // once: the encoder's targets and the reference
      encoderTargets(scan, enc, &all);
      const RowVec<float> z = linRows_ ? linearCode(scan, all, enc) : validationCode(scan, enc);
      Mat<float> dec = decode(model_.params, DecoderCodes<float>::global(z), d.canonicalRows, chunk_, &ws_);
      if (linRows_)
        dec += linearOffsets(*linRows_, d.rowAt, Mat<float>(z.head(model_.config().linearCodeSize)));
      part.push_back(double((dec - all).rowwise().norm().cast<double>().sum()));
      part.push_back(double(d.rows));
      if (!std::isfinite(part[part.size() - 2])) throw diverged();
    }
  } catch (const NonFiniteError&) {
    throw diverged();
  }
  if (ranks_ > 1) part = dist::allgatherv(part);
  double sum = 0, count = 0;
  for (size_t k = 0; k + 1 < part.size(); k += 2) {
    sum += part[k];
    count += part[k + 1];
  }
  validationSeconds_ += seconds(t0);
  return sum / count * millimetresPerUnit(store_.units());
}

RowVec<float> Trainer::blendweightsOf(size_t scan) const {
  const std::vector<std::string>& names = model_.expressionNames;
  RowVec<float> e = RowVec<float>::Zero(Index(names.size()));
  for (const auto& [name, value] : store_.scans()[scan].blendweights) {
    const auto it = std::lower_bound(names.begin(), names.end(), name);
    if (it == names.end() || *it != name)
      throw ValueError(o_.data + ": " + store_.scans()[scan].path + " has blend weight '" + name +
                       "', which the model does not know");
    e[Index(it - names.begin())] = float(value);
  }
  return e;
}

RowVec<float> Trainer::validationCode(size_t scan, const Mat<float>& enc) {
  const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
  RowVec<float> z = encode(model_.params, d.encoderPositions, enc, chunk_, &ws_);
  if (!o_.disentangle) return z;
  const ModelConfig& c = model_.config();
  return disentangledCode(model_.params, RowVec<float>(z.head(c.identityCodeSize)), blendweightsOf(scan));
}

std::optional<io::CodeDistribution> Trainer::codeDistribution() {
  constexpr size_t kDistributionScans = 1024;
  const size_t n = std::min(train_.size(), kDistributionScans);
  if (n < 2) return std::nullopt;
  Mat<double> codes(Index(n), model_.config().codeSize);
  Mat<float> enc;
  for (size_t i = 0; i < n; ++i) {
    const size_t scan = train_[i * train_.size() / n];
    const TopologyData& d = topo_[size_t(store_.scans()[scan].topology)];
    if (linRows_ && model_.config().linearCodeSize == model_.config().codeSize && scan < linCode_.size() &&
        linCode_[scan].size() > 0) {  // the code is the basis' coefficients: setUpLinear's fit of these rows
      codes.row(Index(i)) = linCode_[scan].cast<double>();
      continue;
    }
    if (linRows_) {
      Mat<float> all(d.rows, 3);
      store_.readRows(scan, 0, d.rows, all.data());
      encoderTargets(scan, enc, &all);
      codes.row(Index(i)) = linearCode(scan, all, enc).cast<double>();
      continue;
    }
    encoderTargets(scan, enc);
    codes.row(Index(i)) = encode(model_.params, d.encoderPositions, enc, chunk_, &ws_).cast<double>();
  }
  if (!codes.allFinite()) return std::nullopt;
  return fitCodeDistribution(codes);
}

StepReport Trainer::trainStep(Batch&& b) {
  StepReport r;
  r.step = b.step + 1;
  if (stopBeforeStep()) {
    r.skipped = true;  // in flight when the run was told to stop: not trained
    return r;
  }
  // A step's units (scans; subjects when disentangled) fall into gradient groups
  // of consecutive units. Each group's gradient is accumulated serially in its own
  // buffer and workspace (plain and linear-basis training: one batched engine call
  // over the group's shapes, per-token layers over all their tokens at once,
  // attention per scan), the groups in parallel (under --memory-limit, where they do
  // not fit at once, one after another on one workspace: the same values), and the
  // groups' gradients are summed in group order. Under MPI each rank computes its own
  // run of groups and the sum keeps that order (dist::foldInGroupOrder). Either way
  // the arithmetic is the same whatever the thread or rank count. Without
  // --gradient-groups, one process takes automaticGroups(); a step of one group is one
  // call over every shape, or (--memory-limit, callScans_) calls of a few in turn.
  const float w = 1.0f / float(b.shapes.size());
  const StepLayout lay = layout(b.groups, b.shapes.size());
  const std::vector<size_t>& unitFirst = lay.unitFirst;
  const size_t units = lay.units, local = lay.mine.end - lay.mine.begin;
  const bool batched = batchedSteps();
  while (groupGrad_.size() < local) groupGrad_.emplace_back(model_.params.layout);
  while (groupWs_.size() < local) groupWs_.emplace_back();
  std::vector<double> groupLoss(local, 0.0);
  const Index tc = o_.codeTable ? table_.cols() : 0;
  Mat<float> unitTableGrad = Mat<float>::Zero(o_.codeTable ? Index(units) : 0, tc);  // per unit: d/d(its table row)
  const auto group = [&](size_t k) {
    const size_t g = lay.mine.begin + k;
    Parameters<float>& grad = groupGrad_[k];
    Workspace<float>& ws = groupWs_[groupsInTurn_ ? 0 : k];
    std::fill(grad.values.begin(), grad.values.end(), 0.0f);
    if (batched) {
      const size_t first = lay.shapeBegin(g), end = lay.shapeBegin(g + 1);
      if (first == 0 && end == b.shapes.size() && callScans_ == 0) {  // one group: every shape, as it is
        groupLoss[k] = double(batchLossAndGradient(model_.params, b.shapes, grad, w, chunk_, &ws, lossKind_,
                                                   linRows_ ? &b.linear : nullptr)) *
                       double(w);
        return;
      }
      // the group's shapes in one call, or (--memory-limit) in calls of callScans_ in turn
      const size_t per = callScans_ > 0 ? callScans_ : end - first;
      for (size_t at = first; at < end; at += per) {
        const size_t to = std::min(end, at + per);
        std::vector<ShapeSample<float>> part(std::make_move_iterator(b.shapes.begin() + long(at)),
                                             std::make_move_iterator(b.shapes.begin() + long(to)));
        std::vector<RowVec<float>> lin;
        if (linRows_) lin.assign(b.linear.begin() + long(at), b.linear.begin() + long(to));
        groupLoss[k] += double(batchLossAndGradient(model_.params, part, grad, w, chunk_, &ws, lossKind_,
                                                    linRows_ ? &lin : nullptr)) *
                        double(w);
      }
      return;
    }
    for (size_t u = lay.unitBegin(g); u < lay.unitBegin(g + 1); ++u) {
      const size_t first = unitFirst[u], n = unitFirst[u + 1] - first;
      if (o_.disentangle) {  // per subject: the shared identity, the blend weights' expression code
        const std::vector<ShapeSample<float>> group(b.shapes.begin() + long(first), b.shapes.begin() + long(first + n));
        RowVec<float> identity, identityGrad;
        if (o_.codeTable) {
          identity = table_.row(tableRow_[b.scans[first]]);
          identityGrad = RowVec<float>::Zero(tc);
        }
        DisentangledTerms<float> terms;
        terms.expressionWeight = kExpressionWeight;
        terms.loss = lossKind_;
        if (o_.codeTable) {
          terms.tableIdentity = &identity;
          terms.tableGrad = &identityGrad;
        }
        if (b.sharedPoints[u]) terms.deltaWeight = float(o_.expressionDelta);
        const DisentangledLoss<float> l = disentangledLossAndGradient(
            model_.params, group, Mat<float>(b.blendweights.middleRows(Index(first), Index(n))), grad, w, terms, chunk_,
            &ws);
        groupLoss[k] += double(l.reconstruction) * w;  // reported like plain training's loss
        if (o_.codeTable) unitTableGrad.row(Index(u)) = identityGrad;
      } else {  // code table: the decoder on the scan's table code, the encoder estimating it
        const RowVec<float> code = table_.row(tableRow_[b.scans[first]]);
        RowVec<float> codeGrad = RowVec<float>::Zero(tc);
        const TableLoss<float> l = tableLossAndGradient(model_.params, b.shapes[first], code, grad, codeGrad, w,
                                                        TableTerms<float>{kTableEncoderWeight, lossKind_}, chunk_,
                                                        &ws);
        groupLoss[k] += double(l.reconstruction) * w;
        unitTableGrad.row(Index(u)) = codeGrad;
      }
    }
  };
  try {
    if (groupsInTurn_)  // --memory-limit: one workspace, the groups one after another (the same values)
      for (size_t k = 0; k < local; ++k) group(k);
    else
      tbb::parallel_for(size_t(0), local, group);
  } catch (const NonFiniteError&) {  // the inputs are checked finite: the weights made a code or attention that is not
    throw ParameterError("training diverged at step " + std::to_string(r.step) +
                         " (non-finite codes or activations): lower {learningRate}");
  }
  double loss = 0;
  const size_t P = grad_.values.size();
  std::atomic<bool> finite{true};
  dist::Share slice{0, P};     // the parameters this rank updates
  uint32_t stopBits = 0;       // under MPI: any rank's stop request (1) or time limit (2)
  if (ranks_ > 1) {  // every rank's groups, summed in group order; this rank gets its slice
    std::vector<const float*> mine;
    for (size_t k = 0; k < local; ++k) mine.push_back(groupGrad_[k].values.data());
    const std::vector<long> groupsOf = dist::shareSizes(lay.groups);
    slice = dist::foldInGroupOrder(mine, P, groupsOf, grad_.values.data());
    const bool sliceFinite = dist::allFinite(grad_.values.data(), slice.begin, slice.end);
    // one gather: each rank's group losses, then its flags (a non-finite slice, a stop
    // request, the time limit), so that every rank takes the same decisions
    std::vector<double> sent = groupLoss;
    sent.push_back(double((sliceFinite ? 0u : 4u) | (o_.stop && o_.stop->load() ? 1u : 0u) |
                          (o_.timeLimit > 0 && seconds(start_) >= o_.timeLimit ? 2u : 0u)));
    const std::vector<double> got = dist::allgatherv(sent);
    size_t at = 0;
    uint32_t flags = 0;
    for (int q = 0; q < ranks_; ++q) {
      for (long g = 0; g < groupsOf[size_t(q)]; ++g) loss += got[at++];
      flags |= uint32_t(got[at++]);
    }
    finite = (flags & 4u) == 0;
    stopBits = flags & 3u;
    if (o_.codeTable) {  // the table rows' gradients of every rank's units, in unit order (rows are contiguous)
      const size_t u0 = lay.unitBegin(lay.mine.begin), u1 = lay.unitBegin(lay.mine.end);
      const std::vector<float> all = dist::allgatherv(
          std::vector<float>(unitTableGrad.data() + u0 * size_t(tc), unitTableGrad.data() + u1 * size_t(tc)));
      std::copy(all.begin(), all.end(), unitTableGrad.data());
    }
  } else {
    for (const double l : groupLoss) loss += l;
    std::vector<const float*> groups;
    for (size_t k = 0; k < local; ++k) groups.push_back(groupGrad_[k].values.data());
    tbb::parallel_for(tbb::blocked_range<size_t>(0, P, 16384), [&](const tbb::blocked_range<size_t>& r) {
      if (!dist::addGroupsInOrder(groups, r.begin(), r.end(), grad_.values.data())) finite = false;
    });
  }
  if (!std::isfinite(loss) || !finite)
    throw ParameterError("training diverged at step " + std::to_string(r.step) + " (non-finite loss or gradient): lower {learningRate}");
  r.lr = learningRate(b.step);
  if (o_.codeTable) {  // the visited rows' gradients in unit order (a scan may recur across an epoch boundary)
    Mat<float> tableGrad = Mat<float>::Zero(table_.rows(), tc);
    for (size_t u = 0; u < units; ++u) {
      const long row = tableRow_[b.scans[unitFirst[u]]];
      tableGrad.row(row) += unitTableGrad.row(Index(u)) + (2 * kTablePrior * w) * table_.row(row);
    }
    if (!tableGrad.allFinite())
      throw ParameterError("training diverged at step " + std::to_string(r.step) +
                       " (non-finite code-table gradient): lower {codeLr}");
    tableAdam_.step(table_.data(), tableGrad.data(), r.lr * o_.codeLr / o_.learningRate);
  }
  if (ranks_ > 1) {  // a sharded AdamW: this rank's slice, then every rank's weights
    adam_->step(model_.params, grad_, r.lr, slice.begin, slice.end);
    dist::allgatherSlices(model_.params.data(), P);
  } else {
    adam_->step(model_.params, grad_, r.lr);
  }
  done_ = r.step;
  r.loss = lastLoss_ = loss;
  const bool validation = r.step == startStep_ + 1 || r.step % valEvery_ == 0 || r.step == o_.steps;
  if (validation) {
    const std::vector<size_t>& set = r.step == o_.steps ? valAll_ : val_;
    r.valMm = validate(set);
    r.valScans = long(set.size());
    if (bestVal_ < 0 || r.valMm < bestVal_) {
      bestVal_ = r.valMm;
      sinceBest_ = 0;
      if (o_.patience > 0) best_.assign(model_.params.data(), model_.params.data() + model_.params.values.size());
    } else if (++sinceBest_ >= o_.patience && o_.patience > 0) {
      earlyStopped_ = true;
    }
  }
  history_.push_back({double(r.step), r.loss, validation ? r.valMm : std::nan("")});
  r.elapsed = seconds(start_);
  r.stepsPerSecond = double(r.step - startStep_) / std::max(r.elapsed, 1e-9);
  if (!o_.checkpointDir.empty() && (r.step % o_.checkpointEvery == 0 || r.step == o_.steps || earlyStopped_)) {
    gatherMoments();  // all ranks
    if (rank_ == 0) r.checkpoint = snapshot();
  }
  if (stopBits != 0) {  // every rank saw the same bits: all stop before the next step
    stopRequested_ = (stopBits & 1u) != 0;
    timeUp_ = (stopBits & 2u) != 0;
    collectiveStop_ = true;
  }
  return r;
}

void Trainer::progress(const StepReport& r) {
  if (r.skipped || o_.quiet) return;
  if (r.valMm >= 0) lastVal_ = r.valMm;
  const bool important = r.valMm >= 0 || r.step == o_.steps;
  if (!tty_ && !important && r.elapsed - lastPrint_ < 10) return;
  lastPrint_ = r.elapsed;
  double eta = double(o_.steps - r.step) / std::max(r.stepsPerSecond, 1e-9);
  if (o_.timeLimit > 0) eta = std::min(eta, o_.timeLimit - r.elapsed);
  char val[64] = "";
  if (lastVal_ >= 0) std::snprintf(val, sizeof val, "  %s %.4f mm", valIsTrain_ ? "train-err" : "val", lastVal_);
  char line[256];
  std::snprintf(line, sizeof line, "step %ld/%ld  loss %.5f%s  lr %.2e  %.2f steps/s  ETA %s", r.step, o_.steps, r.loss,
                val, r.lr, r.stepsPerSecond, duration(eta).c_str());
  o_.report.show(important, "%s", line);
}

void Trainer::logJson(const StepReport& r) {
  if (r.skipped || !log_) return;
  Json j{{"step", r.step}, {"loss", r.loss}, {"lr", r.lr}, {"elapsed_s", r.elapsed}};
  if (r.valMm >= 0) {
    j["val_mm"] = r.valMm;
    j["val_scans"] = r.valScans;
    if (valIsTrain_) j["val_on_training_scans"] = true;
  }
  *log_ << j.dump() << '\n';
  log_->flush();
}

TrainResult Trainer::run() {
  start_ = Clock::now();
  char delta[128] = "";
  if (o_.expressionDelta > 0)
    std::snprintf(delta, sizeof delta, ", expression delta %g (a subject's scans share %ld points)",
                  o_.expressionDelta, o_.decoderPoints * long(kScansPerSubject));
  std::string groupsNote;
  if (groupedSteps() && o_.steps > 0) {
    groupsNote = ", " + std::to_string(std::min(stepUnits(), gradientGroups())) + " gradient groups";
    if (ranks_ > 1) groupsNote += " over " + std::to_string(ranks_) + " ranks";
  }
  if (groupsInTurn_ && !groupsNote.empty()) groupsNote += ", one after another (--memory-limit)";
  if (callScans_ > 0 && o_.steps > 0)
    groupsNote += ", " + std::to_string(callScans_) + (callScans_ == 1 ? " scan" : " scans") +
                  " through the engine at a time (--memory-limit)";
  valEvery_ = o_.valEvery > 0 ? o_.valEvery : automaticValEvery();
  if (!o_.quiet && o_.steps == 0)
    o_.report.say("train: no network steps: the model is its linear basis (%zu %s scans to validate)",
                 valAll_.size(), valIsTrain_ ? "training" : "validation");
  else if (!o_.quiet)
    o_.report.say("train: %zu training scans, %zu %s scans, %zu topologies; %ld scans x (%ld encoder + %ld decoder "
                 "points) per step, %s loss%s%s, %zu in flight%s; steps %ld..%ld, validated every %ld",
                 train_.size(), val_.size(), valIsTrain_ ? "training (no val split)" : "validation",
                 store_.topologies().size(), o_.batch, long(model_.samples->face.size()), o_.decoderPoints,
                 o_.distanceLoss ? "mean-distance" : "mean-squared",
                 o_.codeTable ? (o_.disentangle ? ", identity table" : ", code table") : "",
                 delta, inFlight_, groupsNote.c_str(),
                 startStep_ + 1, o_.steps, valEvery_);
  TrainResult res;
  StepReport last;
  StepGraphStats stats;
  if (startStep_ < o_.steps) {
    std::function<bool(Plan&)> next = [this](Plan& p) { return nextPlan(p); };
    std::function<Batch(const Plan&)> assembleFn = [this](const Plan& p) { return assemble(p); };
    std::function<StepReport(Batch&&)> consume = [this](Batch&& b) { return trainStep(std::move(b)); };
    std::vector<std::function<void(const StepReport&)>> sinks;
    sinks.push_back([this](const StepReport& r) { progress(r); });
    sinks.push_back([this](const StepReport& r) { logJson(r); });
    if (o_.onStep)
      sinks.push_back([this](const StepReport& r) {
        if (!r.skipped) o_.onStep({r.step, o_.steps, r.loss, r.lr, r.valMm, r.elapsed, r.stepsPerSecond});
      });
    if (!o_.checkpointDir.empty() && rank_ == 0)
      sinks.push_back([this](const StepReport& r) {
        if (!r.skipped && r.checkpoint) writeCheckpoint(*r.checkpoint);
      });
    sinks.push_back([&last](const StepReport& r) {
      if (!r.skipped) last = r;
    });
    stats = runStepGraph<Plan, Batch, StepReport>({inFlight_, 1}, next, assembleFn, consume, sinks);
  }
  res.steps = done_;
  res.finalLoss = lastLoss_;
  res.dataWaitFraction = stats.dataWaitFraction();
  res.maxInFlight = stats.maxInFlight;
  res.earlyStopped = earlyStopped_;
  res.storeBytesRead = store_.bytesRead();
  res.targetCacheBytes = targetBytes_;
  bool interrupted = stopRequested_ || (o_.stop && o_.stop->load());
  if (ranks_ > 1) {
    interrupted = dist::anyBits(interrupted ? 1u : 0u) != 0;  // all ranks, or none
    gatherMoments();  // for the last checkpoint
  }
  if (interrupted) {
    res.interrupted = true;
    if (rank_ == 0 && !o_.checkpointDir.empty() && done_ > startStep_ && (last.step != done_ || !last.checkpoint))
      writeCheckpoint(*snapshot());
    if (!o_.quiet)
      o_.report.say("train: interrupted after step %ld%s", done_,
                   o_.checkpointDir.empty() ? "" : ("; resume with --resume --checkpoint-dir " + o_.checkpointDir).c_str());
    return res;
  }
  // The last step's validation, unless it already ran (time limit, early stop, resume at the end).
  double finalVal = last.step == done_ && last.valMm >= 0 && last.valScans == long(valAll_.size()) ? last.valMm : -1;
  if (earlyStopped_ && !best_.empty()) {
    std::copy(best_.begin(), best_.end(), model_.params.data());
    finalVal = -1;  // validate the restored weights on the whole set
  }
  if (finalVal < 0) {
    finalVal = validate(valAll_);
    if (!history_.empty() && history_.back().step == double(done_))
      history_.back().valMm = finalVal;
    else
      history_.push_back({double(done_), lastLoss_, finalVal});
  }
  res.finalValMm = finalVal;
  res.storeBytesRead = store_.bytesRead();
  auto peakMiB = [] {
    struct rusage ru {};
    ::getrusage(RUSAGE_SELF, &ru);
    return double(ru.ru_maxrss) / 1024.0;
  };
  // the run's summary in the log, once the run's work is done (rank 0: the model written)
  auto logFinal = [&] {
    if (!log_) return;
    Json j{{"step", done_},
           {"loss", lastLoss_},
           {"val_mm", finalVal},
           {"val_scans", long(valAll_.size())},
           {"elapsed_s", seconds(start_)},
           {"final", true},
           {"data_wait_fraction", res.dataWaitFraction},
           {"max_in_flight", res.maxInFlight},
           {"store_read_mib", double(res.storeBytesRead) / 1048576.0},
           {"target_cache_mib", double(res.targetCacheBytes) / 1048576.0},
           {"peak_rss_mib", peakMiB()}};
    if (valIsTrain_) j["val_on_training_scans"] = true;
    if (earlyStopped_) j["restored_best"] = true;
    *log_ << j.dump() << '\n';
    log_->flush();
  };
  if (rank_ > 0) {  // rank 0 writes the checkpoint and the model
    logFinal();
    return res;
  }
  if (!o_.checkpointDir.empty() && (last.step != done_ || !last.checkpoint) && done_ > startStep_)
    writeCheckpoint(*snapshot());
  {
    const auto t0 = Clock::now();
    model_.codeDistribution = codeDistribution();
    if (!o_.quiet && model_.codeDistribution)
      o_.report.say("train: code distribution of %ld training scans for `sample` (%.1f s)",
                   model_.codeDistribution->count, seconds(t0));
  }
  if (o_.disentangle) {  // where the training subjects' expressions move the canonical topology
    const auto t0 = Clock::now();
    const io::StoreTopology& main = store_.topologies()[0];
    std::vector<std::vector<size_t>> groups;
    for (const std::vector<size_t>& own : subjects_) {
      groups.emplace_back();
      for (size_t scan : own)
        if (store_.scans()[scan].topology == 0) groups.back().push_back(scan);
    }
    std::vector<size_t> sizes;
    for (const auto& g : groups) sizes.push_back(g.size());
    const std::vector<float> rows = expressionSupport(
        sizes, [&](size_t g, size_t k) { return store_.offsets(groups[g][k], 0, main.vertices); }, main.vertices,
        store_.dir());
    model_.expressionSupport.assign(rows.size(), 0.0f);
    for (size_t r = 0; r < rows.size(); ++r) model_.expressionSupport[size_t(main.permutation[r])] = rows[r];
    if (!o_.quiet)
      o_.report.say("train: expression support of %zu subjects' scans for --hold-static (%.1f s)%s",
                   groups.size(), seconds(t0), rows.empty() ? ": none, no subject has two scans" : "");
  }
  model_.recipe = Json{{"batch", o_.batch},
                       {"encoder_samples", o_.encoderSamples},
                       {"decoder_points", o_.decoderPoints},
                       {"lr", o_.learningRate},
                       {"warmup", o_.warmup},
                       {"lr_half_life", o_.lrHalfLife},
                       {"steps", done_},
                       {"time_limit_s", o_.timeLimit},
                       {"augment_blend", o_.augmentBlend},
                       {"linear", model_.config().linearCodeSize},
                       {"linear_similarity", o_.linearSimilarity},
                       {"linear_regions", o_.linearRegions},
                       {"linear_mirror", o_.linearMirror},
                       {"linear_region_seed", o_.linearRegionSeed >= 0 ? o_.linearRegionSeed : long(o_.seed)},
                       {"gradient_groups", groupedSteps() ? long(gradientGroups()) : 0L},
                       {"scans_per_call", long(callScans_)},  // > 0: --memory-limit split a step's calls
                       {"chosen_by_train", !o_.recipeNotes.empty()},
                       {"why", o_.recipeNotes}}
                      .dump();
  // the basis in store row order served training and validation only: freed before the
  // model's file is formed in memory (a dense actor's is 0.5 GB of the run's peak)
  linFitOf_.clear();
  linRows_.reset();
  io::saveModel(o_.out, model_);
  // The curves, as a picture beside the model.
  std::vector<double> steps, losses, vsteps, vals;
  for (const HistoryRow& h : history_) {
    steps.push_back(h.step);
    losses.push_back(h.loss);
    if (std::isfinite(h.valMm)) {
      vsteps.push_back(h.step);
      vals.push_back(h.valMm);
    }
  }
  const std::string svg = fs::path(o_.out).replace_extension(".curves.svg").string();
  writeTrainingCurves(svg, steps, losses, vsteps, vals, valIsTrain_ ? "error on training scans (mm)" : "validation error (mm)");
  res.valEvery = valEvery_;
  res.validationSeconds = validationSeconds_;
  const double total = std::max(seconds(start_), 1e-9);
  logFinal();
  if (!o_.quiet)
    o_.report.say("train: %ld steps in %s, loss %.5f, %s %.4f mm (%zu scans)%s; validating took %.1f %% of the time "
                 "(every %ld steps), the trainer waited on data %.1f %%; read %.1f MiB from the store (encoder "
                 "targets kept: %.1f MiB); peak RSS %.0f MiB; wrote %s and %s",
                 done_, duration(seconds(start_)).c_str(), lastLoss_,
                 valIsTrain_ ? "error on training scans" : "validation error", finalVal, valAll_.size(),
                 earlyStopped_ ? " (early stop: best weights restored)" : timeUp_ ? " (time limit)" : "",
                 100 * validationSeconds_ / total, valEvery_, 100 * res.dataWaitFraction,
                 double(res.storeBytesRead) / 1048576.0,
                 double(res.targetCacheBytes) / 1048576.0, peakMiB(), o_.out.c_str(), svg.c_str());
  return res;
}

}  // namespace

RowWindow decoderWindow(uint64_t seed, size_t scan, long visit, long rows, long points) {
  if (rows < 1 || points < 1 || visit < 0) throw ValueError("decoderWindow: rows, points and visit out of range");
  if (points >= rows) return {0, rows};
  const long perCycle = (rows + points - 1) / points;  // windows that tile every row once
  const long cycle = visit / perCycle, j = visit % perCycle;
  const long phase = long(mixSeed(mixSeed(seed, 0xdec0de + scan), uint64_t(cycle)) % uint64_t(rows));
  return {(phase + j * points) % rows, points};
}

/// chooseRecipe: the k-means seeds whose regions the held-out check compares.
constexpr long kRegionSeeds = 6;

TrainOptions chooseRecipe(const TrainOptions& given, std::vector<std::string>& why) {
  TrainOptions o = given;
  o.autoRecipe = false;
  const io::DatasetStore store(given.data);
  std::vector<size_t> train;
  std::map<std::string, std::vector<size_t>> bySubject;
  for (size_t s = 0; s < store.scans().size(); ++s) {
    const io::StoreScan& sc = store.scans()[s];
    if (sc.split != "train") continue;
    train.push_back(s);
    bySubject[sc.subject.empty() ? sc.path : sc.subject].push_back(s);
  }
  const long n = long(train.size()), C = ModelConfig{}.codeSize;
  const io::StoreTopology& top = store.topologies()[0];
  char line[320];
  const bool speak = !given.quiet && dist::rank() == 0;
  auto note = [&](const char* text) {  // a choice: said now, recorded in the model
    why.push_back(text);
    if (speak) given.report.say("train: recipe: %s", text);
  };
  // Before each basis of the checks: progress, and a stop (Ctrl-C, SIGTERM) ends the choice
  // there (on every rank, or none). The dense actor's checks take minutes.
  auto checking = [&](const std::string& what) {
    bool stop = given.stop && given.stop->load();
    if (dist::size() > 1) stop = dist::anyBits(stop ? 1u : 0u) != 0;
    if (stop) throw RecipeInterrupted{};
    if (speak) given.report.show(false, "train: recipe: checking %s", what.c_str());
  };
  if (store.topologies().size() > 1 || n < 3) {  // no basis: the network alone, the README's recipe
    o.steps = given.timeLimit > 0 ? 1000000 : given.steps;
    o.batch = 16;
    o.encoderSamples = 64;
    o.decoderPoints = 64;
    o.lrHalfLife = 50000;
    o.augmentBlend = 1;
    o.valEvery = 1000;
    std::snprintf(line, sizeof line,
                  "%s: the network alone (a linear basis needs one topology and 3 training scans), 16 scans x "
                  "(64 + 64) points per step, blended training shapes",
                  store.topologies().size() > 1 ? "several topologies" : "fewer than 3 training scans");
    note(line);
    return o;
  }
  o.linear = C;
  o.steps = 0;
  o.encoderSamples = 64;
  std::snprintf(line, sizeof line, "%ld training scans of %ld vertices, %zu subject%s: a linear basis of %ld modes",
                n, long(top.vertices), bySubject.size(), bySubject.size() == 1 ? "" : "s", C);
  note(line);
  const double mm = millimetresPerUnit(store.units());
  if (n - 1 < C) {  // the scans span n - 1 modes: regions recombine them locally
    // Two halves of the training scans (whole subjects when there are several) for the
    // checks below: a basis fitted to one half, its mean error on the other, both ways.
    std::vector<size_t> half[2];
    if (bySubject.size() >= 2) {
      size_t k = 0;
      for (const auto& [subject, scans] : bySubject) {
        half[k % 2].insert(half[k % 2].end(), scans.begin(), scans.end());
        ++k;
      }
    } else {
      for (size_t i = 0; i < train.size(); ++i) half[i % 2].push_back(train[i]);
    }
    const bool checks = half[0].size() >= 3 && half[1].size() >= 3;
    const MirrorSymmetry sym = mirrorSymmetry(top.canonical);  // computed once for every basis below
    PcaCache cache;  // each half read once (with its mirror images), the bases' buffers reused, for every basis below
    auto crossError = [&](const PcaOptions& base, const std::string& what) {
      double e = 0;
      for (int h = 0; h < 2; ++h) {
        checking(what + format(" (basis %d of 2)", h + 1));
        PcaOptions po = base;
        po.symmetry = &sym;
        po.cache = &cache;
        po.data = given.data;
        po.components = C;
        po.scans = half[h];
        po.explained = false;  // the fit of the other half is the measure
        PcaResult basis = trainPca(po);
        e += 0.5 * linearFitError(store, basis.model, half[1 - h], &cache);
        cache.recycle(std::move(basis.model));
      }
      return e;
    };
    // The scans' mirror images, when the canonical is symmetric and they generalise.
    if (!sym.symmetric()) {
      std::snprintf(line, sizeof line,
                    "no mirror images: the canonical is not mirror-symmetric (its best plane maps the vertices "
                    "%.3g mm from its surface on average; a symmetric template as the canonical, prepare "
                    "--canonical manifest, allows them)",
                    sym.meanDistance * mm);
      note(line);
    } else if (checks) {
      PcaOptions plain, mirrored;
      mirrored.mirror = true;
      plain.seed = mirrored.seed = long(given.seed);
      const double without = crossError(plain, "the basis without mirror images"),
                   with = crossError(mirrored, "the basis with mirror images");
      o.linearMirror = with < without;
      std::snprintf(line, sizeof line,
                    "mirror images %s: a basis of half the scans%s fits the other half to %.4g mm, %.4g mm without",
                    o.linearMirror ? "taken" : "left out", o.linearMirror ? " and their images" : " and their images",
                    with * mm, without * mm);
      note(line);
    }
    const long span = o.linearMirror ? 2 * (n - 1) : n - 1;
    o.linearRegions = (C + span - 1) / span;
    std::snprintf(line, sizeof line,
                  "%ld scans%s span %ld modes of the %ld-entry code: a local basis of %ld regions of about %ld modes",
                  n, o.linearMirror ? " and their mirror images" : "", span, C, o.linearRegions,
                  C / o.linearRegions);
    note(line);
    // The regions' partition (k-means of the canonical from a seed): the one whose basis of
    // half the scans fits the other half best. Partitions differ by up to 0.2 mm on the dense
    // actor's held-out scans (docs/notebook/2026-12-17-fidelity.md, sections 5 and 6).
    if (o.linearRegions > 1 && checks) {
      double best = INFINITY;
      long bestSeed = 0;
      std::string tried;
      for (long seed = 0; seed < kRegionSeeds; ++seed) {
        PcaOptions po;
        po.mirror = o.linearMirror;
        po.regions = o.linearRegions;
        po.regionSoftness = o.linearSoftness;
        po.seed = seed;
        const double e = crossError(po, format("the regions of k-means seed %ld of 0-%ld", seed, kRegionSeeds - 1));
        char item[32];
        std::snprintf(item, sizeof item, "%s%.4g", seed ? ", " : "", e * mm);
        tried += item;
        if (e < best) best = e, bestSeed = seed;
      }
      o.linearRegionSeed = bestSeed;
      std::snprintf(line, sizeof line,
                    "the regions of k-means seed %ld: of seeds 0-%ld, its basis of half the scans fits the other "
                    "half best (mm: %s)",
                    bestSeed, kRegionSeeds - 1, tried.c_str());
      note(line);
    }
  } else if (bySubject.size() >= 2) {
    // the similarity directions, if they generalise: fit on half the subjects, measure on the other half
    std::vector<size_t> half[2];
    size_t k = 0;
    for (const auto& [subject, scans] : bySubject) {
      half[k % 2].insert(half[k % 2].end(), scans.begin(), scans.end());
      ++k;
    }
    double error[2] = {0, 0};
    for (int similarity = 0; similarity < 2; ++similarity)
      for (int h = 0; h < 2; ++h) {
        checking(format("the basis %s the similarity directions (basis %d of 2)", similarity ? "with" : "without",
                        h + 1));
        PcaOptions po;
        po.data = given.data;
        po.components = C;
        po.similarity = similarity == 1;
        po.scans = half[h];
        po.explained = false;  // the fit of the other half is the measure
        po.seed = long(given.seed);
        error[similarity] += 0.5 * linearFitError(store, trainPca(po).model, half[1 - h]);
      }
    o.linearSimilarity = error[1] < error[0];
    std::snprintf(line, sizeof line,
                  "similarity directions %s: fitted to half the subjects, the other half's error is %.4g mm with "
                  "them, %.4g mm without",
                  o.linearSimilarity ? "taken" : "left out", error[1] * mm, error[0] * mm);
    note(line);
  }
  note("the network's corrective over the basis is not trained: on the project's benchmarks it fits the "
       "training scans' residual and raises held-out error (docs/RESULTS.md); recipe flags train it");
  return o;
}

TrainResult runTrain(const TrainOptions& options) {
  auto interrupted = [&](const RecipeInterrupted& e) {
    if (!options.quiet && dist::rank() == 0)
      options.report.say("train: interrupted while %s; nothing written", e.during);
    TrainResult r;
    r.interrupted = true;
    return r;
  };
  auto trained = [&](const TrainOptions& o) {
    std::optional<Trainer> t;
    try {
      t.emplace(o);  // a stop while it builds a linear basis: nothing is written yet
    } catch (const RecipeInterrupted& e) {
      return interrupted(e);
    }
    return t->run();
  };
  if (!options.autoRecipe) return trained(options);
  std::vector<std::string> why;
  TrainOptions o;
  try {
    o = chooseRecipe(options, why);  // it says its lines as it goes
  } catch (const RecipeInterrupted& e) {
    return interrupted(e);
  }
  if (dist::rank() > 0) o.quiet = true;
  o.recipeNotes = why;
  return trained(o);
}

}  // namespace st::pipeline
