// What a trained model is used for (the paper's applications), as library
// functions behind the CLI commands encode / fit / interpolate / sample / mix /
// decode / decode-batch:
//
//  - encoder inputs: complete, masked (partial), sparse landmark vertices,
//    dart-thrown markers, random point subsets, other topologies;
//  - code fitting by gradient descent through the decoder (global, per region,
//    per vertex);
//  - code arithmetic: interpolation, a Gaussian over the training codes;
//  - decoding: exact full-context, or the paper's fixed-size groups; style
//    mixing and local codes are DecoderCodes (model/network.h);
//  - batch decoding: many codes x one topology through a TBB flow graph.
#pragma once
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "io/code_json.h"
#include "io/model_file.h"
#include "model/linear_basis.h"
#include "model/network.h"
#include "pipeline/apps/fit_settings.h"
#include "pipeline/apps/model_input.h"

namespace st::pipeline {

// ---------------------------------------------------------------- encoder input

/// Which points the encoder sees. Applied in this order: the point kind, the
/// mask, the random subset.
struct EncoderSelection {
  /// Vertex mask over the mesh's vertices (empty: all). With the model's
  /// surface samples, a sample is kept when its triangle's three corners are.
  std::vector<char> keep;
  /// Sparse input: exactly these vertices, as tokens (e.g. the 68 landmarks).
  std::vector<Index> vertices;
  /// Markers: this many dart-thrown points on the canonical surface (inside the
  /// mask when there is one), offsets interpolated barycentrically.
  long markers = 0;
  uint64_t markerSeed = 0;
  /// A random subset of this many of the selected points (0: all).
  long subset = 0;
  uint64_t subsetSeed = 0;
};

/// The selection the CLI's options describe (files read and checked; V vertices).
EncoderSelection encoderSelection(const std::string& mask, const std::string& landmarks, long markers,
                                  long markerSeed, long points, long pointsSeed, Index vertices);

/// The encoder input for `vertices` (V x 3, the canonical's vertex order).
/// Throws ShapeError / ValueError naming `what`.
PointSet selectEncoderInput(const io::Model& model, const Mat<float>& vertices, const EncoderSelection& selection,
                            const std::string& what);

/// A scan of another topology: `canonicalPositions` (the topology mapped onto
/// the canonical surface by map-topology) and the scan's `vertices` in that
/// topology; every (kept) vertex is a token.
PointSet topologyEncoderInput(const Mat<float>& canonicalPositions, const Mat<float>& vertices,
                              const std::vector<char>& keep, const std::string& what);

/// `count` markers on the canonical surface, restricted to triangles whose
/// corners are all kept (keep empty: the whole surface).
io::EncoderSamples markerLayout(const io::Mesh& canonical, long count, uint64_t seed, const std::vector<char>& keep);

/// A random subset of `count` rows of `points` (all when count <= 0 or >= N), in the original order.
PointSet randomSubset(const PointSet& points, long count, uint64_t seed);
/// The row indices of that subset of N rows, ascending.
std::vector<Index> randomRows(Index N, long count, uint64_t seed);

// ---------------------------------------------------------------- masks and regions

/// Vertex indices, one per line ('#' comments, blank lines); a 0/1 mask of `count`.
std::vector<char> readVertexMask(const std::string& path, Index count);
std::vector<Index> readVertexList(const std::string& path, Index count);

/// Named vertex regions: {"regions": {"name": [vertex indices], ...}}. Vertices
/// in no region form one more region, "rest". A vertex in two regions, an index
/// out of range or an empty region is an error naming the file.
struct Regions {
  std::vector<std::string> names;
  std::vector<int32_t> ofVertex;  ///< region index per vertex
};
Regions readRegions(const std::string& path, Index count);

// ---------------------------------------------------------------- fitting

/// The fit's numeric settings (pipeline/apps/fit_settings.h), plus what only a
/// library caller gives: the fixed tail, a format-2 basis, the chunk, progress.
struct FitOptions : FitSettings {
  /// The last `fixedTail` entries of every code stay as given (a disentangled
  /// model's expression part, when the blend weights are known): only the rest is fitted.
  Index fixedTail = 0;
  /// A format-2 model's linear basis (model/linear_basis.h) and where each fitted point
  /// lies on the canonical surface: the decoded offsets are the network's plus the basis
  /// at the code's first L entries, and the fit's gradient takes both paths.
  const LinearBasis<float>* linear = nullptr;
  std::vector<SurfacePoint> linearAt;
  ChunkOptions chunk;
  /// Called after each iteration with (stage, iteration, mean distance in model units).
  std::function<void(const std::string&, long, double)> progress;
};

struct FitStage {
  std::string name;             ///< "global", "regions" or "per-vertex"
  std::vector<double> error;    ///< per iteration: the mean per-point distance, model units
  /// per iteration: the local prior's term (FitOptions::localPrior x mean squared code distance); empty when off
  std::vector<double> prior;
  long iterations = 0;
  std::string stopReason;       ///< "iterations", "tolerance" or "time limit"
  double seconds = 0;
};

struct FitResult {
  DecoderCodes<float> codes;    ///< global: 1 code; regions: K codes + tokenCode; per-vertex: N codes
  std::vector<FitStage> stages;
  double seconds = 0;
};

/// Codes that make decode(codes, positions) approach positions + targetOffsets
/// (N x 3 each, model units), by Adam on the codes through the decoder with the
/// full set as context, minimising the mean per-point distance (the error that
/// evaluate reports; a squared loss lets a few far points pull every code). A global code first, from `initial`; then, when
/// `pointRegion` is given (a region index per point, K = max + 1 regions) or
/// perPoint is set, per-region or per-point codes starting from the global one.
FitResult fitCodes(const Parameters<float>& params, const RowVec<float>& initial, const Mat<float>& positions,
                   const Mat<float>& targetOffsets, const FitOptions& options,
                   const std::vector<int32_t>* pointRegion = nullptr, bool perPoint = false);

/// One identity fitted to several scans of a subject at once: target s (N x 3
/// offsets at `positions`) is decoded with every code's last
/// options.fixedTail entries set to tails[s] (its known expression part), the
/// rest of the codes is shared and fitted, and the loss is the mean over the
/// targets of their mean distance. The stages are fitCodes'; the codes
/// returned carry tails[0]. ShapeError unless there is one tail per target,
/// each of fixedTail (>= 1) values.
FitResult fitCodesJointly(const Parameters<float>& params, const RowVec<float>& initial, const Mat<float>& positions,
                          const std::vector<Mat<float>>& targetOffsets, const std::vector<RowVec<float>>& tails,
                          const FitOptions& options, const std::vector<int32_t>* pointRegion = nullptr,
                          bool perPoint = false);

// ---------------------------------------------------------------- code arithmetic

/// K >= 2 codes from a to b: code k = a + (b - a) k / (K - 1).
std::vector<RowVec<float>> interpolateCodes(const RowVec<float>& a, const RowVec<float>& b, long count);

/// The Gaussian of the training codes (io::CodeDistribution), fitted to rows of `codes`.
io::CodeDistribution fitCodeDistribution(const Mat<double>& codes);
/// `count` draws mean + scale * L n, n ~ N(0, I), L the Cholesky factor of the covariance.
std::vector<RowVec<float>> sampleCodes(const io::CodeDistribution& dist, long count, uint64_t seed, double scale);

// ---------------------------------------------------------------- decoding

/// The paper's chunked decoding: the points split into random groups of about
/// `groupSize` (seeded), each decoded with only its own group as context.
/// groupSize >= N is the exact full-context decode.
Mat<float> decodeInGroups(const Parameters<float>& params, const DecoderCodes<float>& codes,
                          const Mat<float>& positions, long groupSize, uint64_t seed, const ChunkOptions& options);

struct BatchOptions {
  ChunkOptions chunk;
  /// A format-2 model's linear basis and where the topology's vertices lie on the
  /// canonical surface (model_codes.h: canonicalLocations): its linear part is added
  /// to every decode, as decodeOffsets does.
  const LinearBasis<float>* linear = nullptr;
  std::vector<SurfacePoint> linearAt;
  long inFlight = 0;  ///< meshes in flight (0: 2 x threads); bounds memory
  std::function<void(size_t done, size_t total)> progress;
};

/// Decodes every code on `topology` (its vertices are canonical positions, its
/// faces kept) and hands the meshes to `write` in the codes' order, one at a
/// time, from a serial sink. A flow graph: source -> limiter -> decoders (as
/// many as threads, each with its own workspace) -> sequencer -> writer.
/// Meshes in flight are bounded by options.inFlight. An exception in a decode or
/// in `write` cancels the graph and is rethrown.
void decodeBatch(const Parameters<float>& params, const std::vector<DecoderCodes<float>>& codes,
                 const io::Mesh& topology, const std::function<void(size_t, const io::Mesh&)>& write,
                 const BatchOptions& options);

// ---------------------------------------------------------------- expression support

/// Per vertex (V), the largest extent over the groups (a subject's scans each)
/// of the box that holds the group's positions there: zero where no group's
/// scans differ. `scan(g, k)` returns the k-th scan of group g, V x 3 (offsets
/// or positions: only differences count). Groups of fewer than two scans add
/// nothing. Returns an empty vector when no group has two scans.
/// ShapeError naming `what` when a scan has another size; ValueError on NaN.
std::vector<float> expressionSupport(const std::vector<size_t>& groupSizes,
                                     const std::function<Mat<float>(size_t, size_t)>& scan, Index vertices,
                                     const std::string& what);

/// The default threshold for holdWeights: 1e-3 of the model's position_scale.
double defaultStaticThreshold(const io::Model& model);

/// How far an expression change may move each of `points` (N x 3 canonical
/// positions): min(1, support / threshold), 0 where no training subject's
/// expression moved the surface. Points of the canonical topology (`faces`
/// given and equal to the canonical's, or the points are the canonical
/// vertices) take their vertex's support as stored; any other points that of
/// their closest canonical-surface point, interpolated barycentrically.
/// ValueError naming the model when it has no expression support, or a point
/// lies farther than 10 % of position_scale from the canonical surface.
Eigen::VectorXf holdWeights(const io::Model& model, const Mat<float>& points, const io::Faces* faces, double threshold,
                            const std::string& modelPath);

/// reference + weights * (changed - reference), row by row: the change held to the expression support.
Mat<float> holdStatic(const Mat<float>& reference, const Mat<float>& changed, const Eigen::VectorXf& weights);

/// A code name usable as a file name: non-empty, no '/', '\\', NUL, not "." or "..". ValueError naming `what`.
void checkOutputName(const std::string& name, const std::string& what);

}  // namespace st::pipeline
