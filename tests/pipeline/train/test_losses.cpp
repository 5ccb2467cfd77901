// The variants' training losses (pipeline/train/losses.h), composed from the
// engine's passes: finite-difference gradients in double for every term, and
// the checks of their arguments.
#include <gtest/gtest.h>

#include "model/errors.h"
#include "pipeline/train/losses.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

using test::randomSample;
using test::tinyDisentangled;

/// A smaller disentangled model than tinyConfig's: the subject-loss tests' finite differences
/// evaluate the whole loss 4 times per parameter.
ModelConfig smallDisentangled() {
  ModelConfig c = test::narrowConfig(tinyDisentangled(), 1);
  c.expressionInputs = 2;
  return c;
}

/// What disentangledLossAndGradient says it computes, by forward passes only, times 0.5 (the
/// tests' weight): the pooled identity, each scan decoded with its expression code, the encoders'
/// expression estimate and, over the pairs, the decoded changes against the targets' changes.
double subjectLossByForwardPasses(const Parameters<double>& p, const std::vector<ShapeSample<double>>& scans,
                                  const MatD& e, const ChunkOptions& opt, double expressionWeight,
                                  double deltaWeight) {
  const ModelConfig& c = p.config();
  const Index S = Index(scans.size()), Cid = c.identityCodeSize, Ce = c.expressionCodeSize();
  MatD Z(S, c.codeSize);
  for (Index s = 0; s < S; ++s) Z.row(s) = encode(p, scans[size_t(s)].encoderPositions, scans[size_t(s)].encoderOffsets, opt);
  const RowVec<double> id = Z.leftCols(Cid).colwise().mean();
  const MatD X = expressionCodes(p, e);
  std::vector<MatD> r;
  double loss = 0;
  for (Index s = 0; s < S; ++s) {
    RowVec<double> code(c.codeSize);
    code << id, X.row(s);
    const MatD raw = decode(p, DecoderCodes<double>::global(code), scans[size_t(s)].decoderPositions, opt);
    r.push_back((raw - scans[size_t(s)].decoderOffsets) / c.offsetScale);
    loss += r.back().array().square().mean();
    loss += expressionWeight * (Z.row(s).tail(Ce) - X.row(s)).squaredNorm() / double(Ce);
  }
  if (deltaWeight != 0.0)
    for (size_t s = 0; s < size_t(S); ++s)
      for (size_t t = s + 1; t < size_t(S); ++t)
        loss += deltaWeight / double(S - 1) * (r[s] - r[t]).array().square().mean();
  return 0.5 * loss;
}

TEST(Disentangled, SubjectLossGradientMatchesFiniteDifferences) {
  const ModelConfig c = smallDisentangled();
  Parameters<double> p = test::randomParameters(c, 29);
  const std::vector<ShapeSample<double>> scans = {randomSample(4, 5, 300), randomSample(3, 4, 310),
                                                  randomSample(5, 3, 320)};
  const MatD e = test::randomMat(3, 2, 330, 0.7);
  ChunkOptions opt;
  opt.chunk = 2;
  const double ew = 3.0;
  auto forward = [&](double expressionWeight) {
    return subjectLossByForwardPasses(p, scans, e, opt, expressionWeight, 0.0);
  };
  Parameters<double> g(p.layout);
  const auto l = disentangledLossAndGradient(p, scans, e, g, 0.5, DisentangledTerms<double>{.expressionWeight = ew}, opt);
  EXPECT_NEAR(0.5 * (l.reconstruction + l.expression), forward(ew), 1e-12);
  EXPECT_GT(l.expression, 0.0);
  // everything before the expression MLP: the gradient of the whole loss
  const Index exprBegin = p.layout->decExpression[0].weight;
  const auto num = test::numericGradient([&] { return forward(ew); }, p.values.data(), size_t(exprBegin), 1e-5);
  for (const TensorSlot& t : p.layout->tensors()) {
    if (t.offset >= exprBegin) continue;
    EXPECT_LT(test::relativeError(g.values.data() + t.offset, num.data() + t.offset, size_t(t.size()), 1e-9), 1e-6)
        << t.name;
  }
  // the expression MLP: the reconstruction's gradient only (the expression term's target stops there)
  const size_t nExpr = g.values.size() - size_t(exprBegin);
  const auto numExpr = test::numericGradient([&] { return forward(0.0); }, p.values.data() + exprBegin, nExpr, 1e-5);
  EXPECT_LT(test::relativeError(g.values.data() + exprBegin, numExpr.data(), nExpr), 1e-6);
  // the identity is shared: permuting the scans changes nothing
  const std::vector<ShapeSample<double>> swapped = {scans[2], scans[0], scans[1]};
  MatD eSwapped(3, 2);
  eSwapped << e.row(2), e.row(0), e.row(1);
  Parameters<double> g3(p.layout);
  const auto l3 = disentangledLossAndGradient(p, swapped, eSwapped, g3, 0.5, DisentangledTerms<double>{.expressionWeight = ew}, opt);
  EXPECT_NEAR(l3.reconstruction, l.reconstruction, 1e-12);
  EXPECT_LT(test::relativeError(g3.values.data(), g.values.data(), g.values.size()), 1e-12);
  EXPECT_THROW(disentangledLossAndGradient(p, scans, MatD(test::randomMat(2, 2, 1)), g, 1.0, DisentangledTerms<double>{}, opt), ShapeError);
}

TEST(Disentangled, ExpressionDeltaGradientMatchesFiniteDifferences) {
  ModelConfig c = smallDisentangled();
  c.offsetScale = 0.8;  // the term is in normalised offsets
  Parameters<double> p = test::randomParameters(c, 31);
  // three scans of one subject at the same decoder points, each with its own targets and encoder input
  std::vector<ShapeSample<double>> scans = {randomSample(4, 5, 500), randomSample(3, 5, 510), randomSample(5, 5, 520)};
  for (ShapeSample<double>& s : scans) s.decoderPositions = scans[0].decoderPositions;
  const MatD e = test::randomMat(3, 2, 530, 0.7);
  ChunkOptions opt;
  opt.chunk = 2;
  const double ew = 1.5, dw = 2.5;
  auto forward = [&](double expressionWeight, double deltaWeight) {
    return subjectLossByForwardPasses(p, scans, e, opt, expressionWeight, deltaWeight);
  };
  Parameters<double> g(p.layout);
  const auto l = disentangledLossAndGradient(p, scans, e, g, 0.5,
                                             DisentangledTerms<double>{.expressionWeight = ew, .deltaWeight = dw}, opt);
  EXPECT_NEAR(0.5 * (l.reconstruction + l.expression + l.delta), forward(ew, dw), 1e-12);
  EXPECT_GT(l.delta, 1e-3);
  // without the term: the same reconstruction, no delta
  Parameters<double> g0(p.layout);
  const auto l0 = disentangledLossAndGradient(p, scans, e, g0, 0.5, DisentangledTerms<double>{.expressionWeight = ew}, opt);
  EXPECT_NEAR(l0.reconstruction, l.reconstruction, 1e-12);
  EXPECT_EQ(l0.delta, 0.0);
  const Index exprBegin = p.layout->decExpression[0].weight;
  const auto num = test::numericGradient([&] { return forward(ew, dw); }, p.values.data(), size_t(exprBegin), 1e-5);
  for (const TensorSlot& t : p.layout->tensors()) {
    if (t.offset >= exprBegin) continue;
    EXPECT_LT(test::relativeError(g.values.data() + t.offset, num.data() + t.offset, size_t(t.size()), 1e-9), 1e-6)
        << t.name;
  }
  const size_t nExpr = g.values.size() - size_t(exprBegin);
  const auto numExpr =
      test::numericGradient([&] { return forward(0.0, dw); }, p.values.data() + exprBegin, nExpr, 1e-5);
  EXPECT_LT(test::relativeError(g.values.data() + exprBegin, numExpr.data(), nExpr), 1e-6);
  // the term changes the gradient
  EXPECT_GT(test::relativeError(g.values.data(), g0.values.data(), g.values.size()), 1e-3);
  // refused: points that differ, the distance loss, a negative weight
  std::vector<ShapeSample<double>> moved = scans;
  moved[1].decoderPositions(2, 1) += 1e-3;
  EXPECT_THROW(disentangledLossAndGradient(p, moved, e, g, 1.0,
                                           DisentangledTerms<double>{.expressionWeight = ew, .deltaWeight = dw}, opt),
               ShapeError);
  EXPECT_NO_THROW(disentangledLossAndGradient(p, moved, e, g, 1.0, DisentangledTerms<double>{.expressionWeight = ew}, opt));  // no term: any points
  EXPECT_THROW(disentangledLossAndGradient(p, scans, e, g, 1.0,
                                           DisentangledTerms<double>{ew, DecoderLoss::MeanDistance, nullptr, nullptr, dw},
                                           opt),
               ShapeError);
  EXPECT_THROW(disentangledLossAndGradient(p, scans, e, g, 1.0,
                                           DisentangledTerms<double>{.expressionWeight = ew, .deltaWeight = -1.0}, opt),
               ShapeError);
}

TEST(CodeTable, TableLossGradientMatchesFiniteDifferences) {
  const ModelConfig c = test::narrowConfig(test::tinyConfig(), 1);
  Parameters<double> p = test::randomParameters(c, 41);
  const ShapeSample<double> s = randomSample(5, 6, 400);
  RowVec<double> table = test::randomMat(1, c.codeSize, 42);
  const RowVec<double> target = table;  // the encoder term's target: no gradient reaches the table through it
  ChunkOptions opt;
  opt.chunk = 2;
  const double ew = 2.0;
  auto forward = [&](double encoderWeight) {
    const MatD raw = decode(p, DecoderCodes<double>::global(table), s.decoderPositions, opt);
    const double rec = ((raw - s.decoderOffsets) / c.offsetScale).array().square().mean();
    const RowVec<double> z = encode(p, s.encoderPositions, s.encoderOffsets, opt);
    return 0.5 * (rec + encoderWeight * (z - target).squaredNorm() / double(c.codeSize));
  };
  Parameters<double> g(p.layout);
  RowVec<double> gt = RowVec<double>::Zero(c.codeSize);
  const TableLoss<double> l = tableLossAndGradient(p, s, table, g, gt, 0.5, TableTerms<double>{ew}, opt);
  EXPECT_NEAR(0.5 * (l.reconstruction + l.encoder), forward(ew), 1e-12);
  EXPECT_GT(l.encoder, 0.0);
  const auto num = test::numericGradient([&] { return forward(ew); }, p.values.data(), p.values.size(), 1e-5);
  for (const TensorSlot& t : p.layout->tensors())
    EXPECT_LT(test::relativeError(g.values.data() + t.offset, num.data() + t.offset, size_t(t.size()), 1e-9), 1e-6)
        << t.name;
  const auto numTable = test::numericGradient([&] { return forward(ew); }, table.data(), size_t(table.size()), 1e-5);
  EXPECT_LT(test::relativeError(gt.data(), numTable.data(), numTable.size()), 1e-6);
  // the encoder's tensors get the estimate term only, the decoder's the reconstruction only: with the
  // encoder's own code as the table entry the estimate term vanishes and this is lossAndGradient
  const RowVec<double> own = encode(p, s.encoderPositions, s.encoderOffsets, opt);
  Parameters<double> g2(p.layout), g3(p.layout);
  RowVec<double> gt2 = RowVec<double>::Zero(c.codeSize);
  const TableLoss<double> l2 = tableLossAndGradient(p, s, own, g2, gt2, 1.0, TableTerms<double>{ew}, opt);
  EXPECT_NEAR(l2.encoder, 0.0, 1e-24);
  EXPECT_NEAR(l2.reconstruction, lossAndGradient(p, s, g3, 1.0, opt), 1e-12);
  const Index decBegin = p.layout->decPosition[0].weight;
  for (size_t i = 0; i < size_t(decBegin); ++i) ASSERT_EQ(g2.values[i], 0.0) << i;
  EXPECT_LT(test::relativeError(g2.values.data() + decBegin, g3.values.data() + decBegin,
                                g2.values.size() - size_t(decBegin)),
            1e-12);
  RowVec<double> wrong = RowVec<double>::Zero(c.codeSize + 1);
  EXPECT_THROW(tableLossAndGradient(p, s, table, g, wrong, 1.0, TableTerms<double>{ew}, opt), ShapeError);
}

TEST(CodeTable, DisentangledTableIdentityGradientMatchesFiniteDifferences) {
  const ModelConfig c = smallDisentangled();
  Parameters<double> p = test::randomParameters(c, 43);
  const std::vector<ShapeSample<double>> scans = {randomSample(4, 5, 500), randomSample(3, 4, 510)};
  const MatD e = test::randomMat(2, 2, 520, 0.7);
  const Index Cid = c.identityCodeSize, Ce = c.expressionCodeSize();
  RowVec<double> table = test::randomMat(1, Cid, 44, 0.3);
  const RowVec<double> target = table;
  ChunkOptions opt;
  opt.chunk = 2;
  const double ew = 3.0;
  auto forward = [&](double expressionWeight) {
    const MatD X = expressionCodes(p, e);
    double loss = 0;
    for (Index s = 0; s < 2; ++s) {
      const RowVec<double> z = encode(p, scans[size_t(s)].encoderPositions, scans[size_t(s)].encoderOffsets, opt);
      RowVec<double> code(c.codeSize);
      code << table, X.row(s);
      const MatD raw = decode(p, DecoderCodes<double>::global(code), scans[size_t(s)].decoderPositions, opt);
      loss += ((raw - scans[size_t(s)].decoderOffsets) / c.offsetScale).array().square().mean();
      loss += expressionWeight * (z.tail(Ce) - X.row(s)).squaredNorm() / double(Ce);
      loss += expressionWeight * (z.head(Cid) - target).squaredNorm() / double(Cid);
    }
    return 0.5 * loss;
  };
  Parameters<double> g(p.layout);
  RowVec<double> gt = RowVec<double>::Zero(Cid);
  const auto l = disentangledLossAndGradient(
      p, scans, e, g, 0.5, DisentangledTerms<double>{.expressionWeight = ew, .tableIdentity = &table, .tableGrad = &gt}, opt);
  EXPECT_NEAR(0.5 * (l.reconstruction + l.expression + l.identity), forward(ew), 1e-12);
  EXPECT_GT(l.identity, 0.0);
  const Index exprBegin = p.layout->decExpression[0].weight;
  // steps of 1e-4 and 1e-3 (the 5-point stencil is 4th order): the gradients upstream of the identity are ~1e-6
  // here, where a 1e-5 step's rounding noise would show
  const auto num = test::numericGradient([&] { return forward(ew); }, p.values.data(), size_t(exprBegin), 1e-4);
  const auto coarse = test::numericGradient([&] { return forward(ew); }, p.values.data(), size_t(exprBegin), 1e-3);
  for (const TensorSlot& t : p.layout->tensors()) {
    if (t.offset >= exprBegin) continue;
    const bool upstream = t.name.rfind("decoder.style.", 0) == 0;  // the shared style MLP, fed by the identity
    EXPECT_LT(test::relativeError(g.values.data() + t.offset, (upstream ? coarse : num).data() + t.offset,
                                  size_t(t.size()), 1e-9),
              1e-6)
        << t.name;
  }
  const auto numTable = test::numericGradient([&] { return forward(ew); }, table.data(), size_t(Cid), 1e-3);
  EXPECT_LT(test::relativeError(gt.data(), numTable.data(), numTable.size()), 1e-6);
  RowVec<double> wrong = RowVec<double>::Zero(Cid + 1);
  EXPECT_THROW(disentangledLossAndGradient(
                   p, scans, e, g, 0.5,
                   DisentangledTerms<double>{.expressionWeight = ew, .tableIdentity = &table, .tableGrad = &wrong}, opt),
               ShapeError);
}

}  // namespace
}  // namespace st
