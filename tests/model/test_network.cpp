// The whole network: finite-difference gradients (double) for all parameters
// and the codes; chunked == one-shot, forward and backward; 1 vs 2 threads;
// float vs double; stored vs recomputed decoding; code variants that must agree.
#include <gtest/gtest.h>
#include <tbb/global_control.h>
#include <tbb/task_arena.h>

#include "model/network.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

using test::checkedEntries;
using test::checkedParameters;
using test::gather;
using test::numericGradient;
using test::numericGradientAt;
using test::randomMat;
using test::randomParameters;
using test::randomSample;
using test::relativeError;
using test::tinyConfig;

template <class T>
ShapeSample<T> castSample(const ShapeSample<double>& s) {
  return {s.encoderPositions.cast<T>(), s.encoderOffsets.cast<T>(), s.decoderPositions.cast<T>(),
          s.decoderOffsets.cast<T>()};
}

double maxRel(const MatD& a, const MatD& b) { return (a - b).norm() / std::max(b.norm(), 1e-30); }

TEST(Network, FullGradientMatchesFiniteDifferences) {
  Parameters<double> p = randomParameters(tinyConfig(), 5);
  const ShapeSample<double> s = randomSample(9, 11, 100);
  ChunkOptions opt;
  opt.chunk = 4;  // several tiles in every pass
  for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance}) {
    Parameters<double> g(p.layout);
    lossAndGradient<double>(p, s, g, 1.0, opt, nullptr, kind);
    auto f = [&] {
      Parameters<double> scratch(p.layout);
      return lossAndGradient<double>(p, s, scratch, 0.0, opt, nullptr, kind);
    };
    // h = 1e-5: with 1e-4 the stencil (+-2h) moves one of the style MLP's ReLUs across its kink
    std::vector<double> analytic, numeric;  // over all checked entries
    for (const TensorSlot& t : p.layout->tensors()) {
      const std::vector<size_t> at = checkedEntries(size_t(t.offset), size_t(t.offset + t.size()));
      const std::vector<double> num = numericGradientAt(f, p.values.data(), at, 1e-5);
      const std::vector<double> ana = gather(g.values.data(), at);
      EXPECT_LT(relativeError(ana.data(), num.data(), at.size(), 1e-9), 1e-6)
          << t.name << (kind == DecoderLoss::MeanDistance ? " (distance)" : " (squared)");
      analytic.insert(analytic.end(), ana.begin(), ana.end());
      numeric.insert(numeric.end(), num.begin(), num.end());
    }
    EXPECT_LT(relativeError(analytic.data(), numeric.data(), numeric.size()), 1e-7);
  }
  // the distance loss is the mean per-point distance of the reconstruction, in normalised units
  Parameters<double> scratch(p.layout);
  const double dist = lossAndGradient<double>(p, s, scratch, 0.0, opt, nullptr, DecoderLoss::MeanDistance);
  DecoderCodes<double> codes;
  codes.tables = {MatD(encode(p, s.encoderPositions, s.encoderOffsets, opt))};
  const MatD r = (decode(p, codes, s.decoderPositions, opt) - s.decoderOffsets) / p.config().offsetScale;
  EXPECT_NEAR(dist, r.rowwise().norm().mean(), 1e-9);
}

TEST(Network, CodeGradientsForGlobalMixedAndLocalCodes) {
  Parameters<double> p = randomParameters(tinyConfig(), 6);
  const Index n = 13;
  const MatD pos = randomMat(n, 3, 40), target = randomMat(n, 3, 41, 0.5);
  ChunkOptions opt;
  opt.chunk = 5;
  std::vector<DecoderCodes<double>> variants(3);
  variants[0].tables = {randomMat(1, 5, 42)};
  variants[1].tables = {randomMat(1, 5, 43), randomMat(1, 5, 44)};  // style mixing
  variants[2].tables = {randomMat(3, 5, 45)};                       // local codes
  for (Index i = 0; i < n; ++i) variants[2].tokenCode.push_back(int32_t(i % 3));
  for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance})
    for (auto& codes : variants) {
      Parameters<double> pg(p.layout);
      std::vector<MatD> cg;
      decoderLossAndGradient<double>(p, codes, pos, target, &pg, &cg, 1.0, opt, nullptr, kind);
      auto f = [&] {
        return decoderLossAndGradient<double>(p, codes, pos, target, nullptr, nullptr, 0.0, opt, nullptr, kind);
      };
      // without parameter gradients (code fitting skips their GEMMs): the same code gradients
      std::vector<MatD> codeOnly;
      decoderLossAndGradient<double>(p, codes, pos, target, nullptr, &codeOnly, 1.0, opt, nullptr, kind);
      for (size_t t = 0; t < codes.tables.size(); ++t)
        EXPECT_LT((codeOnly[t] - cg[t]).cwiseAbs().maxCoeff(), 1e-12 * (1 + cg[t].cwiseAbs().maxCoeff()));
      for (size_t t = 0; t < codes.tables.size(); ++t) {
        MatD& tab = codes.tables[t];
        const auto num = numericGradient(f, tab.data(), size_t(tab.size()));
        EXPECT_LT(relativeError(cg[t].data(), num.data(), num.size()), 1e-6) << "table " << t;
      }
      // and the decoder's own parameters (style layers in particular)
      const std::vector<size_t> at = checkedParameters(*p.layout, size_t(p.layout->decPosition[0].weight));
      const std::vector<double> num = numericGradientAt(f, p.values.data(), at);
      EXPECT_LT(relativeError(gather(pg.values.data(), at).data(), num.data(), at.size()), 1e-6);
    }
  // the mean distance is what it says, in normalised units
  const auto codes = variants[0];
  const MatD raw = decode(p, codes, pos, opt) / p.config().offsetScale;
  const double expect = (raw - target / p.config().offsetScale).rowwise().norm().mean();
  EXPECT_NEAR(decoderLossAndGradient<double>(p, codes, pos, target, nullptr, nullptr, 0.0, opt, nullptr,
                                             DecoderLoss::MeanDistance),
              expect, 1e-9);
}

TEST(Network, ChunkedEqualsOneShotInFloat) {
  ModelConfig c = tinyConfig();
  c.width = 16;
  c.heads = 4;
  c.codeSize = 8;
  const Parameters<float> p = randomParameters(c, 7, 0.1).cast<float>();
  const Index n = 1500;
  const ShapeSample<float> s = castSample<float>(randomSample(n, n, 200));
  ChunkOptions one;
  one.chunk = n;
  const RowVec<float> z = encode(p, s.encoderPositions, s.encoderOffsets, one);
  const Mat<float> off = decode(p, DecoderCodes<float>::global(z), s.decoderPositions, one);
  Parameters<float> g(p.layout);
  lossAndGradient(p, s, g, 1.0f, one);
  for (Index chunk : {Index(1), Index(7), Index(1000), n}) {
    ChunkOptions o;
    o.chunk = chunk;
    const RowVec<float> zc = encode(p, s.encoderPositions, s.encoderOffsets, o);
    EXPECT_LT(maxRel(zc.cast<double>(), z.cast<double>()), 1e-5) << "chunk " << chunk;
    const Mat<float> oc = decode(p, DecoderCodes<float>::global(z), s.decoderPositions, o);
    EXPECT_LT(maxRel(oc.cast<double>(), off.cast<double>()), 1e-5) << "chunk " << chunk;
    Parameters<float> gc(p.layout);
    lossAndGradient(p, s, gc, 1.0f, o);
    const Eigen::Map<const Eigen::VectorXf> a(gc.values.data(), Index(gc.values.size())),
        b(g.values.data(), Index(g.values.size()));
    EXPECT_LT((a - b).norm() / b.norm(), 1e-5) << "chunk " << chunk;
  }
}

/// tinyConfig (width 8: the products on Eigen) and at width 16 with one head (every
/// block product and the attention's a multiple of 16 wide: on model/gemm.h's kernel
/// where AVX-512 has it).
std::vector<ModelConfig> bothProductPaths() {
  ModelConfig wide = tinyConfig();
  wide.width = 16;
  wide.heads = 1;
  return {tinyConfig(), wide};
}

TEST(Network, RecomputedDecodeEqualsStoredDecode) {
  for (const ModelConfig& c : bothProductPaths()) {
    SCOPED_TRACE(c.width);
    const Parameters<float> p = randomParameters(c, 8).cast<float>();
    const Mat<float> pos = randomMat(300, 3, 50).cast<float>();
    const auto codes = DecoderCodes<float>::global(randomMat(1, 5, 51).cast<float>());
    ChunkOptions stored, streamed;
    stored.chunk = streamed.chunk = 64;
    streamed.memoryBudget = 0;  // forces the recompute path
    const Mat<float> a = decode(p, codes, pos, stored), b = decode(p, codes, pos, streamed);
    EXPECT_EQ((a - b).cwiseAbs().maxCoeff(), 0.0f);  // same tiles, same arithmetic: bit-identical
  }
}

TEST(Network, OneAndTwoThreadsAreBitIdentical) {
  for (const ModelConfig& c : bothProductPaths()) {
    SCOPED_TRACE(c.width);
    const Parameters<float> p = randomParameters(c, 9).cast<float>();
    const ShapeSample<float> s = castSample<float>(randomSample(700, 600, 300));
    ChunkOptions o;
    o.chunk = 32;
    auto run = [&](int threads) {
      tbb::task_arena arena(threads);
      Parameters<float> g(p.layout);
      float loss = 0;
      arena.execute([&] { loss = lossAndGradient(p, s, g, 1.0f, o); });
      g.values.push_back(loss);
      return g.values;
    };
    const auto a = run(1), b = run(2);
    ASSERT_EQ(a.size(), b.size());
    for (const TensorSlot& ts : p.layout->tensors())
      for (Index k = 0; k < ts.size(); ++k)
        ASSERT_EQ(a[size_t(ts.offset + k)], b[size_t(ts.offset + k)]) << ts.name << "[" << k << "]";
    EXPECT_EQ(a.back(), b.back()) << "loss";
  }
}

TEST(Network, FloatAgreesWithDouble) {
  const Parameters<double> pd = randomParameters(tinyConfig(), 10, 0.1);
  const Parameters<float> pf = pd.cast<float>();
  const ShapeSample<double> sd = randomSample(200, 150, 400);
  const ShapeSample<float> sf = castSample<float>(sd);
  const RowVec<double> zd = encode(pd, sd.encoderPositions, sd.encoderOffsets);
  const RowVec<float> zf = encode(pf, sf.encoderPositions, sf.encoderOffsets);
  EXPECT_LT(maxRel(zf.cast<double>(), zd), 1e-4);
  const MatD od = decode(pd, DecoderCodes<double>::global(zd), sd.decoderPositions);
  const Mat<float> of = decode(pf, DecoderCodes<float>::global(zd.cast<float>()), sf.decoderPositions);
  EXPECT_LT(maxRel(of.cast<double>(), od), 1e-4);
}

TEST(Network, MixingWithOneCodeEverywhereEqualsGlobalDecode) {
  const Parameters<double> p = randomParameters(tinyConfig(), 11);
  const MatD pos = randomMat(40, 3, 60);
  const MatD z = randomMat(1, 5, 61);
  DecoderCodes<double> mixed;
  mixed.tables = {z, z};
  DecoderCodes<double> local;
  local.tables = {MatD(2, 5)};
  local.tables[0] << z, randomMat(1, 5, 62);
  local.tokenCode.assign(40, 0);
  const MatD ref = decode(p, DecoderCodes<double>::global(z), pos);
  EXPECT_LT(maxRel(decode(p, mixed, pos), ref), 1e-14);
  EXPECT_LT(maxRel(decode(p, local, pos), ref), 1e-14);
  // a different code in the second block changes the result
  mixed.tables[1] = randomMat(1, 5, 63);
  EXPECT_GT(maxRel(decode(p, mixed, pos), ref), 1e-6);
}

TEST(Network, DecodedSetIsTheContext) {
  // Decoding is a set function: permuting the points permutes the offsets,
  // while decoding a subset alone changes them (the context shrank).
  const Parameters<double> p = randomParameters(tinyConfig(), 12);
  const MatD pos = randomMat(30, 3, 70);
  const auto codes = DecoderCodes<double>::global(randomMat(1, 5, 71));
  const MatD all = decode(p, codes, pos);
  MatD rev = pos.colwise().reverse();
  const MatD outRev = decode(p, codes, rev);
  EXPECT_LT(maxRel(MatD(outRev.colwise().reverse()), all), 1e-12);
  const MatD half = decode(p, codes, MatD(pos.topRows(15)));
  EXPECT_GT(maxRel(half, MatD(all.topRows(15))), 1e-6);
}

TEST(Network, DecodingAgainstItsOwnContextIsTheDecode) {
  // MODEL-SPEC "Decoding against a context": the set's own context gives decode's
  // result bit for bit (the same tiles and arithmetic), from the stored and the
  // recomputed paths alike.
  const Parameters<float> p = randomParameters(tinyConfig(), 15).cast<float>();
  const Mat<float> pos = randomMat(300, 3, 80).cast<float>();
  DecoderCodes<float> mixed;
  mixed.tables = {randomMat(1, 5, 81).cast<float>(), randomMat(1, 5, 82).cast<float>()};
  for (const DecoderCodes<float>& codes : {DecoderCodes<float>::global(randomMat(1, 5, 83).cast<float>()), mixed}) {
    ChunkOptions stored, streamed;
    stored.chunk = streamed.chunk = 64;
    streamed.memoryBudget = 0;
    const Mat<float> ref = decode(p, codes, pos, stored);
    const DecoderContext<float> a = decoderContext(p, codes, pos, stored), b = decoderContext(p, codes, pos, streamed);
    ASSERT_EQ(a.attention.size(), 2u);
    EXPECT_EQ(a.points, 300);
    for (size_t k = 0; k < 2; ++k) EXPECT_EQ((a.attention[k] - b.attention[k]).cwiseAbs().maxCoeff(), 0.0f);
    EXPECT_EQ((decode(p, codes, pos, a, stored) - ref).cwiseAbs().maxCoeff(), 0.0f);
  }
}

TEST(Network, AZeroOffsetHeadDecodesToZeroAndOnlyThen) {
  // a format-2 model that trained no steps: its network's offsets are exactly zero, and
  // decode returns them without running the blocks; a bias alone gives its constant
  // (the blocks ran, and W = 0 passes none of them on); a non-finite position runs them
  Parameters<float> p = randomParameters(tinyConfig(), 16).cast<float>();
  const LinearSlot& head = p.layout->decOffset[3];
  std::fill(p.data() + head.weight, p.data() + head.weight + Index(head.in) * head.out, 0.0f);
  std::fill(p.data() + head.bias, p.data() + head.bias + head.out, 0.0f);
  const Mat<float> pos = randomMat(200, 3, 84).cast<float>();
  DecoderCodes<float> mixed;
  mixed.tables = {randomMat(1, 5, 85).cast<float>(), randomMat(1, 5, 86).cast<float>()};
  ChunkOptions opt;
  opt.chunk = 64;
  for (const DecoderCodes<float>& codes : {DecoderCodes<float>::global(randomMat(1, 5, 87).cast<float>()), mixed}) {
    EXPECT_EQ(decode(p, codes, pos, opt), Mat<float>::Zero(200, 3));
    EXPECT_EQ(decode(p, codes, pos, decoderContext(p, codes, pos, opt), opt), Mat<float>::Zero(200, 3));
  }
  const DecoderCodes<float> one = DecoderCodes<float>::global(randomMat(1, 5, 87).cast<float>());
  Parameters<float> biased = p;
  biased.data()[head.bias + 1] = 0.25f;
  const Mat<float> b = decode(biased, one, pos, opt);
  const float expect = 0.25f * float(p.config().offsetScale);
  EXPECT_EQ(b.col(1), Eigen::VectorXf::Constant(200, expect));
  EXPECT_EQ(b.col(0), Eigen::VectorXf::Zero(200));
  biased.data()[head.bias + 1] = 0.0f;
  biased.data()[head.weight] = 1e-3f;  // one weight: the offsets vary over the points
  const Mat<float> w = decode(biased, one, pos, opt);
  EXPECT_GT(w.col(0).cwiseAbs().maxCoeff(), 0.0f);
  EXPECT_GT(w.col(0).maxCoeff() - w.col(0).minCoeff(), 0.0f);
  Mat<float> bad = pos;
  bad(3, 1) = std::numeric_limits<float>::quiet_NaN();
  const Mat<float> out = decode(p, one, bad, opt);
  EXPECT_FALSE(out.allFinite());
  // the fitting call (code gradients, no parameter gradients) skips the blocks too: the
  // same loss, output gradient and (zero) code gradient as the full pass, which runs
  // when parameter gradients are asked for
  const Mat<float> target = randomMat(200, 3, 89).cast<float>();
  for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance})
    for (const DecoderCodes<float>& codes : {one, mixed}) {
      Parameters<float> pg(p.layout);
      std::vector<Mat<float>> fullCode, fitCode;
      Mat<float> fullOut, fitOut;
      const float full = decoderLossAndGradient<float>(p, codes, pos, target, &pg, &fullCode, 0.5f, opt, nullptr,
                                                       kind, &fullOut);
      const float fit =
          decoderLossAndGradient<float>(p, codes, pos, target, nullptr, &fitCode, 0.5f, opt, nullptr, kind, &fitOut);
      EXPECT_EQ(fit, full);
      EXPECT_GT(fit, 0.0f);
      EXPECT_EQ(fitOut, fullOut);
      ASSERT_EQ(fitCode.size(), codes.tables.size());
      ASSERT_EQ(fullCode.size(), codes.tables.size());
      for (size_t t = 0; t < fitCode.size(); ++t) {
        EXPECT_EQ(fitCode[t], fullCode[t]);
        EXPECT_EQ(fitCode[t], Mat<float>::Zero(codes.tables[t].rows(), codes.tables[t].cols()));
      }
    }
}

TEST(Network, PointsDecodedAgainstAContextGetTheirOffsetInThatSet) {
  // a subset (a crop, a chunk, a map's texels at the vertices) decoded against the
  // full set's context gives the full decode's rows, whatever else is decoded with it
  const Parameters<double> p = randomParameters(tinyConfig(), 16);
  const MatD pos = randomMat(60, 3, 90);
  const auto codes = DecoderCodes<double>::global(randomMat(1, 5, 91));
  const MatD all = decode(p, codes, pos);
  const DecoderContext<double> ctx = decoderContext(p, codes, pos);
  const MatD crop = decode(p, codes, MatD(pos.middleRows(10, 20)), ctx);
  EXPECT_LT(maxRel(crop, MatD(all.middleRows(10, 20))), 1e-13);
  MatD withOthers(25, 3);
  withOthers << pos.middleRows(10, 20), randomMat(5, 3, 92);
  EXPECT_LT(maxRel(MatD(decode(p, codes, withOthers, ctx).topRows(20)), MatD(all.middleRows(10, 20))), 1e-13);
  // without the context, the crop is its own set and differs
  EXPECT_GT(maxRel(decode(p, codes, MatD(pos.middleRows(10, 20))), MatD(all.middleRows(10, 20))), 1e-6);
  // a context of another model shape is refused
  DecoderContext<double> bad = ctx;
  bad.attention.pop_back();
  EXPECT_THROW(decode(p, codes, pos, bad), ShapeError);
  bad = ctx;
  bad.attention[0].resize(3, 3);
  EXPECT_THROW(decode(p, codes, pos, bad), ShapeError);
  EXPECT_THROW(decoderContext(p, codes, MatD(0, 3)), ShapeError);
}

// ---------------------------------------------------------------- batches
std::vector<ShapeSample<double>> randomBatch(uint64_t seed) {
  // sets of different sizes, so that tiles hold several sets and cut through some
  return {randomSample(5, 7, seed), randomSample(9, 4, seed + 10), randomSample(17, 12, seed + 20),
          randomSample(1, 1, seed + 30)};
}

TEST(Batch, EqualsTheSumOfItsShapesLosses) {
  const Parameters<double> p = randomParameters(tinyConfig(), 21);
  const std::vector<ShapeSample<double>> shapes = randomBatch(400);
  const Index C = p.config().codeSize;
  std::vector<RowVec<double>> partial, whole;
  for (size_t s = 0; s < shapes.size(); ++s) {
    partial.push_back(randomMat(1, 3, 500 + s));
    whole.push_back(randomMat(1, C, 600 + s));
  }
  for (Index chunk : {3, 8, 256})
    for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance})
      for (const std::vector<RowVec<double>>* heads :
           std::vector<const std::vector<RowVec<double>>*>{nullptr, &partial, &whole}) {
        ChunkOptions o;
        o.chunk = chunk;
        Parameters<double> gb(p.layout), gs(p.layout);
        const double lb = batchLossAndGradient<double>(p, shapes, gb, 0.25, o, nullptr, kind, heads);
        double ls = 0;
        for (size_t s = 0; s < shapes.size(); ++s) {
          if (heads && (*heads)[s].size() == C) {  // the code is the head: the decoder alone
            ls += decoderLossAndGradient<double>(p, DecoderCodes<double>::global((*heads)[s]), shapes[s].decoderPositions,
                                         shapes[s].decoderOffsets, &gs, static_cast<std::vector<MatD>*>(nullptr),
                                         0.25, o, nullptr, kind);
          } else {
            ls += lossAndGradient<double>(p, shapes[s], gs, 0.25, o, nullptr, kind, heads ? &(*heads)[s] : nullptr);
          }
        }
        const std::string what = "chunk " + std::to_string(chunk) + (kind == DecoderLoss::MeanDistance ? " distance" : "") +
                                 (heads == &partial ? " partial heads" : heads == &whole ? " whole heads" : "");
        EXPECT_NEAR(lb, ls, 1e-12 * std::abs(ls)) << what;
        EXPECT_LT(relativeError(gb.values.data(), gs.values.data(), gs.values.size()), 1e-11) << what;
        if (heads == &whole) {  // the encoder is not run: its gradient is exactly zero
          for (Index i = 0; i < p.layout->decPosition[0].weight; ++i) ASSERT_EQ(gb.values[size_t(i)], 0.0) << what;
        }
      }
}

TEST(Batch, GradientMatchesFiniteDifferences) {
  const Parameters<double> p = randomParameters(tinyConfig(), 22);
  const std::vector<ShapeSample<double>> shapes = randomBatch(700);
  ChunkOptions o;
  o.chunk = 8;
  Parameters<double> g(p.layout);
  batchLossAndGradient<double>(p, shapes, g, 1.0, o);
  Parameters<double> q = p;
  auto f = [&] {
    Parameters<double> scratch(q.layout);
    return batchLossAndGradient<double>(q, shapes, scratch, 0.0, o);
  };
  for (const TensorSlot& t : p.layout->tensors()) {
    const std::vector<size_t> at = checkedEntries(size_t(t.offset), size_t(t.offset + t.size()));
    const std::vector<double> num = numericGradientAt(f, q.values.data(), at, 1e-5);
    const std::vector<double> ana = gather(g.values.data(), at);
    // floor 1e-4: where a tensor's checked entries have no gradient (a style ReLU off for
    // every shape's code: 0 analytic, ~1e-11 of stencil rounding), the check is absolute
    EXPECT_LT(relativeError(ana.data(), num.data(), at.size(), 1e-4), 1e-6) << t.name;
  }
}

TEST(Batch, FloatAgreesWithSumAndThreadCountDoesNotMatter) {
  const Parameters<float> p = randomParameters(tinyConfig(), 23).cast<float>();
  std::vector<ShapeSample<float>> shapes;
  for (uint64_t s = 0; s < 6; ++s) shapes.push_back(castSample<float>(randomSample(40 + Index(s) * 7, 90 - Index(s) * 5, 800 + 10 * s)));
  auto run = [&](int threads) {
    tbb::task_arena arena(threads);
    Parameters<float> g(p.layout);
    float loss = 0;
    arena.execute([&] { loss = batchLossAndGradient<float>(p, shapes, g, 1.0f); });
    g.values.push_back(loss);
    return g.values;
  };
  const auto a = run(1), b = run(2);
  ASSERT_EQ(a, b);  // fixed tiles and slabs: bit-identical
  Parameters<float> gs(p.layout);
  float ls = 0;
  for (const ShapeSample<float>& s : shapes) ls += lossAndGradient(p, s, gs, 1.0f);
  EXPECT_NEAR(a.back(), ls, 1e-5f * ls);
  const std::vector<double> ad(a.begin(), a.end() - 1), sd(gs.values.begin(), gs.values.end());
  EXPECT_LT(relativeError(ad.data(), sd.data(), sd.size()), 1e-5);
}

TEST(Batch, RejectsBadBatches) {
  const Parameters<double> p = randomParameters(tinyConfig(), 24);
  Parameters<double> g(p.layout);
  EXPECT_THROW(batchLossAndGradient<double>(p, {}, g, 1.0), ShapeError);
  std::vector<ShapeSample<double>> shapes = randomBatch(900);
  const std::vector<RowVec<double>> heads(2, RowVec<double>::Zero(3));
  EXPECT_THROW(batchLossAndGradient<double>(p, shapes, g, 1.0, {}, nullptr, DecoderLoss::MeanSquared, &heads),
               ShapeError);
  shapes[1].decoderOffsets = MatD::Zero(3, 3);
  EXPECT_THROW(batchLossAndGradient<double>(p, shapes, g, 1.0), ShapeError);
  shapes[1].decoderOffsets = MatD::Zero(0, 3);
  shapes[1].decoderPositions = MatD::Zero(0, 3);
  EXPECT_THROW(batchLossAndGradient<double>(p, shapes, g, 1.0), ShapeError);
}

TEST(Batch, ChunkSpreadsSmallBatchesOverEqualTiles) {
  EXPECT_EQ(batchChunk(1040, 256), 272);  // 5 tiles of 256 would be uneven: 4 tiles (3 x 272 + 224)
  EXPECT_EQ(batchChunk(1024, 256), 256);
  EXPECT_EQ(batchChunk(1300, 256), 176);  // 4 tiles would be over 5/4 of the chunk: 8 (7 x 176 + 68)
  EXPECT_EQ(batchChunk(16, 256), 16);     // one tile
  EXPECT_EQ(batchChunk(260, 256), 272);   // a gradient group of 4 ICT scans: one tile, not 4 of 80
  EXPECT_EQ(batchChunk(520, 256), 272);   // two (272 + 248), not 256 + 256 + 8
  EXPECT_EQ(batchChunk(800, 256), 272);   // three
  EXPECT_EQ(batchChunk(3024, 256), 256);  // 12 tiles
  EXPECT_EQ(batchChunk(20000, 256), 256);
  for (Index n : {1, 5, 100, 260, 321, 520, 800, 1040, 1280, 1300, 3024, 4100, 20000}) {
    const Index c = batchChunk(n, 256);
    const Index tiles = (n + c - 1) / c;
    EXPECT_EQ(c % 16, 0) << n;
    EXPECT_LE(c, 5 * 256 / 4 + 15) << n;
    EXPECT_LE(tiles, std::max<Index>(4, (n + 255) / 256 + 3)) << n;
    if (n <= 1280) {  // the fewest tiles of at most 5/4 chunk
      EXPECT_EQ(tiles, std::max<Index>(1, (4 * n + 5 * 256 - 1) / (5 * 256))) << n;
    }
  }
}

TEST(Batch, OneSlabCallsAddStraightIntoTheGradient) {
  // A call of one slab (every tile in one task: a gradient group of a few scans) adds into the
  // caller's gradient as it goes, without slab buffers; the buffer's contents must stay under
  // the sum (a gradient group's buffer, a code table's accumulation).
  const Parameters<double> p = randomParameters(tinyConfig(), 25);
  const std::vector<ShapeSample<double>> shapes = randomBatch(950);
  const Parameters<double> start = randomParameters(tinyConfig(), 26);  // any non-zero contents
  for (Index chunk : {3, 256})  // many slabs; one tile, one slab (36 + 24 tokens)
    for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance}) {
      ChunkOptions o;
      o.chunk = chunk;
      Parameters<double> fresh(p.layout), added = start, one(p.layout), oneAdded = start;
      const double lf = batchLossAndGradient<double>(p, shapes, fresh, 0.5, o, nullptr, kind);
      const double la = batchLossAndGradient<double>(p, shapes, added, 0.5, o, nullptr, kind);
      lossAndGradient<double>(p, shapes[2], one, 0.5, o, nullptr, kind);
      lossAndGradient<double>(p, shapes[2], oneAdded, 0.5, o, nullptr, kind);
      for (size_t i = 0; i < added.values.size(); ++i) {
        added.values[i] -= start.values[i];
        oneAdded.values[i] -= start.values[i];
      }
      const std::string what = "chunk " + std::to_string(chunk) + (kind == DecoderLoss::MeanDistance ? " distance" : "");
      EXPECT_EQ(la, lf) << what;
      EXPECT_LT(relativeError(added.values.data(), fresh.values.data(), fresh.values.size()), 1e-12) << what;
      EXPECT_LT(relativeError(oneAdded.values.data(), one.values.data(), one.values.size()), 1e-12) << what;
    }
}

TEST(Network, RejectsMismatchedShapes) {
  const Parameters<double> p = randomParameters(tinyConfig(), 13);
  EXPECT_THROW(encode(p, randomMat(5, 3, 1), randomMat(4, 3, 2)), ShapeError);
  EXPECT_THROW(encode(p, MatD(0, 3), MatD(0, 3)), ShapeError);
  EXPECT_THROW(decode(p, DecoderCodes<double>::global(randomMat(1, 4, 3)), randomMat(5, 3, 4)), ShapeError);
  DecoderCodes<double> bad;
  bad.tables = {randomMat(2, 5, 5)};
  bad.tokenCode = {0, 1, 2};
  EXPECT_THROW(decode(p, bad, randomMat(3, 3, 6)), ShapeError);
}

}  // namespace
}  // namespace st

namespace st {
namespace {

TEST(Network, WorkspaceReuseGivesTheSameResults) {
  // One workspace across calls of different sizes and kinds (buffers only grow;
  // stale rows from a larger call must never leak into a smaller one).
  const Parameters<float> p = randomParameters(tinyConfig(), 14).cast<float>();
  Workspace<float> ws;
  ChunkOptions o;
  o.chunk = 16;
  for (Index n : {Index(300), Index(120), Index(301)}) {
    const ShapeSample<float> s = castSample<float>(randomSample(n, n + 7, 500 + uint64_t(n)));
    Parameters<float> g1(p.layout), g2(p.layout);
    const float l1 = lossAndGradient(p, s, g1, 1.0f, o);
    const float l2 = lossAndGradient(p, s, g2, 1.0f, o, &ws);
    EXPECT_EQ(l1, l2);
    EXPECT_EQ(g1.values, g2.values);
    const RowVec<float> z = encode(p, s.encoderPositions, s.encoderOffsets, o);
    EXPECT_EQ(z, encode(p, s.encoderPositions, s.encoderOffsets, o, &ws));
    const auto codes = DecoderCodes<float>::global(z);
    EXPECT_EQ(decode(p, codes, s.decoderPositions, o), decode(p, codes, s.decoderPositions, o, &ws));
  }
}

}  // namespace
}  // namespace st

namespace st {
namespace {

using test::tinyDisentangled;

TEST(Disentangled, ExpressionCodesAndTheirGradientMatchFiniteDifferences) {
  Parameters<double> p = test::randomParameters(tinyDisentangled(), 21);
  const MatD e = test::randomMat(4, 3, 22), dC = test::randomMat(4, 2, 23);
  Parameters<double> g(p.layout);
  expressionCodesBackward(p, e, dC, g, 0.5);
  auto f = [&] { return 0.5 * expressionCodes(p, e).cwiseProduct(dC).sum(); };
  const auto num = test::numericGradient(f, p.values.data(), p.values.size());
  EXPECT_LT(test::relativeError(g.values.data(), num.data(), num.size()), 1e-8);
  // the decoder's code is [identity ; expression(e)]
  const RowVec<double> id = test::randomMat(1, 4, 24);
  const RowVec<double> code = disentangledCode(p, id, RowVec<double>(e.row(1)));
  EXPECT_EQ(code.head(4), id);
  EXPECT_LT((code.tail(2) - expressionCodes(p, e).row(1)).norm(), 1e-15);
  EXPECT_THROW(expressionCodes(p, test::randomMat(1, 2, 25)), ShapeError);
  const Parameters<double> plain = test::randomParameters(test::tinyConfig(), 26);
  EXPECT_THROW(expressionCodes(plain, e), ShapeError);
}

}  // namespace
}  // namespace st

namespace st {
namespace {

using test::randomMat;
using test::randomParameters;
using test::randomSample;
using test::tinyConfig;

ModelConfig passConfig() { return test::narrowConfig(tinyConfig(), 2); }

TEST(Passes, EncoderBackwardMatchesFiniteDifferences) {
  const Parameters<double> p = randomParameters(passConfig(), 27);
  const ShapeSample<double> s = randomSample(5, 4, 200);
  ChunkOptions opt;
  opt.chunk = 2;
  const RowVec<double> dz = randomMat(1, 5, 28);
  const EncoderPass<double> pass = encoderForward(p, s.encoderPositions, s.encoderOffsets, opt);
  EXPECT_EQ(pass.code(), encode(p, s.encoderPositions, s.encoderOffsets, opt));
  Parameters<double> g(p.layout);
  std::fill(g.values.begin(), g.values.end(), 1.0);  // overwritten
  encoderBackward(p, pass, RowVec<double>(2.0 * dz), g, GradientMode::Overwrite);
  Parameters<double> q = p;
  auto f = [&] { return 2.0 * encode(q, s.encoderPositions, s.encoderOffsets, opt).dot(dz); };
  const auto num = test::numericGradient(f, q.values.data(), q.values.size(), 1e-5);
  EXPECT_LT(test::relativeError(g.values.data(), num.data(), num.size()), 1e-7);
  // the decoder's tensors get nothing
  const Index decBegin = p.layout->decPosition[0].weight;
  for (size_t i = size_t(decBegin); i < g.values.size(); ++i) ASSERT_EQ(g.values[i], 0.0) << i;
  // Accumulate adds to what is there
  Parameters<double> acc(p.layout);
  std::fill(acc.values.begin(), acc.values.end(), 1.0);
  encoderBackward(p, pass, RowVec<double>(2.0 * dz), acc, GradientMode::Accumulate);
  for (size_t i = 0; i < g.values.size(); ++i) ASSERT_NEAR(acc.values[i], 1.0 + g.values[i], 1e-12) << i;
}

TEST(Passes, DecoderBackwardMatchesFiniteDifferencesForParametersAndCodes) {
  const Parameters<double> p = randomParameters(passConfig(), 31);
  const MatD pos = randomMat(7, 3, 32), target = randomMat(7, 3, 33, 0.5);
  DecoderCodes<double> codes;  // local codes: two rows, the points split between them
  codes.tables = {randomMat(2, 5, 34)};
  codes.tokenCode = {0, 1, 1, 0, 1, 0, 0};
  ChunkOptions opt;
  opt.chunk = 3;
  for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance}) {
    const DecoderPass<double> pass = decoderForward(p, codes, pos, opt);
    EXPECT_EQ(pass.offsets(), decode(p, codes, pos, opt));
    EXPECT_LT((pass.normalisedOffsets() * p.config().offsetScale - pass.offsets()).norm(), 1e-14);
    const DecoderLossValue<double> l = decoderLoss(pass, target, kind, 0.5);
    Parameters<double> g(p.layout);
    std::vector<MatD> cg = {MatD::Constant(3, 3, 9.0)};  // another shape: replaced
    decoderBackward(p, pass, l.gradient, DecoderGradients<double>{&g, &cg, GradientMode::Overwrite});
    Parameters<double> q = p;
    DecoderCodes<double> qc = codes;
    auto f = [&] { return 0.5 * decoderLoss(decoderForward(q, qc, pos, opt), target, kind, 1.0).loss; };
    EXPECT_NEAR(l.loss, f() / 0.5, 1e-15);  // the loss value does not depend on the weight
    const auto num = test::numericGradient(f, q.values.data(), q.values.size(), 1e-5);
    EXPECT_LT(test::relativeError(g.values.data(), num.data(), num.size()), 1e-6);
    ASSERT_EQ(cg.size(), 1u);
    ASSERT_EQ(cg[0].rows(), 2);
    const auto numCode = test::numericGradient(f, qc.tables[0].data(), size_t(qc.tables[0].size()), 1e-5);
    EXPECT_LT(test::relativeError(cg[0].data(), numCode.data(), numCode.size()), 1e-6);
    // the code gradient alone (no parameter GEMMs) is the same
    std::vector<MatD> only;
    decoderBackward(p, pass, l.gradient, DecoderGradients<double>{nullptr, &only, GradientMode::Accumulate});
    EXPECT_LT((only[0] - cg[0]).norm(), 1e-14 * cg[0].norm());
  }
}

TEST(Passes, EqualTheFusedCallsBitForBit) {
  // The fused calls are the passes' pieces run in one go: same tiles, same sums.
  const Parameters<float> p = randomParameters(tinyConfig(), 41).cast<float>();
  const ShapeSample<float> s = castSample<float>(randomSample(150, 133, 42));
  ChunkOptions opt;
  opt.chunk = 16;  // 9 tiles, 8 slabs
  Workspace<float> ws;
  for (DecoderLoss kind : {DecoderLoss::MeanSquared, DecoderLoss::MeanDistance}) {
    // the whole shape loss: lossAndGradient
    Parameters<float> fused(p.layout), composed(p.layout);
    const float lf = lossAndGradient(p, s, fused, 0.7f, opt, static_cast<Workspace<float>*>(nullptr), kind);
    const EncoderPass<float> e = encoderForward(p, s.encoderPositions, s.encoderOffsets, opt, &ws);
    ASSERT_EQ(e.code(), encode(p, s.encoderPositions, s.encoderOffsets, opt));
    const DecoderCodes<float> codes = DecoderCodes<float>::global(e.code());
    const DecoderPass<float> d = decoderForward(p, codes, s.decoderPositions, opt, &ws);
    ASSERT_EQ(d.offsets(), decode(p, codes, s.decoderPositions, opt));
    const DecoderLossValue<float> l = decoderLoss(d, s.decoderOffsets, kind, 0.7f);
    EXPECT_EQ(l.loss, lf);
    std::vector<Mat<float>> cg;
    decoderBackward(p, d, l.gradient, DecoderGradients<float>{&composed, &cg}, &ws);
    encoderBackward(p, e, RowVec<float>(cg[0].row(0)), composed, GradientMode::Accumulate, &ws);
    EXPECT_EQ(composed.values, fused.values);
    // the decoder alone, parameters and codes, and codes only: decoderLossAndGradient
    Parameters<float> gf(p.layout);
    std::vector<Mat<float>> cf, cp, cfOnly, cpOnly;
    EXPECT_EQ(decoderLossAndGradient(p, codes, s.decoderPositions, s.decoderOffsets, &gf, &cf, 0.7f, opt, static_cast<Workspace<float>*>(nullptr), kind),
              lf);
    Parameters<float> gp(p.layout);
    decoderBackward(p, d, l.gradient, DecoderGradients<float>{&gp, &cp, GradientMode::Overwrite});
    EXPECT_EQ(gp.values, gf.values);
    EXPECT_EQ(cp[0], cf[0]);
    decoderLossAndGradient(p, codes, s.decoderPositions, s.decoderOffsets, static_cast<Parameters<float>*>(nullptr), &cfOnly, 0.7f, opt, static_cast<Workspace<float>*>(nullptr), kind);
    decoderBackward(p, d, l.gradient, DecoderGradients<float>{nullptr, &cpOnly});
    EXPECT_EQ(cpOnly[0], cfOnly[0]);
  }
}

TEST(Passes, RejectEmptyPassesOtherModelsAndBadGradients) {
  const Parameters<double> p = randomParameters(passConfig(), 51);
  const ShapeSample<double> s = randomSample(6, 5, 52);
  Parameters<double> g(p.layout);
  EXPECT_THROW(encoderBackward(p, EncoderPass<double>(), RowVec<double>::Zero(5), g, GradientMode::Accumulate),
               ShapeError);
  EXPECT_THROW(decoderBackward(p, DecoderPass<double>(), MatD::Zero(5, 3), DecoderGradients<double>{&g}), ShapeError);
  EXPECT_THROW(DecoderPass<double>().offsets(), ShapeError);
  EXPECT_THROW(decoderLoss(DecoderPass<double>(), s.decoderOffsets, DecoderLoss::MeanSquared, 1.0), ShapeError);
  const EncoderPass<double> e = encoderForward(p, s.encoderPositions, s.encoderOffsets);
  const DecoderPass<double> d = decoderForward(p, DecoderCodes<double>::global(e.code()), s.decoderPositions);
  const Parameters<double> other = randomParameters(tinyConfig(), 53);
  Parameters<double> og(other.layout);
  EXPECT_THROW(encoderBackward(other, e, RowVec<double>::Zero(5), og, GradientMode::Accumulate), ShapeError);
  EXPECT_THROW(decoderBackward(other, d, MatD::Zero(5, 3), DecoderGradients<double>{&og}), ShapeError);
  EXPECT_THROW(encoderBackward(p, e, RowVec<double>::Zero(4), g, GradientMode::Accumulate), ShapeError);
  EXPECT_THROW(encoderBackward(p, e, RowVec<double>::Zero(5), og, GradientMode::Accumulate), ShapeError);
  EXPECT_THROW(decoderBackward(p, d, MatD::Zero(4, 3), DecoderGradients<double>{&g}), ShapeError);
  EXPECT_THROW(decoderLoss(d, MatD::Zero(4, 3), DecoderLoss::MeanSquared, 1.0), ShapeError);
  EXPECT_THROW(decoderForward(p, DecoderCodes<double>::global(e.code()), MatD(0, 3)), ShapeError);
}

}  // namespace
}  // namespace st

namespace st {
namespace {

TEST(Network, KeptActivationsChangeNothingButTheWork) {
  // ChunkOptions::activationBudget: none, the first block of each network, all of them;
  // width 8 (plain copies into the kept rows) and 16 (streaming stores, where AVX-512 has them)
  ModelConfig wide = test::tinyConfig();
  wide.width = 16;
  for (const ModelConfig& c : {test::tinyConfig(), wide}) {
    SCOPED_TRACE(c.width);
    const Parameters<float> p = test::randomParameters(c, 61).cast<float>();
    const std::vector<ShapeSample<double>> batch = {test::randomSample(40, 37, 62), test::randomSample(29, 51, 63),
                                                    test::randomSample(55, 20, 64)};
    std::vector<ShapeSample<float>> shapes;
    for (const auto& s : batch) shapes.push_back(castSample<float>(s));
    const size_t row = size_t(7 * c.width + c.mlpRatio * c.width) * sizeof(float);  // kept floats per token
    auto run = [&](size_t budget) {
      ChunkOptions o;
      o.chunk = 16;
      o.activationBudget = budget;
      Parameters<float> one(p.layout), many(p.layout);
      std::vector<Mat<float>> codes;
      const float l1 = lossAndGradient(p, shapes[0], one, 0.5f, o);
      const float l2 = batchLossAndGradient(p, shapes, many, 0.5f, o);
      decoderLossAndGradient(p, DecoderCodes<float>::global(RowVec<float>::Ones(5)), shapes[1].decoderPositions,
                             shapes[1].decoderOffsets, static_cast<Parameters<float>*>(nullptr), &codes, 1.0f, o);
      return std::make_tuple(l1, one.values, l2, many.values, codes[0]);
    };
    const auto none = run(0);
    for (size_t budget : {row * 160, size_t(256) << 20}) {  // 160 rows: one block of the single shapes, none of the batch's
      const auto kept = run(budget);
      EXPECT_EQ(std::get<0>(kept), std::get<0>(none));
      EXPECT_EQ(std::get<1>(kept), std::get<1>(none));
      EXPECT_EQ(std::get<2>(kept), std::get<2>(none));
      EXPECT_EQ(std::get<3>(kept), std::get<3>(none));
      EXPECT_EQ(std::get<4>(kept), std::get<4>(none));
    }
  }
}

}  // namespace
}  // namespace st
