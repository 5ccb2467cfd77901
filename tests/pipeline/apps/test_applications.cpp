// The applications on a small trained model: batch decoding, style mixing,
// interpolation, fitting (global, per region, per vertex), partial and sparse
// encoding, grouped decoding, the code distribution and the input files.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <mutex>

#include "geometry/submesh.h"
#include "io/manifest.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "model/errors.h"
#include "model/init.h"
#include "pipeline/apps/applications.h"
#include "pipeline/data/prepare.h"
#include "pipeline/train/train.h"
#include "tests/common/fixtures.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::expectThrowContaining;
using st::test::TempDir;

// Under ST_TEST_QUICK (test::quickTests) the fixture trains a few steps only and
// the checks of what a well-trained model achieves are skipped (the Release pass
// runs them); everything else runs.
#define ST_NEEDS_TRAINED_MODEL() \
  if (st::test::quickTests()) GTEST_SKIP() << "a quality check: needs the fully trained fixture (ST_TEST_QUICK is set)"

/// One small model trained on a small ICT-bench set, shared by every test here.
class Applications : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new TempDir;
    test::synthIctStore(dir_->path(), 24, 4, 4, 11);
    std::ofstream(dir_->file("small.json"))
        << R"({"width": 32, "heads": 4, "encoder_blocks": 1, "decoder_blocks": 2, "mlp_ratio": 2, "code_size": 16})";
    TrainOptions o;
    o.data = dir_->file("store");
    o.out = dir_->file("model.safetensors");
    o.config = dir_->file("small.json");
    o.steps = st::test::quickTests() ? 30 : 600;
    o.batch = 4;
    o.encoderSamples = 400;
    o.decoderPoints = 600;
    o.learningRate = 1e-3;
    o.warmup = 10;
    o.valEvery = 1000;
    o.quiet = true;
    runTrain(o);
    model_ = new io::Model(io::loadModel(o.out));
    const io::Manifest man = io::readManifest(dir_->file("ict/manifest.json"));
    for (const io::ManifestScan& s : man.scans)
      (s.split == "val" ? val_ : train_).push_back(io::readMesh(s.resolved).vertices);
  }
  static void TearDownTestSuite() {
    delete model_;
    delete dir_;
    model_ = nullptr;
    dir_ = nullptr;
    val_.clear();
    train_.clear();
  }
  static const io::Model& model() { return *model_; }
  static const Mat<float>& canonical() { return model_->canonical.vertices; }
  static RowVec<float> encodeFull(const Mat<float>& mesh) {
    const PointSet in = selectEncoderInput(model(), mesh, {}, "mesh");
    return encode(model().params, in.positions, in.offsets);
  }
  static Mat<float> decodeGlobal(const RowVec<float>& z) {
    return decode(model().params, DecoderCodes<float>::global(z), canonical());
  }
  /// Mean per-vertex distance of decoded offsets to a mesh, over the rows where keep (empty: all).
  static double meanError(const Mat<float>& offsets, const Mat<float>& mesh, const std::vector<char>& keep = {}) {
    const Eigen::VectorXf e = (canonical() + offsets - mesh).rowwise().norm();
    double sum = 0;
    long n = 0;
    for (Index i = 0; i < e.size(); ++i)
      if (keep.empty() || keep[size_t(i)]) {
        sum += e[i];
        ++n;
      }
    return sum / double(n);
  }

  static TempDir* dir_;
  static io::Model* model_;
  static std::vector<Mat<float>> train_, val_;
  TempDir local;
};
TempDir* Applications::dir_ = nullptr;
io::Model* Applications::model_ = nullptr;
std::vector<Mat<float>> Applications::train_, Applications::val_;

TEST_F(Applications, TheTrainedModelUsesItsCode) {
  ST_NEEDS_TRAINED_MODEL();
  // the fixture must be a model whose decodes depend on the code, or the checks below prove little
  const Mat<float> a = decodeGlobal(encodeFull(train_[0])), b = decodeGlobal(encodeFull(train_[5]));
  EXPECT_GT((a - b).rowwise().norm().mean(), 0.05 * (train_[0] - train_[5]).rowwise().norm().mean());
  double full = 0, mean = 0;
  for (const Mat<float>& v : train_) {
    full += meanError(decodeGlobal(encodeFull(v)), v);
    mean += meanError(Mat<float>::Zero(v.rows(), 3), v);
  }
  EXPECT_LT(full, 0.9 * mean);
}

TEST_F(Applications, DecodeBatchEqualsOneByOneInOrderForOneAndTwoThreads) {
  std::vector<DecoderCodes<float>> codes;
  for (size_t i = 0; i < 6; ++i) codes.push_back(DecoderCodes<float>::global(encodeFull(train_[i])));
  io::Mesh topo = model().canonical;
  for (size_t threads : {1, 2}) {
    tbb::global_control limit(tbb::global_control::max_allowed_parallelism, threads);
    std::vector<size_t> order;
    std::vector<Mat<float>> got(codes.size());
    BatchOptions o;
    o.inFlight = 2;
    size_t progressCalls = 0;
    o.progress = [&](size_t done, size_t total) {
      EXPECT_EQ(total, codes.size());
      EXPECT_EQ(done, ++progressCalls);
    };
    decodeBatch(
        model().params, codes, topo,
        [&](size_t i, const io::Mesh& m) {
          order.push_back(i);
          got[i] = m.vertices;
          EXPECT_EQ(m.faces, topo.faces);
        },
        o);
    ASSERT_EQ(order.size(), codes.size());
    for (size_t i = 0; i < order.size(); ++i) EXPECT_EQ(order[i], i);
    for (size_t i = 0; i < codes.size(); ++i) {
      const Mat<float> one = canonical() + decode(model().params, codes[i], canonical());
      EXPECT_EQ((got[i] - one).cwiseAbs().maxCoeff(), 0.0f) << "code " << i << ", " << threads << " threads";
    }
  }
}

TEST_F(Applications, DecodeBatchRethrowsAWriterError) {
  std::vector<DecoderCodes<float>> codes(4, DecoderCodes<float>::global(encodeFull(train_[0])));
  size_t written = 0;
  expectThrowContaining<IoError>(
      [&] {
        decodeBatch(
            model().params, codes, model().canonical,
            [&](size_t i, const io::Mesh&) {
              if (i == 1) throw IoError("disk full");
              ++written;
            },
            {});
      },
      "disk full");
  EXPECT_EQ(written, 1u);
}

TEST_F(Applications, MixWithOneCodeInEveryBlockEqualsDecodeAndBlocksMatter) {
  const RowVec<float> a = encodeFull(val_[0]), b = encodeFull(val_[1]);
  DecoderCodes<float> same;
  same.tables = {a, a};
  EXPECT_EQ((decode(model().params, same, canonical()) - decodeGlobal(a)).cwiseAbs().maxCoeff(), 0.0f);
  DecoderCodes<float> ab, ba;
  ab.tables = {a, b};
  ba.tables = {b, a};
  const Mat<float> mab = decode(model().params, ab, canonical()), mba = decode(model().params, ba, canonical());
  const double scale = (decodeGlobal(a) - decodeGlobal(b)).rowwise().norm().mean();
  EXPECT_GT((mab - mba).rowwise().norm().mean(), 1e-3 * scale);
  EXPECT_GT((mab - decodeGlobal(a)).rowwise().norm().mean(), 1e-3 * scale);
}

TEST_F(Applications, PerVertexAndRegionCodesAllEqualToOneCodeEqualTheGlobalDecode) {
  const RowVec<float> a = encodeFull(train_[0]);
  const Index N = canonical().rows();
  DecoderCodes<float> perVertex, regions;
  perVertex.tables = {a.replicate(N, 1)};
  regions.tables = {a.replicate(3, 1)};
  for (Index i = 0; i < N; ++i) {
    perVertex.tokenCode.push_back(int32_t(i));
    regions.tokenCode.push_back(int32_t(i % 3));
  }
  const Mat<float> global = decodeGlobal(a);
  const float tol = 1e-5f * std::max(1.0f, global.cwiseAbs().maxCoeff());  // float rounding only
  EXPECT_LT((decode(model().params, perVertex, canonical()) - global).cwiseAbs().maxCoeff(), tol);
  EXPECT_LT((decode(model().params, regions, canonical()) - global).cwiseAbs().maxCoeff(), tol);
}

TEST_F(Applications, LocalCodesChangeTheirVerticesMost) {
  // a different code on the vertices with x > 0: those move towards its decode
  const RowVec<float> a = encodeFull(val_[0]), b = encodeFull(val_[1]);
  DecoderCodes<float> local;
  local.tables = {Mat<float>(2, a.size())};
  local.tables[0].row(0) = a;
  local.tables[0].row(1) = b;
  std::vector<char> right(size_t(canonical().rows()));
  for (Index i = 0; i < canonical().rows(); ++i) {
    right[size_t(i)] = canonical()(i, 0) > 0;
    local.tokenCode.push_back(right[size_t(i)] ? 1 : 0);
  }
  const Mat<float> mixed = decode(model().params, local, canonical());
  const Mat<float> da = decodeGlobal(a), db = decodeGlobal(b);
  double rightToB = 0, rightToA = 0, leftToA = 0, leftToB = 0;
  for (Index i = 0; i < canonical().rows(); ++i)
    if (right[size_t(i)]) {
      rightToB += (mixed.row(i) - db.row(i)).norm();
      rightToA += (mixed.row(i) - da.row(i)).norm();
    } else {
      leftToA += (mixed.row(i) - da.row(i)).norm();
      leftToB += (mixed.row(i) - db.row(i)).norm();
    }
  EXPECT_LT(rightToB, rightToA);
  EXPECT_LT(leftToA, leftToB);
}

TEST_F(Applications, InterpolationEndsReproduceTheEndpointDecodes) {
  const RowVec<float> a = encodeFull(val_[0]), b = encodeFull(val_[2]);
  const std::vector<RowVec<float>> codes = interpolateCodes(a, b, 5);
  ASSERT_EQ(codes.size(), 5u);
  EXPECT_EQ(codes.front(), a);
  EXPECT_EQ(codes.back(), b);
  EXPECT_LT((codes[2] - 0.5f * (a + b)).cwiseAbs().maxCoeff(), 1e-6f);
  EXPECT_EQ((decodeGlobal(codes.front()) - decodeGlobal(a)).cwiseAbs().maxCoeff(), 0.0f);
  EXPECT_EQ((decodeGlobal(codes.back()) - decodeGlobal(b)).cwiseAbs().maxCoeff(), 0.0f);
  expectThrowContaining<ValueError>([&] { interpolateCodes(a, b, 1); }, "at least 2");
}

TEST_F(Applications, FitImprovesOnTheEncoderAndPerVertexCodesHalveTheGlobalError) {
  ST_NEEDS_TRAINED_MODEL();
  const Mat<float>& target = train_[3];
  const Mat<float> offsets = target - canonical();
  const RowVec<float> z = encodeFull(target);
  FitOptions o;
  o.points = 0;  // every vertex (the default fits the global code on 4,096)
  o.iterations = 80;
  o.tolerance = 0;
  const double encoderError = meanError(decodeGlobal(z), target);
  const FitResult perVertex = fitCodes(model().params, z, canonical(), offsets, o, nullptr, true);
  ASSERT_EQ(perVertex.stages.size(), 2u);
  const FitStage& global = perVertex.stages[0];
  EXPECT_EQ(global.name, "global");
  EXPECT_EQ(global.iterations, 80);
  EXPECT_EQ(global.stopReason, "iterations");
  EXPECT_NEAR(global.error.front(), encoderError, 1e-3 * encoderError);  // the loss is the mean error
  // the global fit's result is the best code of its stage; the second stage starts from it
  const double globalError = *std::min_element(global.error.begin(), global.error.end());
  EXPECT_LT(globalError, encoderError);
  EXPECT_NEAR(perVertex.stages[1].error.front(), globalError, 1e-3 * globalError);
  EXPECT_EQ(perVertex.codes.tables[0].rows(), canonical().rows());
  const double perVertexError = meanError(decode(model().params, perVertex.codes, canonical()), target);
  EXPECT_LE(perVertexError, 0.5 * globalError);

  // per-region codes: between the two
  std::vector<int32_t> region(size_t(canonical().rows()));
  for (Index i = 0; i < canonical().rows(); ++i)
    region[size_t(i)] = (canonical()(i, 0) > 0 ? 1 : 0) + (canonical()(i, 1) > canonical().col(1).mean() ? 2 : 0);
  const FitResult regions = fitCodes(model().params, z, canonical(), offsets, o, &region);
  EXPECT_EQ(regions.codes.tables[0].rows(), 4);
  EXPECT_LE(meanError(decode(model().params, regions.codes, canonical()), target), globalError * 1.0001);
}

TEST_F(Applications, ALocalPriorKeepsPerVertexCodesNearTheGlobalFitAtSomeCostInFit) {
  ST_NEEDS_TRAINED_MODEL();
  const Mat<float>& target = train_[3];
  const Mat<float> offsets = target - canonical();
  const RowVec<float> z = encodeFull(target);
  const double scale = model().config().offsetScale;
  FitOptions o;
  o.points = 0;  // every vertex (the default fits the global code on 4,096)
  o.iterations = 30;
  o.tolerance = 0;
  // the anchor is the global stage's result: the same fit without the per-vertex stage reproduces it
  const RowVec<float> global = fitCodes(model().params, z, canonical(), offsets, o).codes.tables[0].row(0);
  // mean over the codes of |code - global|^2, and the mean error, of a per-vertex fit with prior weight w
  struct Fit {
    double spread, error;
  };
  const auto fitWith = [&](double w) {
    FitOptions p = o;
    p.localPrior = w;
    const FitResult r = fitCodes(model().params, z, canonical(), offsets, p, nullptr, true);
    EXPECT_EQ(r.stages.size(), 2u);
    const Mat<double> d = r.codes.tables[0].cast<double>().rowwise() - global.cast<double>();
    const double spread = d.squaredNorm() / double(d.rows());
    const double error = meanError(decode(model().params, r.codes, canonical()), target);
    const FitStage& pv = r.stages.back();
    if (w > 0) {
      // the prior's term is logged per iteration: zero at the start (every code is the global one), and the
      // codes returned are those of the lowest distance + prior, whose term matches them
      EXPECT_EQ(pv.prior.size(), pv.error.size());
      EXPECT_EQ(pv.prior.front(), 0.0);
      size_t best = 0;
      for (size_t i = 1; i < pv.error.size(); ++i)
        if (pv.error[i] / scale + pv.prior[i] < pv.error[best] / scale + pv.prior[best]) best = i;
      EXPECT_NEAR(pv.prior[best], w * spread, 1e-3 * w * spread + 1e-12);
      EXPECT_NEAR(pv.error[best], error, 1e-3 * error);
    } else {
      EXPECT_TRUE(pv.prior.empty());
    }
    return Fit{spread, error};
  };
  const Fit free = fitWith(0), some = fitWith(0.1), strong = fitWith(1e4);
  EXPECT_GT(free.spread, 0.0);
  EXPECT_LT(some.spread, free.spread);
  EXPECT_LT(strong.spread, 1e-2 * some.spread);
  EXPECT_LE(free.error, some.error);
  EXPECT_LE(some.error, strong.error * 1.0001);
  FitOptions bad;
  bad.localPrior = -1;
  expectThrowContaining<ValueError>([&] { fitCodes(model().params, z, canonical(), offsets, bad, nullptr, true); },
                                    "localPrior must be non-negative");
}

TEST_F(Applications, FitStopsOnToleranceAndTimeAndStartsFromZero) {
  const Mat<float> offsets = val_[0] - canonical();
  FitOptions o;
  o.points = 0;  // every vertex (the default fits the global code on 4,096)
  o.iterations = 5000;
  o.tolerance = 0.5;  // 20 iterations must halve the loss: stops early
  const FitResult r = fitCodes(model().params, RowVec<float>::Zero(model().config().codeSize), canonical(), offsets, o);
  EXPECT_EQ(r.stages[0].stopReason, "tolerance");
  EXPECT_LT(r.stages[0].iterations, 5000);
  FitOptions t;
  t.iterations = 1000000;
  t.tolerance = 0;
  t.timeLimit = 0.3;
  const FitResult timed = fitCodes(model().params, encodeFull(val_[0]), canonical(), offsets, t);
  EXPECT_EQ(timed.stages[0].stopReason, "time limit");
  // two iterations per stage: the per-vertex path runs (also under the sanitizers) and never ends worse
  FitOptions two;
  two.iterations = 2;
  const FitResult pv = fitCodes(model().params, encodeFull(val_[0]), canonical(), offsets, two, nullptr, true);
  ASSERT_EQ(pv.stages.size(), 2u);
  EXPECT_EQ(pv.stages[1].iterations, 2);
  EXPECT_LE(*std::min_element(pv.stages[1].error.begin(), pv.stages[1].error.end()), pv.stages[1].error.front());
  expectThrowContaining<ShapeError>(
      [&] { fitCodes(model().params, RowVec<float>::Zero(3), canonical(), offsets, o); }, "initial code has 3");
  Mat<float> bad = offsets;
  bad(5, 1) = NAN;
  expectThrowContaining<ValueError>([&] { fitCodes(model().params, encodeFull(val_[0]), canonical(), bad, o); },
                                    "NaN");
}

TEST_F(Applications, FitWithAFixedTailChangesOnlyTheRestOfTheCodeAndStillImproves) {
  // a disentangled model's known expression: the last entries stay as given, in every stage
  ST_NEEDS_TRAINED_MODEL();
  const Mat<float>& target = train_[2];
  const Mat<float> offsets = target - canonical();
  const Index C = model().config().codeSize, tail = C / 2;
  RowVec<float> start = encodeFull(target);
  start.tail(tail) = encodeFull(train_[0]).tail(tail);  // another scan's tail: the head must make up for it
  FitOptions o;
  o.points = 0;  // every vertex (the default fits the global code on 4,096)
  o.iterations = 80;
  o.tolerance = 0;
  o.fixedTail = tail;
  const FitResult r = fitCodes(model().params, start, canonical(), offsets, o, nullptr, true);
  ASSERT_EQ(r.stages.size(), 2u);
  for (Index k = 0; k < r.codes.tables[0].rows(); ++k)
    ASSERT_EQ(RowVec<float>(r.codes.tables[0].row(k).tail(tail)), RowVec<float>(start.tail(tail))) << "row " << k;
  EXPECT_GT((r.codes.tables[0].row(0).head(C - tail) - start.head(C - tail)).cwiseAbs().maxCoeff(), 1e-4f);
  const FitStage& global = r.stages[0];
  // the head alone recovers a little (1.1-1.5 % of the error in 80 iterations, depending on
  // the fixture's last bits of arithmetic), a deterministic gain well above zero
  EXPECT_LT(*std::min_element(global.error.begin(), global.error.end()), 0.995 * global.error.front());
  // without it the same fit moves the tail too
  FitOptions free = o;
  free.fixedTail = 0;
  const FitResult all = fitCodes(model().params, start, canonical(), offsets, free);
  EXPECT_GT((all.codes.tables[0].row(0).tail(tail) - start.tail(tail)).cwiseAbs().maxCoeff(), 1e-4f);
  for (const Index bad : {C, Index(-1)}) {
    o.fixedTail = bad;
    expectThrowContaining<ShapeError>([&] { fitCodes(model().params, start, canonical(), offsets, o); },
                                      "fixed code entries");
  }
}

TEST_F(Applications, AJointFitSharesTheHeadAcrossScansEachAtItsOwnTail) {
  // several scans of one subject, each with its known expression part (the tail): one shared identity
  ST_NEEDS_TRAINED_MODEL();
  const Index C = model().config().codeSize, tail = C / 2;
  const Mat<float> off0 = train_[2] - canonical(), off1 = train_[0] - canonical();
  const RowVec<float> tail0 = encodeFull(train_[2]).tail(tail), tail1 = encodeFull(train_[0]).tail(tail);
  const RowVec<float> start = encodeFull(train_[2]);
  FitOptions o;
  o.points = 0;  // every vertex (the default fits the global code on 4,096)
  o.iterations = 15;
  o.tolerance = 0;
  o.fixedTail = tail;
  // one target: the joint fit is fitCodes, bit for bit; the same target twice (the mean of two equal losses) too
  const FitResult single = fitCodes(model().params, start, canonical(), off0, o, nullptr, true);
  const FitResult one = fitCodesJointly(model().params, start, canonical(), {off0}, {tail0}, o, nullptr, true);
  const FitResult twice =
      fitCodesJointly(model().params, start, canonical(), {off0, off0}, {tail0, tail0}, o, nullptr, true);
  ASSERT_EQ(one.codes.tables[0].rows(), canonical().rows());
  EXPECT_EQ(one.codes.tables[0], single.codes.tables[0]);
  EXPECT_EQ(twice.codes.tables[0], single.codes.tables[0]);
  EXPECT_EQ(one.stages.back().error, single.stages.back().error);
  // two scans at their own tails: the loss is the mean of the two scans' errors, each decoded at its tail
  o.iterations = 40;
  const FitResult alone = fitCodes(model().params, start, canonical(), off0, o);
  const FitResult joint = fitCodesJointly(model().params, start, canonical(), {off0, off1}, {tail0, tail1}, o);
  ASSERT_EQ(joint.codes.tables[0].rows(), 1);
  EXPECT_EQ(RowVec<float>(joint.codes.tables[0].row(0).tail(tail)), tail0);  // the codes carry the first tail
  const auto errorAt = [&](const FitResult& r, const RowVec<float>& t, const Mat<float>& target) {
    RowVec<float> code = r.codes.tables[0].row(0);
    code.tail(tail) = t;
    return meanError(decodeGlobal(code), target);
  };
  const double e0 = errorAt(joint, tail0, train_[2]), e1 = errorAt(joint, tail1, train_[0]);
  const std::vector<double>& err = joint.stages[0].error;
  EXPECT_NEAR(*std::min_element(err.begin(), err.end()), 0.5 * (e0 + e1), 1e-3 * (e0 + e1));
  // the second scan constrains the shared part: the joint code fits it better than the code fitted to the first alone
  EXPECT_LT(e1, errorAt(alone, tail1, train_[0]));
  expectThrowContaining<ShapeError>(
      [&] { fitCodesJointly(model().params, start, canonical(), {off0, off1}, {tail0}, o); }, "2 targets and 1");
  expectThrowContaining<ShapeError>(
      [&] { fitCodesJointly(model().params, start, canonical(), {off0}, {RowVec<float>(start.head(2))}, o); },
      "an expression part of 2 values");
}

TEST_F(Applications, PartialEncodingOfTheVisibleHalfStaysWithinTwiceTheFullEncoding) {
  ST_NEEDS_TRAINED_MODEL();
  EncoderSelection half;
  half.keep.resize(size_t(canonical().rows()));
  for (Index i = 0; i < canonical().rows(); ++i) half.keep[size_t(i)] = canonical()(i, 0) > 0;
  double full = 0, partial = 0;
  for (const Mat<float>& v : val_) {
    full += meanError(decodeGlobal(encodeFull(v)), v, half.keep);
    const PointSet in = selectEncoderInput(model(), v, half, "half");
    EXPECT_LT(in.positions.rows(), model().samples->face.size());
    EXPECT_GT(in.positions.rows(), 0);
    EXPECT_GT(in.positions.col(0).minCoeff(), -1e-3f);  // only visible-side samples
    partial += meanError(decodeGlobal(encode(model().params, in.positions, in.offsets)), v, half.keep);
  }
  EXPECT_LE(partial, 2.0 * full);
}

TEST_F(Applications, SparseLandmarksMarkersAndSubsets) {
  const Mat<float>& v = val_[0];
  EncoderSelection lm;
  lm.vertices = readVertexList(std::string(ST_SOURCE_DIR) + "/data/ict-face/landmarks68.txt", canonical().rows());
  ASSERT_EQ(lm.vertices.size(), 68u);
  const PointSet l = selectEncoderInput(model(), v, lm, "landmarks");
  ASSERT_EQ(l.positions.rows(), 68);
  EXPECT_EQ(l.positions.row(10), canonical().row(lm.vertices[10]));
  EXPECT_EQ(l.offsets.row(10), v.row(lm.vertices[10]) - canonical().row(lm.vertices[10]));

  EncoderSelection mk;
  mk.markers = 160;
  mk.markerSeed = 3;
  const PointSet m1 = selectEncoderInput(model(), v, mk, "markers"), m2 = selectEncoderInput(model(), v, mk, "markers");
  ASSERT_EQ(m1.positions.rows(), 160);
  EXPECT_EQ(m1.positions, m2.positions);  // one layout per seed
  mk.markerSeed = 4;
  EXPECT_NE(selectEncoderInput(model(), v, mk, "markers").positions, m1.positions);
  // markers inside a mask stay inside it
  mk.keep.resize(size_t(canonical().rows()));
  for (Index i = 0; i < canonical().rows(); ++i) mk.keep[size_t(i)] = canonical()(i, 1) > canonical().col(1).mean();
  const PointSet inside = selectEncoderInput(model(), v, mk, "markers");
  EXPECT_GT(inside.positions.col(1).minCoeff(), canonical().col(1).mean() - 1e-3f);
  // markers on the undeformed canonical carry zero offsets; on v, barycentric offsets
  EXPECT_LT(selectEncoderInput(model(), canonical(), mk, "c").offsets.cwiseAbs().maxCoeff(), 1e-5f);

  EncoderSelection sub;
  sub.subset = 50;
  const PointSet s = selectEncoderInput(model(), v, sub, "subset");
  EXPECT_EQ(s.positions.rows(), 50);
  EXPECT_TRUE(encode(model().params, s.positions, s.offsets).allFinite());
  expectThrowContaining<ValueError>(
      [&] {
        EncoderSelection both = lm;
        both.markers = 5;
        selectEncoderInput(model(), v, both, "both");
      },
      "exclude");
}

TEST_F(Applications, AnotherTopologyEncodesLikeTheCanonicalOne) {
  // the canonical vertices themselves as "another topology": the vertex tokens
  const Mat<float>& v = val_[1];
  const PointSet t = topologyEncoderInput(canonical(), v, {}, "topo");
  ASSERT_EQ(t.positions.rows(), canonical().rows());
  EXPECT_EQ(t.offsets, v - canonical());
  const double viaTopology = meanError(decodeGlobal(encode(model().params, t.positions, t.offsets)), v);
  const double viaSamples = meanError(decodeGlobal(encodeFull(v)), v);
  EXPECT_LT(viaTopology, 1.5 * viaSamples);
  expectThrowContaining<ShapeError>([&] { topologyEncoderInput(canonical(), v.topRows(10), {}, "short.ply"); },
                                    "short.ply: 10 vertices");
}

TEST_F(Applications, GroupedDecodingIsExactPerGroupAndFullWhenLarge) {
  const DecoderCodes<float> c = DecoderCodes<float>::global(encodeFull(val_[0]));
  const Mat<float>& p = canonical();
  const Index N = p.rows();
  EXPECT_EQ((decodeInGroups(model().params, c, p, N, 0, {}) - decode(model().params, c, p)).cwiseAbs().maxCoeff(),
            0.0f);
  const Mat<float> g1 = decodeInGroups(model().params, c, p, 1000, 7, {});
  EXPECT_EQ(g1, decodeInGroups(model().params, c, p, 1000, 7, {}));
  // each point's result depends on its group: not the full-context decode, but close for a smooth model
  const double diff = (g1 - decode(model().params, c, p)).rowwise().norm().mean();
  EXPECT_GT(diff, 0.0);
  // a decoded subset is its own context: decoding the subset alone equals decodeInGroups with one group
  const Mat<float> sub = p.topRows(500);
  EXPECT_EQ((decodeInGroups(model().params, c, sub, 500, 1, {}) - decode(model().params, c, sub)).cwiseAbs().maxCoeff(),
            0.0f);
}

TEST_F(Applications, TheCodeDistributionIsStoredAndSampled) {
  ASSERT_TRUE(model().codeDistribution.has_value());
  const io::CodeDistribution& d = *model().codeDistribution;
  EXPECT_EQ(d.mean.size(), model().config().codeSize);
  EXPECT_EQ(d.covariance.rows(), model().config().codeSize);
  // it is the Gaussian of the training codes
  Mat<double> codes(Index(train_.size()), model().config().codeSize);
  for (size_t i = 0; i < train_.size(); ++i) codes.row(Index(i)) = encodeFull(train_[i]).cast<double>();
  EXPECT_LT((d.mean - codes.colwise().mean()).cwiseAbs().maxCoeff(), 1e-4 + 1e-3 * d.mean.cwiseAbs().maxCoeff());
  // sampling: deterministic per seed, and many draws recover the distribution
  const std::vector<RowVec<float>> s1 = sampleCodes(d, 4, 5, 1.0), s2 = sampleCodes(d, 4, 5, 1.0);
  EXPECT_EQ(s1[3], s2[3]);
  EXPECT_NE(sampleCodes(d, 4, 6, 1.0)[3], s1[3]);
  const std::vector<RowVec<float>> zero = sampleCodes(d, 2, 5, 0.0);
  EXPECT_LT((zero[1].cast<double>() - d.mean).cwiseAbs().maxCoeff(), 1e-5);
  const std::vector<RowVec<float>> many = sampleCodes(d, 20000, 1, 1.0);
  Mat<double> m(Index(many.size()), d.mean.size());
  for (size_t i = 0; i < many.size(); ++i) m.row(Index(i)) = many[i].cast<double>();
  const io::CodeDistribution back = fitCodeDistribution(m);
  const double sd = std::sqrt(d.covariance.diagonal().maxCoeff());
  EXPECT_LT((back.mean - d.mean).cwiseAbs().maxCoeff(), 0.05 * sd);
  EXPECT_LT((back.covariance - d.covariance).cwiseAbs().maxCoeff(), 0.05 * sd * sd);
  // and it survives the model file
  const io::Model again = io::modelFromBytes(io::serializeSafetensors(io::modelToSafetensors(model())), "m");
  ASSERT_TRUE(again.codeDistribution.has_value());
  EXPECT_LT((again.codeDistribution->covariance - d.covariance).cwiseAbs().maxCoeff(), 1e-6 * sd * sd + 1e-12);
}

TEST_F(Applications, TheModelReaderChecksTheCodeDistribution) {
  io::SafetensorsFile f = io::modelToSafetensors(model());
  const int C = model().config().codeSize;
  auto without = [&](const std::string& name) {
    io::SafetensorsFile g;
    g.metadata = f.metadata;
    for (const io::StTensor& t : f.tensors)
      if (t.name != name) g.tensors.push_back(t);
    return io::serializeSafetensors(g);
  };
  expectThrowContaining<FormatError>([&] { io::modelFromBytes(without("statistics.code_mean"), "m.st"); },
                                     "must come together");
  for (io::StTensor& t : f.tensors)
    if (t.name == "statistics.code_covariance") {
      std::vector<float> v = t.as<float>();
      v[1] += 1.0f;  // (0, 1) != (1, 0)
      std::memcpy(t.bytes.data(), v.data(), v.size() * sizeof(float));
    }
  expectThrowContaining<FormatError>([&] { io::modelFromBytes(io::serializeSafetensors(f), "m.st"); },
                                     "not symmetric");
  EXPECT_EQ(C, model().config().codeSize);
}

TEST_F(Applications, MasksListsAndRegionFilesNameTheirErrors) {
  auto write = [&](const std::string& name, const std::string& text) {
    std::ofstream(local.file(name)) << text;
    return local.file(name);
  };
  EXPECT_EQ(readVertexList(write("a.txt", "# c\n3\n\n1 # one\n"), 5), (std::vector<Index>{3, 1}));
  expectThrowContaining<FormatError>([&] { readVertexList(write("b.txt", "1\n1\n"), 5); }, "b.txt:2: duplicate");
  expectThrowContaining<FormatError>([&] { readVertexList(write("c.txt", "7\n"), 5); }, "c.txt:1: vertex index 7");
  expectThrowContaining<FormatError>([&] { readVertexList(write("d.txt", "x\n"), 5); }, "not a vertex index");
  expectThrowContaining<FormatError>([&] { readVertexList(write("e.txt", "# nothing\n"), 5); }, "selects no vertex");

  const Regions r = readRegions(write("r.json", R"({"regions": {"left": [0, 1], "right": [3]}})"), 5);
  EXPECT_EQ(r.names, (std::vector<std::string>{"left", "right", "rest"}));
  EXPECT_EQ(r.ofVertex, (std::vector<int32_t>{0, 0, 2, 1, 2}));
  expectThrowContaining<FormatError>(
      [&] { readRegions(write("o.json", R"({"regions": {"a": [0, 1], "b": [1]}})"), 5); },
      "o.json: vertex 1 is in regions 'a' and 'b'");
  expectThrowContaining<FormatError>([&] { readRegions(write("n.json", R"({"regions": {"a": [9]}})"), 5); },
                                     "holds vertex 9 outside");
  expectThrowContaining<FormatError>([&] { readRegions(write("s.json", R"({"regions": {"rest": [1]}})"), 5); },
                                     "reserved");
  expectThrowContaining<FormatError>([&] { readRegions(write("j.json", R"({"regions": [1]})"), 5); }, "expected");
  expectThrowContaining<FormatError>([&] { readRegions(write("k.json", "{"), 5); }, "not valid JSON");

  expectThrowContaining<ValueError>([] { checkOutputName("../x", "codes.json"); }, "cannot be a file name");
  expectThrowContaining<ValueError>([] { checkOutputName("..", "codes.json"); }, "cannot be a file name");
  checkOutputName("frame_0001", "codes.json");
}

// ---------------------------------------------------------------- expression support and --hold-static

/// The fixture's model with a disentangled config (fresh weights): the canonical surface is what counts here.
io::Model disentangledLike(const io::Model& plain) {
  ModelConfig c = plain.config();
  c.identityCodeSize = c.codeSize / 2;
  c.expressionInputs = 2;
  io::Model m;
  m.params = initializeParameters(std::make_shared<const ParameterLayout>(c), 3);
  m.canonical = plain.canonical;
  m.expressionNames = {"a", "b"};
  return m;
}

TEST(ExpressionSupport, IsTheLargestBoxOfASubjectsScansPerVertex) {
  // 3 vertices; subject 0: two scans, subject 1: three scans, subject 2: one scan (adds nothing)
  std::vector<std::vector<Mat<float>>> groups(3);
  auto scan = [](std::initializer_list<float> v) {
    Mat<float> m(3, 3);
    std::copy(v.begin(), v.end(), m.data());
    return m;
  };
  groups[0] = {scan({0, 0, 0, 1, 1, 1, 5, 5, 5}), scan({0, 0, 0, 1, 1, 4, 5, 5, 5})};
  groups[1] = {scan({9, 9, 9, 0, 0, 0, 2, 2, 2}), scan({9, 9, 9, 1, 0, 0, 2, 2, 2}),
               scan({9, 9, 9, 0, 2, 0, 2, 2, 2})};
  groups[2] = {scan({100, 0, 0, 0, 0, 0, 0, 0, 0})};
  const std::vector<size_t> sizes{2, 3, 1};
  const std::vector<float> s =
      expressionSupport(sizes, [&](size_t g, size_t k) { return groups[g][k]; }, 3, "test");
  ASSERT_EQ(s.size(), 3u);
  EXPECT_EQ(s[0], 0.0f);                           // no subject's scans differ there
  EXPECT_FLOAT_EQ(s[1], 3.0f);                     // subject 0's z range (subject 1's box: |(1, 2, 0)| = 2.24)
  EXPECT_EQ(s[2], 0.0f);                           // subject 2's lone scan differs, but counts for nothing
  // subject 1 alone: its box is [0, 1] x [0, 2] x [0, 0]
  const std::vector<float> one =
      expressionSupport({0, 3}, [&](size_t, size_t k) { return groups[1][k]; }, 3, "test");
  EXPECT_FLOAT_EQ(one[1], std::sqrt(5.0f));
  // no subject with two scans: no support; a scan of the wrong size or with NaN: errors naming the source
  EXPECT_TRUE(expressionSupport({1, 1}, [&](size_t g, size_t) { return groups[2][g * 0]; }, 3, "t").empty());
  expectThrowContaining<ShapeError>(
      [&] { expressionSupport({2}, [&](size_t, size_t) { return Mat<float>(Mat<float>::Zero(2, 3)); }, 3, "src"); },
      "src: a scan of 2 vertices, expected 3");
  Mat<float> nan = groups[0][0];
  nan(1, 1) = std::nanf("");
  expectThrowContaining<ValueError>([&] { expressionSupport({2}, [&](size_t, size_t) { return nan; }, 3, "src"); },
                                    "src: a scan holds NaN");
}

TEST_F(Applications, HoldWeightsFollowTheSupportOnAndBetweenTheCanonicalVertices) {
  io::Model m = disentangledLike(model());
  const Index V = m.canonical.vertices.rows();
  m.expressionSupport.resize(size_t(V));
  for (Index v = 0; v < V; ++v) m.expressionSupport[size_t(v)] = float(v % 7) * 0.1f;  // 0 .. 0.6
  const double threshold = 0.4;
  const Eigen::VectorXf w = holdWeights(m, m.canonical.vertices, nullptr, threshold, "m.st");
  ASSERT_EQ(w.size(), V);
  for (Index v = 0; v < V; v += 97)
    EXPECT_NEAR(w[v], std::min(1.0, double(v % 7) * 0.1 / threshold), 1e-6) << "vertex " << v;
  // the canonical topology elsewhere (a template's neutral, say): vertex by vertex, as its faces match
  Mat<float> moved = m.canonical.vertices;
  moved.col(0).array() += float(0.01 * m.config().positionScale);
  EXPECT_EQ(holdWeights(m, moved, &m.canonical.faces, threshold, "m.st"), w);
  // between the vertices (triangle centroids, another topology): the support interpolated, then the weight
  const Index F = std::min<Index>(m.canonical.faces.rows(), 500);
  Mat<float> centroids(F, 3);
  Eigen::VectorXf expected(F);
  for (Index f = 0; f < F; ++f) {
    const auto t = m.canonical.faces.row(f);
    centroids.row(f) = (m.canonical.vertices.row(t[0]) + m.canonical.vertices.row(t[1]) +
                        m.canonical.vertices.row(t[2])) / 3.0f;
    const double s = (m.expressionSupport[size_t(t[0])] + m.expressionSupport[size_t(t[1])] +
                      m.expressionSupport[size_t(t[2])]) / 3.0;
    expected[f] = float(std::min(1.0, s / threshold));
  }
  EXPECT_LT((holdWeights(m, centroids, nullptr, threshold, "m.st") - expected).cwiseAbs().maxCoeff(), 1e-4f);
  // holdStatic: weight 0 gives the reference, 1 the change, between them the mix
  const Mat<float> ref = Mat<float>::Random(3, 3), changed = Mat<float>::Random(3, 3);
  const Mat<float> h = holdStatic(ref, changed, Eigen::Vector3f(0.0f, 1.0f, 0.25f));
  EXPECT_EQ(h.row(0), ref.row(0));
  EXPECT_EQ(h.row(1), changed.row(1));
  EXPECT_LT((h.row(2) - (0.75f * ref.row(2) + 0.25f * changed.row(2))).cwiseAbs().maxCoeff(), 1e-6f);
  // errors: no support, a point far from the canonical surface, a bad threshold
  Mat<float> far = centroids.topRows(2);
  far(1, 0) += float(m.config().positionScale);
  expectThrowContaining<ValueError>([&] { holdWeights(m, far, nullptr, threshold, "m.st"); },
                                    "m.st: decoded point 1 is farther than");
  expectThrowContaining<ValueError>([&] { holdWeights(m, centroids, nullptr, 0.0, "m.st"); }, "must be positive");
  m.expressionSupport.clear();
  expectThrowContaining<ValueError>([&] { holdWeights(m, centroids, nullptr, threshold, "m.st"); },
                                    "m.st: the model has no expression support");
}

TEST_F(Applications, TheModelFileKeepsTheExpressionSupportAndChecksIt) {
  io::Model m = disentangledLike(model());
  const Index V = m.canonical.vertices.rows();
  m.expressionSupport.assign(size_t(V), 0.5f);
  m.expressionSupport[3] = 0.0f;
  const io::Model back = io::modelFromBytes(io::serializeSafetensors(io::modelToSafetensors(m)), "m.st");
  EXPECT_EQ(back.expressionSupport, m.expressionSupport);
  m.expressionSupport[3] = -1.0f;
  expectThrowContaining<FormatError>(
      [&] { io::modelFromBytes(io::serializeSafetensors(io::modelToSafetensors(m)), "m.st"); },
      "m.st: tensor 'statistics.expression_support' holds a negative extent");
  m.expressionSupport.pop_back();
  expectThrowContaining<ShapeError>([&] { io::modelToSafetensors(m); }, "expression support values for");
  // a plain model has none, and a file that gives it one is refused
  io::SafetensorsFile f = io::modelToSafetensors(model());
  std::vector<float> s(size_t(V), 1.0f);
  f.add("statistics.expression_support", io::DType::F32, {V}, s.data());
  expectThrowContaining<FormatError>([&] { io::modelFromBytes(io::serializeSafetensors(f), "p.st"); },
                                     "p.st: tensor 'statistics.expression_support' belongs to disentangled models");
}

}  // namespace
}  // namespace st::pipeline
