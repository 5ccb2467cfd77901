#include "pipeline/train/losses.h"

#include <cmath>
#include <string>

#include "model/errors.h"

namespace st {

namespace {

template <class T>
void checkDisentangled(const Parameters<T>& params, const std::vector<ShapeSample<T>>& scans, const Mat<T>& blendweights,
                       const Parameters<T>& grad, const DisentangledTerms<T>& terms) {
  const ModelConfig& c = params.config();
  const Index S = Index(scans.size()), Cid = c.identityCodeSize;
  if (S < 1) throw ShapeError("disentangled loss: no scans");
  if (bool(terms.tableIdentity) != bool(terms.tableGrad) ||
      (terms.tableIdentity && (terms.tableIdentity->size() != Cid || terms.tableGrad->size() != Cid)))
    throw ShapeError("disentangled loss: the table identity and its gradient need " + std::to_string(Cid) + " entries");
  if (blendweights.rows() != S)
    throw ShapeError("disentangled loss: " + std::to_string(blendweights.rows()) + " rows of blend weights for " +
                     std::to_string(S) + " scans");
  if (grad.values.size() != params.values.size()) throw ShapeError("disentangled loss: gradient buffer size mismatch");
  if (!(terms.deltaWeight >= T(0)) || !std::isfinite(double(terms.deltaWeight)))
    throw ShapeError("disentangled loss: the expression-delta weight must be finite and >= 0");
  if (terms.deltaWeight > T(0) && S > 1) {
    if (terms.loss != DecoderLoss::MeanSquared)
      throw ShapeError("disentangled loss: the expression-delta term needs the mean-squared loss");
    for (Index s = 1; s < S; ++s)
      if (scans[size_t(s)].decoderPositions.rows() != scans[0].decoderPositions.rows() ||
          scans[size_t(s)].decoderPositions != scans[0].decoderPositions)
        throw ShapeError("disentangled loss: the expression-delta term needs every scan decoded at the same points");
  }
}

}  // namespace

template <class T>
DisentangledLoss<T> disentangledLossAndGradient(const Parameters<T>& params, const std::vector<ShapeSample<T>>& scans,
                                                const Mat<T>& blendweights, Parameters<T>& grad, T weight,
                                                const DisentangledTerms<T>& terms, const ChunkOptions& options,
                                                Workspace<T>* workspace) {
  checkDisentangled(params, scans, blendweights, grad, terms);
  const ModelConfig& c = params.config();
  const Index S = Index(scans.size()), Cid = c.identityCodeSize, Ce = c.expressionCodeSize();
  const T w = terms.deltaWeight;
  const bool delta = w > T(0) && S > 1;
  const Mat<T> X = expressionCodes(params, blendweights);  // checks the model and E
  // The encoders' passes are kept: their backward passes come last, once the decoders'
  // gradients with respect to the pooled identity are known.
  std::vector<EncoderPass<T>> encoders;
  Mat<T> Z(S, c.codeSize);
  for (Index s = 0; s < S; ++s) {
    const ShapeSample<T>& sc = scans[size_t(s)];
    encoders.push_back(encoderForward(params, sc.encoderPositions, sc.encoderOffsets, options, workspace));
    Z.row(s) = encoders.back().code();
  }
  const RowVec<T> identity = terms.tableIdentity ? *terms.tableIdentity : RowVec<T>(Z.leftCols(Cid).colwise().mean());
  DisentangledLoss<T> out;
  auto codeOf = [&](Index s) {
    RowVec<T> code(c.codeSize);
    code.head(Cid) = identity;
    code.tail(Ce) = X.row(s);
    return DecoderCodes<T>::global(code);
  };
  // The delta term's gradient with respect to D_s is (1 + w) r_s - w / (S - 1) sum_{t != s} r_t
  // (r: the residuals): the decoder loss of scan s, weighted 1 + w, against its target moved by
  // w / ((1 + w)(S - 1)) sum_{t != s} r_t, which is fixed at this point. So every scan's decoder
  // pass runs first (and is kept), then each one's backward pass.
  std::vector<DecoderPass<T>> decoders;
  std::vector<Mat<T>> residual;  // with the delta term: D_s - Y_s, model units
  Mat<T> residualSum;
  if (delta) {
    const T scale = T(1) / T(c.offsetScale);
    for (Index s = 0; s < S; ++s) {
      decoders.push_back(decoderForward(params, codeOf(s), scans[size_t(s)].decoderPositions, options, workspace));
      residual.push_back(decoders.back().offsets() - scans[size_t(s)].decoderOffsets);
      residualSum = s == 0 ? residual[0] : Mat<T>(residualSum + residual.back());
      out.reconstruction += (residual.back() * scale).array().square().mean();
    }
    for (Index s = 0; s < S; ++s)
      for (Index t = s + 1; t < S; ++t)
        out.delta += w / T(S - 1) * ((residual[size_t(s)] - residual[size_t(t)]) * scale).array().square().mean();
  }
  Mat<T> dX = Mat<T>::Zero(S, Ce);
  RowVec<T> dIdentity = RowVec<T>::Zero(Cid);
  for (Index s = 0; s < S; ++s) {
    const ShapeSample<T>& sc = scans[size_t(s)];
    std::vector<Mat<T>> cg;
    const DecoderGradients<T> into{&grad, &cg, GradientMode::Accumulate};
    if (delta) {
      const T shift = w / ((T(1) + w) * T(S - 1));
      const Mat<T> target = sc.decoderOffsets + shift * (residualSum - residual[size_t(s)]);
      const DecoderPass<T>& pass = decoders[size_t(s)];
      decoderBackward(params, pass, decoderLoss(pass, target, terms.loss, weight * (T(1) + w)).gradient, into,
                      workspace);
      decoders[size_t(s)] = DecoderPass<T>();  // its memory is no longer needed
    } else {
      const DecoderPass<T> pass = decoderForward(params, codeOf(s), sc.decoderPositions, options, workspace);
      const DecoderLossValue<T> l = decoderLoss(pass, sc.decoderOffsets, terms.loss, weight);
      out.reconstruction += l.loss;
      decoderBackward(params, pass, l.gradient, into, workspace);
    }
    dIdentity += cg[0].row(0).head(Cid);
    dX.row(s) = cg[0].row(0).tail(Ce);
  }
  for (Index s = 0; s < S; ++s) {
    const RowVec<T> miss = Z.row(s).tail(Ce) - X.row(s);
    out.expression += terms.expressionWeight * miss.squaredNorm() / T(Ce);
    RowVec<T> dz(c.codeSize);
    if (terms.tableIdentity) {  // the encoder estimates the table's identity; the decoder's gradient goes to the table
      const RowVec<T> off = Z.row(s).head(Cid) - identity;
      out.identity += terms.expressionWeight * off.squaredNorm() / T(Cid);
      dz.head(Cid) = (weight * T(2) * terms.expressionWeight / T(Cid)) * off;
    } else {
      dz.head(Cid) = dIdentity / T(S);
    }
    dz.tail(Ce) = (weight * T(2) * terms.expressionWeight / T(Ce)) * miss;
    encoderBackward(params, encoders[size_t(s)], dz, grad, GradientMode::Accumulate, workspace);
  }
  expressionCodesBackward(params, blendweights, dX, grad, T(1));
  if (terms.tableGrad) *terms.tableGrad += dIdentity;
  return out;
}

template <class T>
TableLoss<T> tableLossAndGradient(const Parameters<T>& params, const ShapeSample<T>& sample, const RowVec<T>& tableCode,
                                  Parameters<T>& grad, RowVec<T>& tableGrad, T weight, const TableTerms<T>& terms,
                                  const ChunkOptions& options, Workspace<T>* workspace) {
  const Index C = params.config().codeSize;
  if (grad.values.size() != params.values.size()) throw ShapeError("tableLossAndGradient: gradient buffer size mismatch");
  if (tableCode.size() != C || tableGrad.size() != C)
    throw ShapeError("tableLossAndGradient: the table code and its gradient need " + std::to_string(C) + " entries");
  const EncoderPass<T> encoder = encoderForward(params, sample.encoderPositions, sample.encoderOffsets, options, workspace);
  TableLoss<T> out;
  {
    const DecoderPass<T> decoder =
        decoderForward(params, DecoderCodes<T>::global(tableCode), sample.decoderPositions, options, workspace);
    const DecoderLossValue<T> l = decoderLoss(decoder, sample.decoderOffsets, terms.loss, weight);
    out.reconstruction = l.loss;
    std::vector<Mat<T>> dcode;
    decoderBackward(params, decoder, l.gradient, DecoderGradients<T>{&grad, &dcode, GradientMode::Accumulate},
                    workspace);
    tableGrad += dcode[0].row(0);
  }
  const RowVec<T> miss = encoder.code() - tableCode;
  out.encoder = terms.encoderWeight * miss.squaredNorm() / T(C);
  encoderBackward(params, encoder, RowVec<T>((weight * T(2) * terms.encoderWeight / T(C)) * miss), grad,
                  GradientMode::Accumulate, workspace);
  return out;
}

#define ST_INSTANTIATE_LOSSES(T)                                                                                    \
  template struct DisentangledTerms<T>;                                                                             \
  template struct DisentangledLoss<T>;                                                                              \
  template DisentangledLoss<T> disentangledLossAndGradient<T>(const Parameters<T>&, const std::vector<ShapeSample<T>>&, \
                                                              const Mat<T>&, Parameters<T>&, T,                    \
                                                              const DisentangledTerms<T>&, const ChunkOptions&,    \
                                                              Workspace<T>*);                                      \
  template struct TableTerms<T>;                                                                                    \
  template struct TableLoss<T>;                                                                                     \
  template TableLoss<T> tableLossAndGradient<T>(const Parameters<T>&, const ShapeSample<T>&, const RowVec<T>&,      \
                                                Parameters<T>&, RowVec<T>&, T, const TableTerms<T>&,               \
                                                const ChunkOptions&, Workspace<T>*);
ST_INSTANTIATE_LOSSES(float)
ST_INSTANTIATE_LOSSES(double)

}  // namespace st
