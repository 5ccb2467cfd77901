// The Shape Transformer of MODEL-SPEC.md: encoder (point set -> code) and
// style-modulated decoder (code + canonical points -> offsets), forward and
// backward, evaluated exactly in chunks.
//
// Exactness: tokens of one set meet only through XCA's sums, so each block is
// evaluated in passes over tiles of `chunk` tokens: the first gathers the sums,
// the second applies the attention; the backward pass has the same structure.
// Results equal the one-shot evaluation (chunk >= N) to float rounding, and are
// independent of the thread count (tiles are reduced in a fixed order).
// Working memory: a few tile buffers per thread plus N x w per stored block
// input (decode can recompute block inputs instead, see ChunkOptions).
//
// Units: positions and offsets are in model units (the config's `units`);
// normalisation by position_center/position_scale/offset_scale happens inside.
#pragma once
#include <cstdint>
#include <memory>
#include <type_traits>
#include <vector>

#include "model/parameters.h"
#include "model/tensor.h"

namespace st {

struct ChunkOptions {
  /// Tokens per tile: the unit of parallel work and of per-thread working memory.
  Index chunk = 256;
  /// decode(): keep the N x w block inputs in memory while they fit in this many
  /// bytes; above it, recompute them per tile (exact, ~2x the arithmetic, O(chunk) memory).
  size_t memoryBudget = size_t(512) << 20;
};

/// Canonical positions to decode (N x 3, row-major): a Mat, or a Map of a caller's
/// buffer (the Python module's arrays), read in place. A non-deduced parameter type,
/// so that the scalar comes from the parameters.
template <class T>
using PointsRef = std::type_identity_t<Eigen::Ref<const Mat<T>>>;

/// Buffers kept between calls with one model (training loops, batch decoding):
/// large N x w buffers are allocated once instead of page-faulted on every
/// call. Optional everywhere; one workspace must not serve concurrent calls.
template <class T>
class Workspace {
 public:
  Workspace();
  ~Workspace();
  Workspace(Workspace&&) noexcept;
  Workspace& operator=(Workspace&&) noexcept;
  struct Impl;
  /// (internal) the buffers for this config, created or rebuilt on demand.
  Impl& impl(const ModelConfig& config);

 private:
  std::unique_ptr<Impl> impl_;
};

/// The codes that drive the decoder's style modulation.
///  - one global code: tables = {1 x C}, tokenCode empty;
///  - style mixing: tables = one 1 x C table per decoder block;
///  - local codes: tables = {K x C} and tokenCode[n] in [0, K) per decoded point.
template <class T>
struct DecoderCodes {
  std::vector<Mat<T>> tables;
  std::vector<int32_t> tokenCode;

  static DecoderCodes global(const RowVec<T>& code) {
    DecoderCodes c;
    c.tables.push_back(code);
    return c;
  }
  /// Throws ShapeError if the tables or indices do not fit the model and point count.
  void validate(const ModelConfig& config, Index points) const;
};

/// The code of a point set. positions/offsets: N x 3 (canonical positions and
/// target - canonical), N >= 1. Returns 1 x C.
template <class T>
RowVec<T> encode(const Parameters<T>& params, const Mat<T>& positions, const Mat<T>& offsets,
                 const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// Offsets (N x 3, model units) at canonical positions (N x 3), with the full
/// decoded set as context.
template <class T>
Mat<T> decode(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
              const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// A decoding context (MODEL-SPEC "Decoding against a context", this project's
/// addition): every decoder block's attention over a context point set. Tokens
/// meet only through XCA's attention, so points decoded against a context get
/// the offsets they would get as members of that set, whatever else is decoded
/// with them: a map, a mesh, a crop and a chunk of one code agree at every
/// canonical point. `attention[b]` is block b's w x dh matrix (rows h*dh.. hold
/// head h's softmax_rows(tau_h Qhat_h^T Khat_h)).
template <class T>
struct DecoderContext {
  std::vector<Mat<T>> attention;
  Index points = 0;  ///< the context set's size
};

/// The context of `positions` (N >= 1) decoded with `codes`: the attention that
/// decode(params, codes, positions) applies in each block.
template <class T>
DecoderContext<T> decoderContext(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
                                 const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// Offsets at `positions` decoded against `context` instead of their own set.
/// Equal (bit for bit, same chunk) to decode(params, codes, positions) when the
/// context is decoderContext(params, codes, positions); each point's offset
/// depends on that point and the context only. Working memory O(chunk).
/// ShapeError for a context of another model shape.
template <class T>
Mat<T> decode(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
              const DecoderContext<T>& context, const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// One training shape: the encoder's input set and the decoder's target set.
template <class T>
struct ShapeSample {
  Mat<T> encoderPositions, encoderOffsets;  ///< Ne x 3
  Mat<T> decoderPositions, decoderOffsets;  ///< Nd x 3
};

/// The losses on normalised offsets r = raw decoder output - offset / offset_scale:
///  - MeanSquared: mean over points and coordinates of r^2 (the default training loss);
///  - MeanDistance: mean over points of sqrt(|r|^2 + 1e-12) (times offset_scale: the
///    mean per-point distance, the error `evaluate` reports; what code fitting minimises).
enum class DecoderLoss { MeanSquared, MeanDistance };

/// Reconstruction loss of the encoder + decoder on one shape (`loss`, mean
/// squared by default). Adds weight * dLoss/dParams to grad (same layout) and
/// returns the loss. With `fixedHead` (1 x L, L <= C) the decoder's code is
/// [fixedHead ; the encoder's code[L, C)]: a format-2 model's linear coefficients,
/// fitted outside the network (model/linear_basis.h); no gradient reaches the
/// encoder through the first L entries.
template <class T>
T lossAndGradient(const Parameters<T>& params, const ShapeSample<T>& sample, Parameters<T>& grad, T weight,
                  const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr,
                  DecoderLoss loss = DecoderLoss::MeanSquared, const RowVec<T>* fixedHead = nullptr);

/// The summed reconstruction loss of a batch of shapes (each shape's loss as
/// lossAndGradient's), evaluated at once: every per-token layer runs over all
/// shapes' tokens in shared tiles, attention stays per shape. Adds
/// weight * the gradient of the sum to grad and returns the sum. Equal to the
/// sum of lossAndGradient over the shapes up to float rounding (summation order);
/// independent of the thread count. With `fixedHeads` (one 1 x L_s row per shape)
/// shape s decodes with [fixedHeads[s] ; its encoder's code[L_s, C)]; when every
/// head is the whole code the encoder is not run.
template <class T>
T batchLossAndGradient(const Parameters<T>& params, const std::vector<ShapeSample<T>>& shapes, Parameters<T>& grad,
                       T weight, const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr,
                       DecoderLoss loss = DecoderLoss::MeanSquared,
                       const std::vector<RowVec<T>>* fixedHeads = nullptr);

/// The tile size batchLossAndGradient uses for `tokens` tokens and the options'
/// chunk: the tokens split into a multiple of 4 tiles (at least 4) of at most
/// about `chunk` rows, equal but for the last, rows rounded up to 16;
/// independent of the thread count.
Index batchChunk(Index tokens, Index chunk);

/// The decoder loss with given codes instead of the encoder. Adds weight * gradients
/// to paramGrad (if not null) and to codeGrad (if not null; resized like codes.tables).
/// outputGrad (if not null) receives weight * dLoss/d(decoded offsets), N x 3 in model
/// units: what a term added to the offsets outside the network (a linear basis) needs.
template <class T>
T decoderLossAndGradient(const Parameters<T>& params, const DecoderCodes<T>& codes, const Mat<T>& positions,
                         const Mat<T>& targetOffsets, Parameters<T>* paramGrad, std::vector<Mat<T>>* codeGrad, T weight,
                         const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr,
                         DecoderLoss loss = DecoderLoss::MeanSquared, Mat<T>* outputGrad = nullptr);

/// The encoder's backward pass alone, for losses that combine codes (the
/// disentangled variant pools identity codes over a subject's scans): adds
/// weight * dL/dParams to grad, given dCode = dL/d(code of this point set)
/// (1 x C). Recomputes the encoder's forward pass.
template <class T>
void encoderGradient(const Parameters<T>& params, const Mat<T>& positions, const Mat<T>& offsets,
                     const RowVec<T>& dCode, Parameters<T>& grad, T weight, const ChunkOptions& options = {},
                     Workspace<T>* workspace = nullptr);

/// Disentangled models (config().disentangled()): the expression part of the
/// code, decoder.expression(e) = MLP4(E -> C - C_id), for every row of blend
/// weights (K x E) -> K x (C - C_id). ShapeError for another model or width.
template <class T>
Mat<T> expressionCodes(const Parameters<T>& params, const Mat<T>& blendweights);
/// Adds weight * d(sum(dCodes .* expressionCodes(blendweights)))/dParams to grad.
template <class T>
void expressionCodesBackward(const Parameters<T>& params, const Mat<T>& blendweights, const Mat<T>& dCodes,
                             Parameters<T>& grad, T weight);
/// The decoder's code of a disentangled model: [identity (1 x C_id) ; decoder.expression(e)].
template <class T>
RowVec<T> disentangledCode(const Parameters<T>& params, const RowVec<T>& identity, const RowVec<T>& blendweights);

/// The disentangled variant's training loss for the scans of one subject
/// (S >= 1 samples with their S x E blend weights):
///  - identity = the mean over the scans of the encoder's identity part
///    (code[0, C_id)): one identity per subject, whatever its expressions;
///  - reconstruction = sum over the scans of the decoder loss (lossAndGradient's)
///    with the code [identity ; decoder.expression(e_s)];
///  - expression = expressionWeight * sum over the scans of the mean squared
///    difference between the encoder's expression part (code[C_id, C)) and
///    decoder.expression(e_s), so that encoding a scan also estimates its
///    expression code; this term's gradient does not reach the expression MLP
///    (it is the target there).
/// Adds weight * the gradient of reconstruction + expression (+ delta) to grad.
/// The terms beyond the reconstruction are DisentangledTerms'.
template <class T>
struct DisentangledTerms {
  T expressionWeight = 0;  ///< the encoder's expression estimate (above)
  DecoderLoss loss = DecoderLoss::MeanSquared;
  /// A code table (train --code-table): the subject's learned identity (1 x C_id), used
  /// instead of the encoders' mean; the encoders' identity parts are trained towards it
  /// with expressionWeight (mean squared difference; the table entry is the target
  /// there), and weight * d(reconstruction)/d(tableIdentity) is added to *tableGrad
  /// (1 x C_id). DisentangledLoss::identity reports that estimate term. Both or neither.
  const RowVec<T>* tableIdentity = nullptr;
  RowVec<T>* tableGrad = nullptr;
  /// > 0 (train --expression-delta; S >= 2 scans decoded at the same points, the
  /// mean-squared loss): delta = deltaWeight / (S - 1) * the sum over the pairs s < t of
  /// the mean squared difference between the decoded change (D_s - D_t) and the targets'
  /// change (Y_s - Y_t), in normalised offsets: the part of the error that the expression
  /// changes, which is zero wherever the subject's scans agree (where no blendshape
  /// moves). Its gradient is added with the reconstruction's; ShapeError when the scans'
  /// decoder points differ or the loss is another.
  T deltaWeight = 0;
};
template <class T>
struct DisentangledLoss {
  T reconstruction = 0, expression = 0, identity = 0, delta = 0;
};
template <class T>
DisentangledLoss<T> disentangledLossAndGradient(const Parameters<T>& params, const std::vector<ShapeSample<T>>& scans,
                                                const Mat<T>& blendweights, Parameters<T>& grad, T weight,
                                                const DisentangledTerms<T>& terms, const ChunkOptions& options = {},
                                                Workspace<T>* workspace = nullptr);

/// The code-table variant's training loss for one shape (train --code-table):
/// the decoder is trained on a free, learned code per training scan (an
/// auto-decoder's), and the encoder to estimate that code:
///  - reconstruction = the decoder loss (lossAndGradient's) with `tableCode` (1 x C);
///  - encoder = encoderWeight * mean over the C entries of (encode(sample) - tableCode)^2,
///    the table entry being the target (this term sends it no gradient).
/// Adds weight * d(reconstruction + encoder)/dParams to grad and
/// weight * d(reconstruction)/d(tableCode) to tableGrad (1 x C).
template <class T>
struct TableTerms {
  T encoderWeight = 0;
  DecoderLoss loss = DecoderLoss::MeanSquared;
};
template <class T>
struct TableLoss {
  T reconstruction = 0, encoder = 0;
};
template <class T>
TableLoss<T> tableLossAndGradient(const Parameters<T>& params, const ShapeSample<T>& sample, const RowVec<T>& tableCode,
                                  Parameters<T>& grad, RowVec<T>& tableGrad, T weight, const TableTerms<T>& terms,
                                  const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// Floating-point operations of one forward pass (multiply-adds count 2) that
/// the network needs, for GFLOP/s reports; the engine's recomputation is not counted.
double encoderForwardFlops(const ModelConfig& config, Index points);
double decoderForwardFlops(const ModelConfig& config, Index points);

}  // namespace st
