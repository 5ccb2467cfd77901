// The training losses of the model's variants, composed from the engine's
// forward and backward passes (model/network.h "passes"): the disentangled
// identity/expression loss of one subject's scans, with its optional
// expression-delta and code-table terms, and the code-table loss of one scan.
// The plain and format-2 losses are the engine's fused batch call
// (batchLossAndGradient). Each is finite-difference tested in double
// (tests/pipeline/train/test_losses.cpp).
//
// Every gradient is added to the caller's buffers (the passes' Accumulate
// mode): a training step sums the losses of its subjects or scans.
#pragma once
#include <vector>

#include "model/network.h"

namespace st {

/// The disentangled variant's training loss for the scans of one subject
/// (S >= 1 samples with their S x E blend weights):
///  - identity = the mean over the scans of the encoder's identity part
///    (code[0, C_id)): one identity per subject, whatever its expressions;
///  - reconstruction = sum over the scans of the decoder loss (decoderLoss's)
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
///  - reconstruction = the decoder loss (decoderLoss's) with `tableCode` (1 x C);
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

}  // namespace st
