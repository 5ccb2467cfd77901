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
  /// Training calls (lossAndGradient, batchLossAndGradient, decoderLossAndGradient with
  /// gradients): keep the first blocks' GEMM outputs ((7 + mlp_ratio) w floats per token
  /// and block, in the workspace) for the backward pass, up to this many bytes per network,
  /// instead of recomputing them per tile: the same results bit for bit, 9-13 % faster
  /// steps (docs/ENGINE.md). 0: recompute every block.
  size_t activationBudget = size_t(256) << 20;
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
/// chunk, independent of the thread count: up to 5 chunks' worth, the fewest tiles of
/// at most 5/4 chunk (1 to 4); more, a multiple of 4 tiles of at most a chunk; equal
/// but for the last, rows rounded up to 16.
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

// ------------------------------------------------------------------ passes
// The engine's forward passes with the state their backward passes need, for
// losses composed outside the engine (pipeline/train/losses.h: the disentangled
// and code-table variants). A pass owns its stored block inputs (N x w per block,
// as the fused calls above), so several may be kept at once; the workspace given
// to a call serves only that call. A pass belongs to the parameters it was run
// with: backward with other parameter values gives a wrong gradient, with
// another model shape a ShapeError.

/// How a backward pass writes its gradients: added to the buffer's contents
/// (Accumulate), or replacing them (Overwrite).
enum class GradientMode { Accumulate, Overwrite };

/// The encoder's forward pass over one point set.
template <class T>
class EncoderPass {
 public:
  EncoderPass();
  ~EncoderPass();
  EncoderPass(EncoderPass&&) noexcept;
  EncoderPass& operator=(EncoderPass&&) noexcept;
  /// The code of the set (1 x C): encode()'s result, bit for bit.
  const RowVec<T>& code() const;
  struct Impl;
  /// (internal)
  const Impl& impl() const { return *impl_; }
  const Impl* implOrNull() const { return impl_.get(); }
  explicit EncoderPass(std::unique_ptr<Impl> impl);

 private:
  std::unique_ptr<Impl> impl_;
};

/// positions/offsets: N x 3 (N >= 1), as encode()'s.
template <class T>
EncoderPass<T> encoderForward(const Parameters<T>& params, const Mat<T>& positions, const Mat<T>& offsets,
                              const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// dL/dParams given dCode = dL/d(pass.code()) (1 x C), into grad (params' layout)
/// as `mode` says. Reads the pass's stored block inputs; the chunk is the forward's.
template <class T>
void encoderBackward(const Parameters<T>& params, const EncoderPass<T>& pass, const std::type_identity_t<RowVec<T>>& dCode,
                     Parameters<T>& grad, GradientMode mode, Workspace<T>* workspace = nullptr);

/// The decoder's forward pass over one point set.
template <class T>
class DecoderPass {
 public:
  DecoderPass();
  ~DecoderPass();
  DecoderPass(DecoderPass&&) noexcept;
  DecoderPass& operator=(DecoderPass&&) noexcept;
  /// N x 3, model units: decode()'s result, bit for bit.
  const Mat<T>& offsets() const;
  /// N x 3: the head's raw output, offsets() / offset_scale, in which the training
  /// losses are defined (and the backward pass's input gradient).
  const Mat<T>& normalisedOffsets() const;
  struct Impl;
  /// (internal)
  const Impl& impl() const { return *impl_; }
  const Impl* implOrNull() const { return impl_.get(); }
  explicit DecoderPass(std::unique_ptr<Impl> impl);

 private:
  std::unique_ptr<Impl> impl_;
};

/// codes/positions as decode()'s (N >= 1).
template <class T>
DecoderPass<T> decoderForward(const Parameters<T>& params, const DecoderCodes<T>& codes, PointsRef<T> positions,
                              const ChunkOptions& options = {}, Workspace<T>* workspace = nullptr);

/// Where decoderBackward writes: either may be null (not wanted). Without parameter
/// gradients the weight-gradient GEMMs are skipped (code fitting).
template <class T>
struct DecoderGradients {
  Parameters<T>* params = nullptr;      ///< dL/dParams, params' layout
  std::vector<Mat<T>>* codes = nullptr;  ///< dL/d(codes.tables), resized like the tables when their shape differs
  GradientMode mode = GradientMode::Accumulate;  ///< for both
};

/// The gradients of a loss given dNormalised = dL/d(pass.normalisedOffsets()) (N x 3).
template <class T>
void decoderBackward(const Parameters<T>& params, const DecoderPass<T>& pass,
                     const std::type_identity_t<Mat<T>>& dNormalised,
                     const DecoderGradients<T>& out, Workspace<T>* workspace = nullptr);

/// A decoder loss (`kind`, as lossAndGradient's) of a pass against target offsets
/// (N x 3, model units) and weight * its gradient with respect to the pass's
/// normalised offsets: the seed of decoderBackward. The loss and gradient are
/// those the fused calls compute, bit for bit.
template <class T>
struct DecoderLossValue {
  T loss = 0;
  Mat<T> gradient;  ///< N x 3
};
template <class T>
DecoderLossValue<T> decoderLoss(const DecoderPass<T>& pass, const std::type_identity_t<Mat<T>>& targetOffsets,
                                DecoderLoss kind, std::type_identity_t<T> weight);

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

/// The bytes of kept activations (ChunkOptions::activationBudget) a training call holds for
/// one network of `blocks` blocks over `tokens` tokens: whole blocks, the first ones that fit.
template <class T>
size_t keptActivationBytes(const ModelConfig& config, Index tokens, Index blocks, const ChunkOptions& options);
/// The bytes of one thread's tile buffers in a workspace whose calls use tiles of up to
/// `rows` rows (each workspace holds one set per thread that has run its tiles).
template <class T>
size_t tileBufferBytes(const ModelConfig& config, Index rows);

/// Floating-point operations of one forward pass (multiply-adds count 2) that
/// the network needs, for GFLOP/s reports; the engine's recomputation is not counted.
double encoderForwardFlops(const ModelConfig& config, Index points);
double decoderForwardFlops(const ModelConfig& config, Index points);

}  // namespace st
