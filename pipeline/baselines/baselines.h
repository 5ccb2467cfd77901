// Baselines that `evaluate` compares the transformer with, trained on the same
// dataset store and evaluated by the same command.
//
// PCA (a linear 3DMM with the transformer's code size): the mean training
// shape and the top K principal directions of the training scans, by a
// randomized SVD (Halko, Martinsson & Tropp 2011: Gaussian range finder with
// oversampling and power iterations) that streams the scans from the store,
// so memory is O(K x 3V) whatever the number of scans. Written as a linear
// shape model file (io/linear_model.h: `neutral` = the mean, `identity` = the
// K modes scaled by their standard deviations, so that coefficients are about
// N(0, 1); no expression modes), the format `synth` reads its face model in.
//
// The implicit per-point MLP (model/implicit.h, a DeepSDF-style auto-decoder):
// trained with one free code per training scan (initialised N(0, 1/C), with
// the prior lambda |z|^2), on random decoder windows of the store like the
// transformer; a new scan's code is fitted by Adam with the network frozen
// (fitImplicitCode), which is how `evaluate` measures it. Its file is a
// safetensors file with `implicit.layers.<l>.weight/bias`, the training codes
// `implicit.training_codes` [N, C], `canonical.vertices/faces` and
// `__metadata__["shape_transformer_implicit"]` (format, sizes, normalisation).
#pragma once
#include <atomic>
#include <cstdint>
#include <deque>
#include <string>
#include <vector>

#include "io/dataset_store.h"
#include "io/linear_model.h"
#include "io/mesh.h"
#include "model/implicit.h"
#include "pipeline/apps/model_input.h"
#include "pipeline/report.h"

namespace st::pipeline {

struct MirrorSymmetry;

/// What trainPca keeps between calls that decompose the same scans exactly (PcaResult::exact;
/// a check that builds many bases of them, as train's recipe does), so that they are read,
/// centred and mirrored once: the scans' mean and centred rows (with their images), the last
/// two such sets (the two halves of a split), and the last region weights (k-means of the
/// canonical). Not for similarity directions. The results are the same bit for bit.
struct PcaCache {
  struct Rows {
    std::string data;
    std::vector<size_t> scans;
    bool mirror = false;
    Eigen::VectorXd mean;
    Mat<float> all;
  };
  std::deque<Rows> rows;
  struct Regions {
    std::string data;
    long regions = 0;
    double softness = 0;
    long seed = 0;
    Mat<double> weights;
  } regions;
  /// Buffers for the next call of the same size to write into, rather than into fresh pages
  /// (which the kernel zeroes on first touch: half a GB for a dense actor's 64 modes): the
  /// modes of a result the caller is done with (recycle), for trainPca's modes, and
  /// linearFitError's rows of the scans it fits. Every element is written before it is
  /// read, so the results do not depend on them.
  Mat<float> identity;
  Eigen::MatrixXd fitRows;
  /// A model of trainPca that is no longer needed: its modes' buffer for the next call.
  void recycle(io::LinearShapeModel&& m) { identity = std::move(m.identity); }
};

struct PcaOptions {
  std::string data, out;
  Report report;  ///< the summary line
  long components = 64;
  long oversampling = 10;
  long powerIterations = 3;
  long seed = 0;
  /// The first 6 of the components are the similarity directions (a translation
  /// along each axis and a scaling of each axis about the canonical's centre,
  /// orthonormalised), scaled by the data's standard deviation along them; the
  /// principal directions of what those leave fill the rest. Placement and
  /// proportions then need no modes of their own (posed bodies of several heights).
  bool similarity = false;
  /// R > 1: a local basis. The canonical surface is split into R regions (k-means of its
  /// positions, seeded) with a partition of unity over them: hard labels, or with
  /// regionSoftness > 0 Gaussian weights of width regionSoftness x position_scale. The
  /// components (after the similarity directions) are shared out evenly, and each region's
  /// are the principal directions of the scans multiplied by its weights, so each region
  /// combines its modes freely: where the training scans are few (a per-actor set of 24),
  /// local expressions recombine in ways the scans never showed as a whole.
  long regions = 1;
  double regionSoftness = 0.2;
  /// The training scans and their mirror images: every scan's offsets from the mean,
  /// reflected across the canonical's plane of symmetry (mirrorSymmetry), join the data
  /// as further scans. A face's left and right expressions then teach each other: where
  /// the scans are few (a per-actor set), an expression the scans show on one side only
  /// is in the basis on both. ValueError when the canonical is not mirror-symmetric.
  bool mirror = false;
  /// The store scans to fit (empty: its training scans of the first topology).
  std::vector<size_t> scans;
  /// With mirror: mirrorSymmetry() of the store's canonical, when the caller has it (a check
  /// that builds many bases of one store); nullptr: computed here (seconds on a dense scan).
  const MirrorSymmetry* symmetry = nullptr;
  /// PcaResult::explainedFraction (a pass over the scans and the modes' normal matrix); false:
  /// left at 0, for a check that builds many bases and only fits them.
  bool explained = true;
  /// Kept rows and region weights shared with other calls (nullptr: none).
  PcaCache* cache = nullptr;
  /// Tests: the range finder even where the exact decomposition applies (PcaResult::exact).
  bool forceRangeFinder = false;
};

/// A canonical surface's mirror symmetry: the plane x_axis = plane (through the
/// bounding box's centre) across which it maps best onto itself, and where each
/// vertex's mirror image lies on it (the closest surface point, Embree).
struct MirrorSymmetry {
  int axis = 0;
  double plane = 0;
  double meanDistance = 0, maxDistance = 0;  ///< of the mirrored vertices from the surface, model units
  double scale = 1;                          ///< half the bounding box's largest extent
  std::vector<SurfacePoint> image;           ///< per vertex (the mesh's order)
  /// Symmetric enough to mirror: mean distance <= 0.1 % and max <= 2 % of `scale`.
  bool symmetric() const { return meanDistance <= 1e-3 * scale && maxDistance <= 2e-2 * scale; }
};
MirrorSymmetry mirrorSymmetry(const io::Mesh& canonical);

/// Offsets (V x 3, the mesh's vertex order) reflected by the symmetry: at vertex v, the
/// offsets interpolated at v's mirror image, with the axis component negated.
Mat<float> mirrorOffsets(const MirrorSymmetry& m, const Mat<float>& offsets);

struct PcaResult {
  io::LinearShapeModel model;
  std::vector<double> singularValues;  ///< of the centred data matrix, descending
  size_t scans = 0;
  double explainedFraction = 0;  ///< of the total variance, by the K modes (PcaOptions::explained)
  /// Decomposed exactly (the Gram matrix of the rows, held in memory: there are at most twice
  /// each region's K + oversampling), not by the range finder, whose oversampling, power
  /// iterations and seed then do not matter.
  bool exact = false;
};

/// PCA of the store's training scans of topology 0 (in original vertex order).
PcaResult trainPca(const PcaOptions& options);

/// The mean per-vertex error (model units) of the least-squares fit of `model` (a PCA of
/// the same store) to each of the store's `scans` at every vertex: how well a basis
/// fitted to some scans generalises to others. With a cache, its buffer of the scans' rows
/// is used (PcaCache::fitRows); the result is the same.
double linearFitError(const io::DatasetStore& store, const io::LinearShapeModel& model,
                      const std::vector<size_t>& scans, PcaCache* cache = nullptr);
void runBaselinePca(const PcaOptions& options);

/// Least-squares coefficients of `target` (V x 3) over the model's modes, fitted
/// on the vertices with keep[v] (all when empty), with a small ridge so that
/// sparse input stays well posed; returns the reconstruction at every vertex.
Mat<float> linearReconstruct(const io::LinearShapeModel& model, const Mat<float>& target,
                             const std::vector<char>& keep = {});

/// The same fitted at surface points (the model and the target interpolated
/// barycentrically there), such as a transformer's encoder samples, so that the
/// baseline sees what that encoder sees.
Mat<float> linearReconstructAt(const io::LinearShapeModel& model, const Mat<float>& target,
                               const std::vector<SurfacePoint>& points);

void writeLinearShapeModel(const std::string& path, const io::LinearShapeModel& model);

/// Whether a safetensors file is a linear shape model (a `neutral` tensor and no
/// shape-transformer metadata) rather than a transformer.
bool isLinearModelFile(const std::string& path);

struct ImplicitOptions {
  std::string data, out, logJson;
  long codeSize = 64, width = 256, layers = 8, skip = 4;
  long steps = 20000;
  double timeLimit = 0;  ///< seconds; 0: none
  long batch = 8, points = 1000;
  double lr = 5e-4, codeLr = 1e-3;  ///< DeepSDF's rates
  long warmup = 100, halfLife = 20000;
  double codeRegularisation = 1e-4;  ///< lambda of the code prior, per scan
  long seed = 0;
  bool quiet = false;
  std::atomic<bool>* stop = nullptr;  ///< set (SIGINT) to stop after the step in progress
  Report report;                      ///< progress and the summary line
};

struct ImplicitModel {
  ImplicitNet<float> net;
  Mat<float> trainingCodes;  ///< one row per training scan, in store order
  io::Mesh canonical;        ///< the first topology's canonical surface (original vertex order)
};

struct ImplicitTrainResult {
  ImplicitModel model{ImplicitNet<float>(ImplicitConfig{}), {}, {}};
  long steps = 0;
  double seconds = 0, finalLoss = 0;
  bool stopped = false;      ///< by the time limit
  bool interrupted = false;  ///< by a stop request (then runBaselineImplicit writes nothing)
};

ImplicitTrainResult trainImplicit(const ImplicitOptions& options);
ImplicitTrainResult runBaselineImplicit(const ImplicitOptions& options);
void writeImplicitModel(const std::string& path, const ImplicitModel& model);
/// Reads and checks an implicit model file; FormatError names the file and the problem.
ImplicitModel readImplicitModel(const std::string& path);
/// Whether a safetensors file's header says it is an implicit baseline model.
bool isImplicitModelFile(const std::string& path);

struct ImplicitFitOptions {
  long iterations = 200;  ///< Adam steps on the code
  long points = 2000;     ///< a fresh random subset of the given points per step (all when fewer)
  double lr = 0.02;       ///< falls linearly to a tenth
  double regularisation = 1e-4;
  uint64_t seed = 0;
};

/// The code of a new shape: Adam on the code alone, from the training codes' mean,
/// on the mean squared normalised offset error at `positions` (canonical, model
/// units) plus the prior; the network is frozen.
RowVec<float> fitImplicitCode(const ImplicitModel& model, const Mat<float>& positions, const Mat<float>& offsets,
                              const ImplicitFitOptions& options = {});

}  // namespace st::pipeline
