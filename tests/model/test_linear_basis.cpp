// The linear basis of format-2 models (model/linear_basis.h): its offsets at
// vertices and inside triangles, their gradient against finite differences
// (double), the ridge fit against the normal equations; and the engine's two
// hooks for it: a fixed code head in lossAndGradient, the offsets' gradient from
// decoderLossAndGradient.
#include <gtest/gtest.h>
#include <tbb/parallel_for.h>

#include <Eigen/Cholesky>

#include "model/errors.h"
#include "model/linear_basis.h"
#include "model/network.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

using test::checkedParameters;
using test::gather;
using test::numericGradient;
using test::numericGradientAt;
using test::randomMat;
using test::randomParameters;
using test::relativeError;
using test::tinyConfig;

LinearBasis<double> randomBasis(Index V, Index L, uint64_t seed) {
  return {randomMat(V, 3, seed, 0.3), randomMat(3 * V, L, seed + 1)};
}

/// Vertices and points inside triangles, corners in [0, V).
std::vector<SurfacePoint> somePoints(Index V, size_t n, uint64_t seed) {
  Rng rng(seed);
  std::vector<SurfacePoint> p;
  for (size_t i = 0; i < n; ++i) {
    if (i % 3 == 0) {
      p.push_back(SurfacePoint::atVertex(Index(rng.next() % uint64_t(V))));
      continue;
    }
    const float a = float(rng.uniform()), b = float(rng.uniform()) * (1 - a);
    p.push_back({{Index(rng.next() % uint64_t(V)), Index(rng.next() % uint64_t(V)), Index(rng.next() % uint64_t(V))},
                 {a, b, 1 - a - b}});
  }
  return p;
}

TEST(LinearBasis, OffsetsAreTheInterpolatedMeanPlusModes) {
  const LinearBasis<double> b = randomBasis(5, 3, 1);
  const MatD a = randomMat(2, 3, 3);
  const std::vector<SurfacePoint> pts = {SurfacePoint::atVertex(4), {{0, 2, 3}, {0.25f, 0.5f, 0.25f}}};
  const MatD out = linearOffsets(b, pts, a, {1, 0});
  // by hand: vertex 4 with code 1; the second point with code 0
  Eigen::RowVector3d v4 = b.mean.row(4) + (b.modes.middleRows(12, 3) * a.row(1).transpose()).transpose();
  EXPECT_LT((out.row(0) - v4).norm(), 1e-12);
  Eigen::RowVector3d mix = Eigen::RowVector3d::Zero();
  const double w[3] = {0.25, 0.5, 0.25};
  const Index c[3] = {0, 2, 3};
  for (int k = 0; k < 3; ++k)
    mix += w[k] * (b.mean.row(c[k]) + (b.modes.middleRows(3 * c[k], 3) * a.row(0).transpose()).transpose());
  EXPECT_LT((out.row(1) - mix).norm(), 1e-12);
  // one code for all points when codeOf is empty
  EXPECT_EQ(linearOffsets(b, pts, MatD(a.row(0))).row(1), out.row(1));
}

TEST(LinearBasis, GradientMatchesFiniteDifferences) {
  const Index V = 6, L = 4;
  const LinearBasis<double> b = randomBasis(V, L, 10);
  const std::vector<SurfacePoint> pts = somePoints(V, 14, 11);
  std::vector<int32_t> codeOf;
  for (size_t i = 0; i < pts.size(); ++i) codeOf.push_back(int32_t(i % 3));
  MatD a = randomMat(3, L, 12);
  const MatD g = randomMat(Index(pts.size()), 3, 13);  // dLoss/dOffsets of loss = sum(g .* offsets)
  MatD analytic;
  linearOffsetsBackward(b, pts, g, codeOf, analytic);
  auto f = [&] { return linearOffsets(b, pts, a, codeOf).cwiseProduct(g).sum(); };
  const std::vector<double> numeric = numericGradient(f, a.data(), size_t(a.size()));
  EXPECT_LT(relativeError(analytic.data(), numeric.data(), numeric.size()), 1e-9);
  // the backward pass adds to what is there
  MatD twice = analytic;
  linearOffsetsBackward(b, pts, g, codeOf, twice);
  EXPECT_LT((twice - 2 * analytic).cwiseAbs().maxCoeff(), 1e-12);
}

TEST(LinearBasis, FitSolvesTheRidgeNormalEquations) {
  const Index V = 9, L = 5;
  const LinearBasis<double> b = randomBasis(V, L, 20);
  const std::vector<SurfacePoint> pts = somePoints(V, 30, 21);
  const MatD truth = randomMat(1, L, 22);
  // exact data: the coefficients come back (the ridge is 1e-6 of the mean diagonal)
  const MatD exact = linearOffsets(b, pts, truth);
  EXPECT_LT((fitLinearCoefficients(b, pts, exact) - RowVec<double>(truth)).cwiseAbs().maxCoeff(), 1e-4);
  // noisy data: the normal equations, built here point by point from the interpolated modes
  const MatD noisy = exact + randomMat(Index(pts.size()), 3, 23, 0.1);
  MatD G = MatD::Zero(L, L);
  Eigen::VectorXd rhs = Eigen::VectorXd::Zero(L);
  for (size_t i = 0; i < pts.size(); ++i) {
    MatD B = MatD::Zero(3, L);
    Eigen::Vector3d r = noisy.row(Index(i)).transpose();
    for (int k = 0; k < 3; ++k) {
      B += double(pts[i].weight[k]) * b.modes.middleRows(3 * pts[i].corner[k], 3);
      r -= double(pts[i].weight[k]) * b.mean.row(pts[i].corner[k]).transpose();
    }
    G += B.transpose() * B;
    rhs += B.transpose() * r;
  }
  G.diagonal().array() += 1e-6 * G.trace() / double(L);
  const Eigen::VectorXd expect = G.ldlt().solve(rhs);
  EXPECT_LT((fitLinearCoefficients(b, pts, noisy).transpose() - expect).cwiseAbs().maxCoeff(), 1e-10);
  // one point is an under-determined fit: the ridge keeps it finite
  EXPECT_TRUE(fitLinearCoefficients(b, {SurfacePoint::atVertex(2)}, MatD(noisy.topRows(1))).allFinite());
}

TEST(LinearBasis, OneFitServesManyOffsetSetsBitForBit) {
  // the factorisation made once: each set's coefficients are those of a fit of its own,
  // bit for bit, in float and double, whether the fits run at once or as one batch (in any
  // order), over several blocks of the basis' rows (kFitBlock = 256 points)
  const Index V = 40, L = 7;
  const LinearBasis<double> b = randomBasis(V, L, 40);
  const LinearBasis<float> bf = b.cast<float>();
  const std::vector<SurfacePoint> pts = somePoints(V, 600, 41);
  const LinearFit<double> fit(b, pts);
  const LinearFit<float> fitf(bf, pts);
  std::vector<MatD> sets;
  std::vector<Mat<float>> setsf;
  for (uint64_t k = 0; k < 6; ++k) {
    sets.push_back(randomMat(Index(pts.size()), 3, 50 + k));
    setsf.emplace_back(sets.back().cast<float>());
  }
  std::vector<RowVec<double>> got(sets.size());
  std::vector<RowVec<float>> gotf(sets.size());
  tbb::parallel_for(size_t(0), sets.size(), [&](size_t k) {
    got[k] = fit(sets[k]);
    gotf[k] = fitf(setsf[k]);
  });
  std::vector<const MatD*> all, reversed;
  std::vector<const Mat<float>*> allf;
  for (size_t k = 0; k < sets.size(); ++k) {
    all.push_back(&sets[k]);
    reversed.insert(reversed.begin(), &sets[k]);
    allf.push_back(&setsf[k]);
  }
  const std::vector<RowVec<double>> batch = fit(all), back = fit(reversed);
  const std::vector<RowVec<float>> batchf = fitf(allf);
  ASSERT_EQ(batch.size(), sets.size());
  ASSERT_EQ(batchf.size(), sets.size());
  for (size_t k = 0; k < sets.size(); ++k) {
    EXPECT_EQ(got[k], fitLinearCoefficients(b, pts, sets[k])) << k;
    EXPECT_EQ(gotf[k], fitLinearCoefficients(bf, pts, setsf[k])) << k;
    EXPECT_EQ(batch[k], got[k]) << k;
    EXPECT_EQ(back[sets.size() - 1 - k], got[k]) << k;
    EXPECT_EQ(batchf[k], gotf[k]) << k;
    if (k > 0) {
      EXPECT_NE(got[k], got[0]);  // the sets give different coefficients
    }
  }
  // the same set twice in one batch: the same coefficients twice; an empty batch: none
  const std::vector<RowVec<double>> twice = fit(std::vector<const MatD*>{&sets[2], &sets[2]});
  EXPECT_EQ(twice[0], got[2]);
  EXPECT_EQ(twice[1], got[2]);
  EXPECT_TRUE(fit(std::vector<const MatD*>{}).empty());
  EXPECT_EQ(fit.points().size(), pts.size());
  const MatD shortSet = randomMat(Index(pts.size()) - 1, 3, 60);
  EXPECT_THROW(fit(shortSet), ShapeError);
  EXPECT_THROW(fit(std::vector<const MatD*>{&sets[0], &shortSet}), ShapeError);  // one set rejects the batch
  EXPECT_THROW(LinearFit<double>(b, {}), ShapeError);
  EXPECT_THROW(LinearFit<double>(b, {SurfacePoint::atVertex(V)}), ShapeError);
}

TEST(LinearBasis, AFitAtRunsOfVerticesMatchesTheSamePointsWrittenAsWeights) {
  // vertexPoints (runs of consecutive vertices, weights 1, 0, 0) read the basis' rows as one
  // block; the same vertices written with their weight on another corner go point by point:
  // the same bits. Out of order, the same fit to rounding.
  const Index V = 700, L = 6;  // 700 points: three blocks of rows
  const LinearBasis<double> b = randomBasis(V, L, 100);
  const LinearBasis<float> bf = b.cast<float>();
  const std::vector<SurfacePoint> run = vertexPoints(V);
  std::vector<SurfacePoint> weighted, shuffled = run;
  for (Index v = 0; v < V; ++v) weighted.push_back({{(v + 1) % V, v, (v + 2) % V}, {0.f, 1.f, 0.f}});
  Rng rng(101);
  for (size_t i = shuffled.size() - 1; i > 0; --i) std::swap(shuffled[i], shuffled[rng.next() % (i + 1)]);
  const MatD offsets = randomMat(V, 3, 102);
  MatD shuffledOffsets(V, 3);
  for (Index i = 0; i < V; ++i) shuffledOffsets.row(i) = offsets.row(shuffled[size_t(i)].corner[0]);
  const RowVec<double> a = fitLinearCoefficients(b, run, offsets);
  EXPECT_EQ(a, fitLinearCoefficients(b, weighted, offsets));
  EXPECT_LT((fitLinearCoefficients(b, shuffled, shuffledOffsets) - a).cwiseAbs().maxCoeff(),
            1e-10 * (1 + a.cwiseAbs().maxCoeff()));
  const Mat<float> offsetsf = offsets.cast<float>();
  EXPECT_EQ(fitLinearCoefficients(bf, run, offsetsf), fitLinearCoefficients(bf, weighted, offsetsf));
  // a run broken in the middle (one vertex left out) fits as the points it holds
  std::vector<SurfacePoint> gap = run, gapWeighted = weighted;
  gap.erase(gap.begin() + 300);
  gapWeighted.erase(gapWeighted.begin() + 300);
  MatD gapOffsets(V - 1, 3);
  gapOffsets << offsets.topRows(300), offsets.bottomRows(V - 301);
  EXPECT_EQ(fitLinearCoefficients(b, gap, gapOffsets), fitLinearCoefficients(b, gapWeighted, gapOffsets));
  EXPECT_NE(fitLinearCoefficients(b, gap, gapOffsets), a);
}

TEST(LinearBasis, SubtractingOffsetsInPlaceIsTheirDifferenceBitForBit) {
  const Index V = 15, L = 5;
  const LinearBasis<double> b = randomBasis(V, L, 110);
  const LinearBasis<float> bf = b.cast<float>();
  const std::vector<SurfacePoint> pts = somePoints(V, 50, 111);
  std::vector<RowVec<double>> codes;
  std::vector<RowVec<float>> codesf;
  std::vector<MatD> sets, expect;
  std::vector<Mat<float>> setsf, expectf;
  for (uint64_t k = 0; k < 4; ++k) {
    codes.emplace_back(randomMat(1, L, 120 + k));
    codesf.emplace_back(codes.back().cast<float>());
    sets.push_back(randomMat(Index(pts.size()), 3, 130 + k));
    setsf.emplace_back(sets.back().cast<float>());
    expect.push_back(sets.back() - linearOffsets(b, pts, MatD(codes.back())));
    expectf.emplace_back(setsf.back() - linearOffsets(bf, pts, Mat<float>(codesf.back())));
  }
  std::vector<MatD*> rows;
  std::vector<Mat<float>*> rowsf;
  for (size_t k = 0; k < sets.size(); ++k) {
    rows.push_back(&sets[k]);
    rowsf.push_back(&setsf[k]);
  }
  subtractLinearOffsets(b, pts, codes, rows);
  subtractLinearOffsets(bf, pts, codesf, rowsf);
  for (size_t k = 0; k < sets.size(); ++k) {
    EXPECT_EQ(sets[k], expect[k]) << k;
    EXPECT_EQ(setsf[k], expectf[k]) << k;
  }
  // what does not fit: nothing is changed
  const MatD before = sets[0];
  EXPECT_THROW(subtractLinearOffsets(b, pts, {codes[0]}, rows), ShapeError);  // counts differ
  EXPECT_THROW(subtractLinearOffsets(b, pts, {RowVec<double>(randomMat(1, L + 1, 140))}, {rows[0]}),
               ShapeError);  // width
  MatD fewer = randomMat(Index(pts.size()) - 1, 3, 141);
  EXPECT_THROW(subtractLinearOffsets(b, pts, {codes[0], codes[1]}, {rows[0], &fewer}), ShapeError);
  EXPECT_THROW(subtractLinearOffsets(b, {SurfacePoint::atVertex(V)}, {codes[0]}, {rows[0]}), ShapeError);
  EXPECT_EQ(sets[0], before);
}

TEST(LinearBasis, AFitCacheKeepsTheFitForTheSameBasisAndPointsOnly) {
  const Index V = 12, L = 6;
  const LinearBasis<double> b = randomBasis(V, L, 70), other = randomBasis(V, L, 71);
  const std::vector<SurfacePoint> pts = somePoints(V, 40, 72);
  std::vector<SurfacePoint> moved = pts;
  moved[7].weight[0] += 0.125f;
  moved[7].weight[1] -= 0.125f;
  const MatD offsets = randomMat(Index(pts.size()), 3, 73);
  LinearFitCache<double> cache;
  const LinearFit<double>* first = &cache.at(b, pts);
  EXPECT_EQ((*first)(offsets), fitLinearCoefficients(b, pts, offsets));
  EXPECT_EQ(&cache.at(b, std::vector<SurfacePoint>(pts)), first);  // equal points (a copy): kept
  EXPECT_EQ(cache.at(b, pts)(offsets), fitLinearCoefficients(b, pts, offsets));
  // another point, or another basis: a fit of its own
  EXPECT_EQ(cache.at(b, moved)(offsets), fitLinearCoefficients(b, moved, offsets));
  EXPECT_NE(cache.at(b, moved)(offsets), fitLinearCoefficients(b, pts, offsets));
  EXPECT_EQ(cache.at(other, moved)(offsets), fitLinearCoefficients(other, moved, offsets));
  EXPECT_EQ(cache.at(b, std::vector<SurfacePoint>(pts.begin(), pts.end() - 1))(offsets.topRows(39)),
            fitLinearCoefficients(b, std::vector<SurfacePoint>(pts.begin(), pts.end() - 1), MatD(offsets.topRows(39))));
}

TEST(LinearBasis, RejectsWhatDoesNotFit) {
  const LinearBasis<double> b = randomBasis(4, 2, 30);
  const MatD a = randomMat(1, 2, 31);
  EXPECT_THROW(linearOffsets(b, {SurfacePoint::atVertex(4)}, a), ShapeError);                    // corner outside
  EXPECT_THROW(linearOffsets(b, {SurfacePoint::atVertex(0)}, randomMat(1, 3, 32)), ShapeError);  // width
  EXPECT_THROW(linearOffsets(b, {SurfacePoint::atVertex(0)}, a, {1}), ShapeError);               // code index
  EXPECT_THROW(linearOffsets(b, {SurfacePoint::atVertex(0)}, a, {0, 0}), ShapeError);            // count
  EXPECT_THROW(fitLinearCoefficients(b, {}, MatD(0, 3)), ShapeError);
  EXPECT_THROW(fitLinearCoefficients(b, {SurfacePoint::atVertex(0)}, randomMat(2, 3, 33)), ShapeError);
  const LinearBasis<double> bad{randomMat(4, 3, 34), randomMat(11, 2, 35)};
  EXPECT_THROW(bad.validate(), ShapeError);
  // the file layout is the transpose, and back, in blocks of 256 rows (here 3 V = 600: three)
  EXPECT_EQ(LinearBasis<double>::fromModeMajor(b.mean, b.modeMajor()).modes, b.modes);
  const LinearBasis<double> wide = randomBasis(200, 7, 36);
  const MatD fileLayout = wide.modeMajor();
  EXPECT_EQ(fileLayout, MatD(wide.modes.transpose()));
  EXPECT_EQ(LinearBasis<double>::fromModeMajor(wide.mean, fileLayout).modes, wide.modes);
}

TEST(LinearBasis, FixedCodeHeadReplacesTheEncodersEntries) {
  Parameters<double> p = randomParameters(tinyConfig(), 40);  // code 5
  ShapeSample<double> s{randomMat(7, 3, 41), randomMat(7, 3, 42, 0.5), randomMat(9, 3, 43), randomMat(9, 3, 44, 0.5)};
  ChunkOptions opt;
  opt.chunk = 4;
  const RowVec<double> head = randomMat(1, 2, 45);
  // the loss is the decoder's at [head ; encoder code[2, 5)]
  Parameters<double> g(p.layout);
  const double loss = lossAndGradient<double>(p, s, g, 1.0, opt, nullptr, DecoderLoss::MeanSquared, &head);
  RowVec<double> z = encode(p, s.encoderPositions, s.encoderOffsets, opt);
  z.head(2) = head;
  EXPECT_NEAR(loss,
              decoderLossAndGradient<double>(p, DecoderCodes<double>::global(z), s.decoderPositions, s.decoderOffsets,
                                             nullptr, nullptr, 0.0, opt),
              1e-12);
  // and every parameter's gradient is that loss's (the head is a constant)
  auto f = [&] {
    Parameters<double> scratch(p.layout);
    return lossAndGradient<double>(p, s, scratch, 0.0, opt, nullptr, DecoderLoss::MeanSquared, &head);
  };
  const std::vector<size_t> at = checkedParameters(*p.layout);
  const std::vector<double> num = numericGradientAt(f, p.values.data(), at, 1e-5);
  EXPECT_LT(relativeError(gather(g.values.data(), at).data(), num.data(), at.size(), 1e-9), 1e-6);
  // a head as long as the code: the encoder gets no gradient at all
  const RowVec<double> whole = randomMat(1, 5, 46);
  Parameters<double> gw(p.layout);
  lossAndGradient<double>(p, s, gw, 1.0, opt, nullptr, DecoderLoss::MeanSquared, &whole);
  const Index encEnd = p.layout->decPosition[0].weight;  // the encoder's tensors come first
  EXPECT_EQ(Eigen::Map<const RowVec<double>>(gw.values.data(), encEnd).cwiseAbs().maxCoeff(), 0.0);
  const RowVec<double> tooLong = randomMat(1, 6, 47);
  EXPECT_THROW(lossAndGradient<double>(p, s, gw, 1.0, opt, nullptr, DecoderLoss::MeanSquared, &tooLong), ShapeError);
}

TEST(LinearBasis, DecoderReportsTheOffsetsGradient) {
  Parameters<double> p = randomParameters(tinyConfig(), 50);
  const MatD pos = randomMat(11, 3, 51);
  MatD target = randomMat(11, 3, 52, 0.5);
  const DecoderCodes<double> codes = DecoderCodes<double>::global(randomMat(1, 5, 53));
  ChunkOptions opt;
  opt.chunk = 4;
  for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance}) {
    MatD dOffsets;
    std::vector<MatD> cg;
    decoderLossAndGradient<double>(p, codes, pos, target, nullptr, &cg, 0.5, opt, nullptr, kind, &dOffsets);
    ASSERT_EQ(dOffsets.rows(), 11);
    // the loss depends on (decoded - target): its gradient in the decoded offsets is minus that in the target
    auto f = [&] {
      return decoderLossAndGradient<double>(p, codes, pos, target, nullptr, nullptr, 0.0, opt, nullptr, kind);
    };
    const std::vector<double> num = numericGradient(f, target.data(), size_t(target.size()), 1e-5);
    const MatD minus = -dOffsets / 0.5;  // without the weight
    EXPECT_LT(relativeError(minus.data(), num.data(), num.size()), 1e-7);
    // asking for it alone runs the backward pass too
    MatD alone;
    decoderLossAndGradient<double>(p, codes, pos, target, nullptr, nullptr, 0.5, opt, nullptr, kind, &alone);
    EXPECT_LT((alone - dOffsets).cwiseAbs().maxCoeff(), 1e-15);
  }
}

}  // namespace
}  // namespace st
