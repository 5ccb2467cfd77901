// The baselines: PCA (the streamed randomized SVD against an exact SVD of the
// same scans, from their small scan-by-scan Gram matrix; the model file;
// least-squares reconstruction) and the implicit per-point MLP (training, its
// file, code fitting, evaluate).
#include <gtest/gtest.h>

#include <tbb/task_arena.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cstring>
#include <fstream>
#include <functional>
#include <limits>
#include <memory>
#include <nlohmann/json.hpp>

#include "geometry/surface_samples.h"
#include "io/dataset_store.h"
#include "io/embree/scene.h"
#include "io/linear_model.h"
#include "io/ply.h"
#include "io/safetensors.h"
#include "model/errors.h"
#include "model/init.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/data/prepare.h"
#include "pipeline/eval/evaluate.h"
#include "tests/common/fixtures.h"
#include "tests/common/numeric.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::TempDir;

class Baselines : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new TempDir;
    test::synthIctStore(dir_->path(), 24, 4, 2, 5);
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }
  /// The training scans as rows (vertex order), centred, and their mean.
  static Eigen::MatrixXd centred(Eigen::RowVectorXd& mean) {
    const io::Manifest man = io::readManifest(dir_->file("ict/manifest.json"));
    std::vector<Eigen::RowVectorXd> rows;
    for (const io::ManifestScan& s : man.scans)
      if (s.split == "train") {
        const Mat<float> v = io::readPly(s.resolved).vertices;
        rows.push_back(Eigen::Map<const Eigen::RowVectorXf>(v.data(), v.size()).cast<double>());
      }
    Eigen::MatrixXd X(Index(rows.size()), rows[0].size());
    for (size_t i = 0; i < rows.size(); ++i) X.row(Index(i)) = rows[i];
    mean = X.colwise().mean();
    return X.rowwise() - mean;
  }
  static TempDir* dir_;
};
TempDir* Baselines::dir_ = nullptr;

TEST_F(Baselines, RandomizedSvdMatchesTheExactOneAndTheFileRoundTrips) {
  PcaOptions o;
  o.data = dir_->file("store");
  o.components = 5;
  o.forceRangeFinder = true;  // 24 scans: at most 2 x (5 + 10), the exact path's
  const PcaResult r = trainPca(o);
  ASSERT_FALSE(r.exact);
  Eigen::RowVectorXd mean;
  const Eigen::MatrixXd A = centred(mean);
  // The exact top of the SVD A = U S V^T in double: A A^T = U S^2 U^T (a
  // scans x scans matrix, eigenvalues ascending), then v_j = A^T u_j / s_j.
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(A * A.transpose());
  ASSERT_EQ(eig.info(), Eigen::Success);
  ASSERT_GE(A.rows(), 5);
  Eigen::VectorXd singular(5);
  Eigen::MatrixXd V(A.cols(), 5);
  for (Index j = 0; j < 5; ++j) {
    const Index k = A.rows() - 1 - j;
    singular[j] = std::sqrt(eig.eigenvalues()[k]);
    V.col(j) = A.transpose() * eig.eigenvectors().col(k) / singular[j];
  }
  ASSERT_EQ(r.scans, size_t(A.rows()));
  ASSERT_EQ(r.model.identity.rows(), 5);
  for (int j = 0; j < 5; ++j) EXPECT_NEAR(r.singularValues[size_t(j)], singular[j], 1e-6 * singular[0]);
  // the mean, in vertex order
  const Mat<float>& n = r.model.neutral;
  EXPECT_LT((Eigen::Map<const Eigen::RowVectorXf>(n.data(), n.size()).cast<double>() - mean).cwiseAbs().maxCoeff(), 1e-3);
  // each mode is the exact right singular vector (up to sign) times its standard deviation
  for (int j = 0; j < 5; ++j) {
    const Eigen::VectorXd v = r.model.identity.row(j).cast<double>().transpose();
    const double sd = singular[j] / std::sqrt(double(A.rows() - 1));
    const double cosine = std::abs(v.dot(V.col(j))) / v.norm();
    EXPECT_GT(cosine, 1 - 1e-6) << "mode " << j;
    EXPECT_NEAR(v.norm(), sd, 1e-4 * sd) << "mode " << j;
  }
  EXPECT_NEAR(r.explainedFraction, singular.squaredNorm() / A.squaredNorm(), 1e-6);  // the total: sum of all s^2
  // the file: readLinearShapeModel gives it back
  writeLinearShapeModel(dir_->file("pca.safetensors"), r.model);
  EXPECT_TRUE(isLinearModelFile(dir_->file("pca.safetensors")));
  const io::LinearShapeModel back = io::readLinearShapeModel(dir_->file("pca.safetensors"));
  EXPECT_EQ(back.identity, r.model.identity);
  EXPECT_EQ(back.neutral, r.model.neutral);
  EXPECT_EQ(back.faces, r.model.faces);
  EXPECT_EQ(back.expression.rows(), 0);
}

TEST_F(Baselines, PcaIsTheSameOnOneAndTwoThreads) {
  // enough scans for several of the products' fixed row blocks (64 rows, 32 in the
  // deflation and the residual), with the similarity directions projected out and two
  // regions: the model is the same bit for bit on one thread and on two
  TempDir d;
  test::synthIctStore(d.path(), 140, 4, 2, 8);
  PcaOptions o;
  o.data = d.file("store");
  o.components = 12;
  o.similarity = true;
  o.regions = 2;
  PcaResult one, two;
  tbb::task_arena(1).execute([&] { one = trainPca(o); });
  tbb::task_arena(2).execute([&] { two = trainPca(o); });
  ASSERT_GT(one.scans, size_t(64));
  EXPECT_EQ(one.model.identity, two.model.identity);
  EXPECT_EQ(one.model.neutral, two.model.neutral);
  EXPECT_EQ(one.singularValues, two.singularValues);
  EXPECT_EQ(one.explainedFraction, two.explainedFraction);
}

TEST_F(Baselines, TheIctFaceIsMirrorSymmetricAndALopsidedOneIsNot) {
  const io::Mesh face = io::readPly(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral.ply");
  const MirrorSymmetry sym = mirrorSymmetry(face);
  EXPECT_EQ(sym.axis, 0);
  EXPECT_NEAR(sym.plane, 0.0, 1e-3);
  EXPECT_TRUE(sym.symmetric());
  EXPECT_LT(sym.meanDistance, 1e-4 * sym.scale);
  // the mirror is an involution, and it reflects a symmetric field into itself
  Mat<float> odd(face.vertices.rows(), 3);
  for (Index v = 0; v < odd.rows(); ++v) {
    const float x = face.vertices(v, 0), y = face.vertices(v, 1);
    odd.row(v) << 0.01f * x * y, std::sin(0.02f * y) + 0.001f * x * x, 0.3f;
  }
  const Mat<float> once = mirrorOffsets(sym, odd), twice = mirrorOffsets(sym, once);
  EXPECT_LT((twice - odd).cwiseAbs().maxCoeff(), 2e-3 * odd.cwiseAbs().maxCoeff());
  EXPECT_LT((once - odd).cwiseAbs().maxCoeff(), 2e-3 * odd.cwiseAbs().maxCoeff());
  // a translation across the plane changes sign, one along it does not
  Mat<float> shift = Mat<float>::Zero(face.vertices.rows(), 3);
  shift.col(0).setConstant(1.0f);
  shift.col(1).setConstant(2.0f);
  const Mat<float> shifted = mirrorOffsets(sym, shift);
  EXPECT_LT((shifted.col(0).array() + 1.0f).abs().maxCoeff(), 1e-5);
  EXPECT_LT((shifted.col(1).array() - 2.0f).abs().maxCoeff(), 1e-5);
  // one cheek pushed out by 5 % of the size: not symmetric any more
  io::Mesh lopsided = face;
  for (Index v = 0; v < lopsided.vertices.rows(); ++v)
    if (lopsided.vertices(v, 0) > 20) lopsided.vertices(v, 2) += float(0.05 * sym.scale);
  EXPECT_FALSE(mirrorSymmetry(lopsided).symmetric());
}

// mirrorSymmetry tries the axes in the order of a sample's mean and stops an axis once its
// partial sum is past the best mean: the result must be that of every vertex on every axis.
TEST_F(Baselines, TheMirrorPlaneIsTheBestOfAllThreeAxesOverEveryVertex) {
  const io::Mesh face = io::readPly(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral.ply");
  io::Mesh turned = face;  // the plane of symmetry across y: x and y swapped
  turned.vertices.col(0) = face.vertices.col(1);
  turned.vertices.col(1) = face.vertices.col(0);
  io::Mesh lopsided = face;  // no plane fits: each axis' whole mean is needed
  for (Index v = 0; v < lopsided.vertices.rows(); ++v)
    if (lopsided.vertices(v, 0) > 20) lopsided.vertices(v, 2) += 5.0f;
  for (const io::Mesh* mesh : std::vector<const io::Mesh*>{&face, &turned, &lopsided}) {
    const Mat<float>& P = mesh->vertices;
    const Eigen::RowVector3f lo = P.colwise().minCoeff(), hi = P.colwise().maxCoeff();
    io::embree::Device device;
    const io::embree::TriangleScene scene(device, P, mesh->faces);
    int bestAxis = -1;
    double bestMean = 0, bestMax = 0;
    std::vector<io::embree::ClosestPoint> bestHits;
    for (int axis = 0; axis < 3; ++axis) {
      const float plane = 0.5f * (lo[axis] + hi[axis]);
      Mat<float> Q = P;
      Q.col(axis) = (2 * plane - Q.col(axis).array()).matrix();
      const std::vector<io::embree::ClosestPoint> hits = scene.closest(Q);
      double sum = 0, most = 0;
      for (const io::embree::ClosestPoint& h : hits) sum += h.distance, most = std::max(most, double(h.distance));
      const double mean = sum / double(hits.size());
      if (bestAxis < 0 || mean < bestMean) bestAxis = axis, bestMean = mean, bestMax = most, bestHits = hits;
    }
    const MirrorSymmetry sym = mirrorSymmetry(*mesh);
    EXPECT_EQ(sym.axis, bestAxis);
    EXPECT_EQ(sym.plane, double(0.5f * (lo[bestAxis] + hi[bestAxis])));
    EXPECT_EQ(sym.meanDistance, bestMean);
    EXPECT_EQ(sym.maxDistance, bestMax);
    ASSERT_EQ(sym.image.size(), bestHits.size());
    for (size_t v = 0; v < bestHits.size(); ++v) {
      const auto f = mesh->faces.row(bestHits[v].face);
      ASSERT_EQ(sym.image[v].corner[0], Index(f[0])) << v;
      ASSERT_EQ(sym.image[v].weight[1], bestHits[v].bary[1]) << v;
    }
  }
  EXPECT_EQ(mirrorSymmetry(turned).axis, 1);
  EXPECT_FALSE(mirrorSymmetry(lopsided).symmetric());
}

TEST_F(Baselines, MirroredPcaIsTheSvdOfTheScansAndTheirImages) {
  // the store's canonical is the scans' mean by default, which is not symmetric: refused
  PcaOptions o;
  o.data = dir_->file("store");
  o.mirror = true;
  EXPECT_THROW(trainPca(o), ValueError);
  // with the manifest's (symmetric) canonical
  PrepareOptions p;
  p.manifest = dir_->file("ict/manifest.json");
  p.out = dir_->file("store-sym");
  p.canonical = "manifest";
  runPrepare(p);
  o.data = dir_->file("store-sym");
  o.components = 8;
  o.mirror = true;
  const PcaResult r = trainPca(o);
  Eigen::RowVectorXd mean;
  Eigen::MatrixXd A = centred(mean);
  const io::Mesh canonical = io::readPly(dir_->file("ict/neutral.ply"));
  const MirrorSymmetry sym = mirrorSymmetry(canonical);
  ASSERT_TRUE(sym.symmetric());
  Eigen::MatrixXd B(2 * A.rows(), A.cols());
  for (Index i = 0; i < A.rows(); ++i) {
    B.row(2 * i) = A.row(i);
    const Eigen::RowVectorXd row = A.row(i);  // (A is column-major)
    const Mat<float> off = Eigen::Map<const Mat<double>>(row.data(), A.cols() / 3, 3).cast<float>();
    const Mat<double> img = mirrorOffsets(sym, off).cast<double>();
    B.row(2 * i + 1) = Eigen::Map<const Eigen::RowVectorXd>(img.data(), img.size());
  }
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(B * B.transpose());
  ASSERT_EQ(r.model.identity.rows(), 8);
  // the mean is the scans' own
  const Mat<float>& n = r.model.neutral;
  EXPECT_LT((Eigen::Map<const Eigen::RowVectorXf>(n.data(), n.size()).cast<double>() - mean).cwiseAbs().maxCoeff(), 1e-3);
  for (Index j = 0; j < 8; ++j) {
    const Index k = B.rows() - 1 - j;
    const double s = std::sqrt(eig.eigenvalues()[k]);
    EXPECT_NEAR(r.singularValues[size_t(j)], s, 1e-5 * std::sqrt(eig.eigenvalues()[B.rows() - 1])) << "mode " << j;
    const Eigen::VectorXd v = B.transpose() * eig.eigenvectors().col(k) / s;
    const Eigen::VectorXd m = r.model.identity.row(j).cast<double>().transpose();
    EXPECT_GT(std::abs(m.dot(v)) / m.norm(), 1 - 1e-5) << "mode " << j;
  }
  // more modes than the scans alone span (n - 1), up to the 2 (n - 1) of scans and images
  o.components = 2 * A.rows();
  EXPECT_EQ(trainPca(o).model.identity.rows(), 2 * (A.rows() - 1));
  o.mirror = false;
  EXPECT_EQ(trainPca(o).model.identity.rows(), A.rows() - 1);
}

TEST_F(Baselines, FewScansAreDecomposedExactly) {
  // 24 scans, at most 2 x (7 modes + 10 oversampling): the exact path
  PcaOptions o;
  o.data = dir_->file("store");
  o.components = 7;
  const PcaResult r = trainPca(o);
  ASSERT_TRUE(r.exact);
  Eigen::RowVectorXd mean;
  const Eigen::MatrixXd A = centred(mean);
  ASSERT_EQ(A.rows(), 24);
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(A * A.transpose());
  ASSERT_EQ(eig.info(), Eigen::Success);
  const double top = std::sqrt(eig.eigenvalues()[A.rows() - 1]);
  ASSERT_EQ(r.model.identity.rows(), 7);
  for (Index j = 0; j < 7; ++j) {
    const Index k = A.rows() - 1 - j;
    const double s = std::sqrt(eig.eigenvalues()[k]);
    EXPECT_NEAR(r.singularValues[size_t(j)], s, 1e-6 * top) << "mode " << j;
    const Eigen::VectorXd v = A.transpose() * eig.eigenvectors().col(k) / s;
    const Eigen::VectorXd m = r.model.identity.row(j).cast<double>().transpose();
    EXPECT_GT(std::abs(m.dot(v)) / m.norm(), 1 - 1e-6) << "mode " << j;
    EXPECT_NEAR(m.norm(), s / std::sqrt(double(A.rows() - 1)), 1e-5 * s) << "mode " << j;
  }
  double explained = 0;
  for (Index j = 0; j < 7; ++j) explained += eig.eigenvalues()[A.rows() - 1 - j];
  EXPECT_NEAR(r.explainedFraction, explained / A.squaredNorm(), 1e-6);
  // more than 2 x (7 + 4): the range finder
  o.oversampling = 4;
  EXPECT_FALSE(trainPca(o).exact);
  o.oversampling = 5;
  EXPECT_TRUE(trainPca(o).exact);
}

/// A synthetic ICT store of 14 scans (d/store-sym) with the manifest's mirror-symmetric canonical.
void symmetricStore(const TempDir& d) {
  test::synthIctStore(d.path(), 14, 2, 2, 11);
  PrepareOptions p;
  p.manifest = d.file("ict/manifest.json");
  p.out = d.file("store-sym");
  p.canonical = "manifest";
  runPrepare(p);
}

/// symmetricStore's training scans in two halves, as train's recipe checks them, and the
/// canonical's symmetry; options(): a basis of one half (8 modes, mirrored or not).
struct RecipeHalves {
  TempDir d;
  std::string data = d.file("store-sym");
  std::unique_ptr<io::DatasetStore> store;
  std::array<std::vector<size_t>, 2> half;
  MirrorSymmetry sym;
  RecipeHalves() {
    symmetricStore(d);
    store = std::make_unique<io::DatasetStore>(data);
    for (size_t s = 0; s < store->scans().size(); ++s)
      if (store->scans()[s].split == "train") half[half[0].size() > half[1].size() ? 1 : 0].push_back(s);
    sym = mirrorSymmetry(store->topologies()[0].canonical);
  }
  PcaOptions options(bool mirror, int h) const {
    PcaOptions o;
    o.data = data;
    o.components = 8;
    o.mirror = mirror;
    o.symmetry = &sym;
    o.scans = half[size_t(h)];
    return o;
  }
};

TEST_F(Baselines, ExactPcaIsTheRangeFinderOfAllRowsWithRegionsMirrorAndSimilarity) {
  // the range finder with a sketch of every row spans them all, as the exact path does:
  // the two agree to rounding, with the similarity directions projected out, the mirror
  // images and two regions; the exact path is the same bit for bit on 1 and 2 threads
  TempDir d;
  symmetricStore(d);
  PcaOptions o;
  o.data = d.file("store-sym");
  o.components = 16;
  o.similarity = true;
  o.regions = 2;
  o.mirror = true;
  o.oversampling = 30;  // 28 rows, 5 modes a region: a sketch of 35 columns holds every row
  PcaResult exact, exact2, sketch;
  tbb::task_arena(1).execute([&] { exact = trainPca(o); });
  tbb::task_arena(2).execute([&] { exact2 = trainPca(o); });
  o.forceRangeFinder = true;
  sketch = trainPca(o);
  ASSERT_TRUE(exact.exact);
  ASSERT_FALSE(sketch.exact);
  ASSERT_EQ(exact.model.identity.rows(), 16);
  ASSERT_EQ(sketch.model.identity.rows(), 16);
  EXPECT_EQ(exact.model.identity, exact2.model.identity);
  EXPECT_EQ(exact.singularValues, exact2.singularValues);
  EXPECT_EQ(exact.explainedFraction, exact2.explainedFraction);
  EXPECT_EQ(exact.model.neutral, sketch.model.neutral);
  ASSERT_EQ(exact.singularValues.size(), sketch.singularValues.size());
  for (size_t j = 0; j < exact.singularValues.size(); ++j)
    EXPECT_NEAR(exact.singularValues[j], sketch.singularValues[j], 1e-6 * exact.singularValues[0]) << "mode " << j;
  for (Index j = 0; j < 16; ++j) {  // the same mode, up to its sign
    const Eigen::VectorXd a = exact.model.identity.row(j).cast<double>().transpose();
    const Eigen::VectorXd b = sketch.model.identity.row(j).cast<double>().transpose();
    EXPECT_GT(std::abs(a.dot(b)) / (a.norm() * b.norm()), 1 - 1e-6) << "mode " << j;
    EXPECT_NEAR(a.norm(), b.norm(), 1e-5 * b.norm()) << "mode " << j;
  }
  EXPECT_NEAR(exact.explainedFraction, sketch.explainedFraction, 1e-6);
}

TEST_F(Baselines, BasesFromACacheOfTheRowsAreTheSameBitForBitAndReadTheKeptRows) {
  // train's recipe builds many bases of two halves of the scans: with a PcaCache each half's
  // rows are read, centred and mirrored once, and each seed's region weights computed once
  const RecipeHalves r;
  const std::array<std::vector<size_t>, 2>& half = r.half;
  ASSERT_GE(half[1].size(), 3u);
  PcaCache cache;
  for (int mirror = 0; mirror < 2; ++mirror)
    for (long seed = 0; seed < 2; ++seed)
      for (int h = 0; h < 2; ++h) {
        PcaOptions o = r.options(mirror == 1, h);
        o.regions = 2;
        o.seed = seed;
        const PcaResult plain = trainPca(o);
        o.cache = &cache;
        const PcaResult kept = trainPca(o);
        ASSERT_TRUE(kept.exact);
        EXPECT_EQ(kept.model.identity, plain.model.identity) << mirror << seed << h;
        EXPECT_EQ(kept.model.neutral, plain.model.neutral);
        EXPECT_EQ(kept.singularValues, plain.singularValues);
        EXPECT_EQ(kept.explainedFraction, plain.explainedFraction);
        ASSERT_LE(cache.rows.size(), 2u);  // the last two sets of rows, this one among them
        EXPECT_TRUE(std::any_of(cache.rows.begin(), cache.rows.end(), [&](const PcaCache::Rows& k) {
          return k.scans == half[h] && k.mirror == (mirror == 1);
        }));
        EXPECT_EQ(cache.regions.seed, seed);
      }
  ASSERT_EQ(cache.rows.size(), 2u);
  EXPECT_EQ(cache.rows.front().scans, half[0]);
  // the kept rows are what a later call decomposes: changed, its modes change
  PcaOptions o = r.options(true, 1);
  o.regions = 2;
  o.seed = 1;
  o.cache = &cache;
  const PcaResult before = trainPca(o);
  cache.rows.back().all.row(0) *= 3.0f;
  EXPECT_NE(trainPca(o).singularValues, before.singularValues);
  o.cache = nullptr;
  EXPECT_EQ(trainPca(o).singularValues, before.singularValues);
}

TEST_F(Baselines, BasesAndFitErrorsWriteIntoTheCachesBuffersWithTheSameBits) {
  // the recipe's loop: a basis of each half, its fit error on the other half, the model handed
  // back (recycle). The cache's buffers, poisoned with NaN (every element must be written),
  // are reused where the sizes match, and the results are those of calls without a cache
  const RecipeHalves r;
  const std::array<std::vector<size_t>, 2>& half = r.half;
  ASSERT_GE(half[1].size(), 3u);
  PcaCache cache;
  int reused = 0;
  for (int mirror = 0; mirror < 2; ++mirror)
    for (long seed = 0; seed < 2; ++seed)
      for (int h = 0; h < 2; ++h) {
        PcaOptions o = r.options(mirror == 1, h);
        o.regions = 1 + seed;
        o.explained = h == 0;  // the modes are read after their copy, too
        const PcaResult plain = trainPca(o);
        const double plainError = linearFitError(*r.store, plain.model, half[1 - h]);
        const float nan = std::numeric_limits<float>::quiet_NaN();
        cache.identity.setConstant(nan);
        cache.fitRows.setConstant(std::numeric_limits<double>::quiet_NaN());
        const Index identitySize = cache.identity.size();
        const float* identity = cache.identity.data();
        const double* fitRows = cache.fitRows.data();
        o.cache = &cache;
        PcaResult kept = trainPca(o);
        EXPECT_EQ(kept.model.identity, plain.model.identity) << mirror << seed << h;
        EXPECT_EQ(kept.model.neutral, plain.model.neutral);
        EXPECT_EQ(kept.singularValues, plain.singularValues);
        EXPECT_EQ(kept.explainedFraction, plain.explainedFraction);
        const double keptError = linearFitError(*r.store, kept.model, half[1 - h], &cache);
        EXPECT_EQ(keptError, plainError) << mirror << seed << h;
        EXPECT_TRUE(std::isfinite(keptError));
        ASSERT_EQ(cache.fitRows.cols(), Index(half[1 - h].size()));
        if (identitySize == kept.model.identity.size()) {  // the same size: the buffers themselves
          EXPECT_EQ(kept.model.identity.data(), identity);
          EXPECT_EQ(cache.identity.size(), 0);  // taken by the result
          ++reused;
        }
        if (half[0].size() == half[1].size() && h == 1) {
          EXPECT_EQ(cache.fitRows.data(), fitRows);
        }
        cache.recycle(std::move(kept.model));
        EXPECT_EQ(cache.identity.size(), plain.model.identity.size());
      }
  EXPECT_GE(reused, 4);  // the second half of every setting at least
}

TEST_F(Baselines, AllModesReconstructTrainingScansAndMasksFitTheSeenPart) {
  PcaOptions o;
  o.data = dir_->file("store");
  o.components = 100;  // more than the 23 that 24 scans have: all of them
  const PcaResult r = trainPca(o);
  EXPECT_EQ(r.model.identity.rows(), 23);
  EXPECT_NEAR(r.explainedFraction, 1.0, 1e-6);
  const io::Manifest man = io::readManifest(dir_->file("ict/manifest.json"));
  const Mat<float> scan = io::readPly(man.scans[3].resolved).vertices;
  EXPECT_LT((linearReconstruct(r.model, scan) - scan).rowwise().norm().maxCoeff(), 1e-3);
  // a few modes, all vertices vs half of them: the fit on half is at least as close there
  o.components = 4;
  const PcaResult small = trainPca(o);
  const Mat<float> val = io::readPly(man.scans.back().resolved).vertices;  // a val scan
  std::vector<char> keep(size_t(val.rows()), 0);
  for (Index v = 0; v < val.rows(); ++v) keep[size_t(v)] = val(v, 0) > 0;
  const Mat<float> full = linearReconstruct(small.model, val), half = linearReconstruct(small.model, val, keep);
  double onFull = 0, onHalf = 0;
  for (Index v = 0; v < val.rows(); ++v)
    if (keep[size_t(v)]) {
      onFull += (full.row(v) - val.row(v)).squaredNorm();
      onHalf += (half.row(v) - val.row(v)).squaredNorm();
    }
  EXPECT_LE(onHalf, onFull * (1 + 1e-6));
  EXPECT_THROW(linearReconstruct(small.model, val.topRows(10)), ShapeError);
  o.components = 0;
  EXPECT_THROW(trainPca(o), ValueError);
}


/// Points spread over the triangles of a mesh, with unequal weights, like encoder samples.
std::vector<SurfacePoint> spreadPoints(const io::Faces& faces, size_t count) {
  std::vector<SurfacePoint> out;
  for (size_t k = 0; k < count; ++k) {
    const Index f = Index((k * 7919) % size_t(faces.rows()));
    const float a = 0.1f + 0.5f * float(k % 5) / 5, b = 0.1f + 0.15f * float(k % 3);
    out.push_back({{Index(faces(f, 0)), Index(faces(f, 1)), Index(faces(f, 2))}, {a, b, 1 - a - b}});
  }
  return out;
}

TEST_F(Baselines, LinearFitAtSurfacePointsIsTheLeastSquaresThere) {
  PcaOptions o;
  o.data = dir_->file("store");
  o.components = 6;
  const io::LinearShapeModel m = trainPca(o).model;
  const io::Manifest man = io::readManifest(dir_->file("ict/manifest.json"));
  const Mat<float> val = io::readPly(man.scans.back().resolved).vertices;
  const Index V = val.rows(), K = m.identity.rows();
  // at the vertices themselves (weights 1, 0, 0): exactly the vertex fit
  std::vector<char> keep(size_t(V), 0);
  std::vector<SurfacePoint> vertices;
  for (Index v = 0; v < V; v += 3) {
    keep[size_t(v)] = 1;
    vertices.push_back(SurfacePoint::atVertex(v));
  }
  EXPECT_EQ(linearReconstructAt(m, val, vertices), linearReconstruct(m, val, keep));
  // at interpolated points: the least squares of the interpolated modes against the interpolated
  // scan, solved here by a QR of the 3S x K design matrix, in double
  const std::vector<SurfacePoint> pts = spreadPoints(m.faces, 40);
  Eigen::MatrixXd A(3 * Index(pts.size()), K);
  Eigen::VectorXd b(3 * Index(pts.size()));
  for (size_t s = 0; s < pts.size(); ++s)
    for (int c = 0; c < 3; ++c) {
      const Index row = 3 * Index(s) + c;
      b[row] = 0;
      for (int j = 0; j < 3; ++j) {
        const Index v = pts[s].corner[j];
        b[row] += double(pts[s].weight[j]) * (double(val(v, c)) - double(m.neutral(v, c)));
      }
      for (Index k = 0; k < K; ++k) {
        A(row, k) = 0;
        for (int j = 0; j < 3; ++j)
          A(row, k) += double(pts[s].weight[j]) * double(m.identity(k, 3 * pts[s].corner[j] + c));
      }
    }
  const Eigen::VectorXd coef = A.colPivHouseholderQr().solve(b);
  const Mat<float> fitted = linearReconstructAt(m, val, pts);
  double worst = 0, scale = 0;
  for (Index v = 0; v < V; ++v)
    for (int c = 0; c < 3; ++c) {
      double want = m.neutral(v, c);
      for (Index k = 0; k < K; ++k) want += coef[k] * double(m.identity(k, 3 * v + c));
      worst = std::max(worst, std::abs(want - double(fitted(v, c))));
      scale = std::max(scale, std::abs(want - double(m.neutral(v, c))));
    }
  EXPECT_LT(worst, 1e-4 * scale);
  // and not the fit at the points' first corners only (the weights matter)
  std::vector<SurfacePoint> firstCorners = pts;
  for (SurfacePoint& p : firstCorners) p = SurfacePoint::atVertex(p.corner[0]);
  EXPECT_GT((linearReconstructAt(m, val, firstCorners) - fitted).cwiseAbs().maxCoeff(), 100 * worst);
  std::vector<SurfacePoint> bad = pts;
  bad[0].corner[1] = V;
  EXPECT_THROW(linearReconstructAt(m, val, bad), ShapeError);
}

ImplicitOptions smallImplicit(const std::string& store, long steps) {
  ImplicitOptions o;
  o.data = store;
  o.codeSize = 8;
  o.width = 48;
  o.layers = 5;
  o.skip = 2;
  o.steps = steps;
  o.batch = 4;
  o.points = 400;
  o.lr = 2e-3;
  o.codeLr = 1e-2;
  o.warmup = 10;
  o.seed = 3;
  o.quiet = true;
  return o;
}

/// Mean per-vertex distance (store units) of training scan k decoded with code z.
double meanError(const ImplicitModel& m, const io::DatasetStore& store, size_t scan, const RowVec<float>& z) {
  const Mat<float> P = store.canonicalRows(0), O = store.offsets(scan, 0, P.rows());
  return (implicitDecode(m.net, P, z) - O).rowwise().norm().mean();
}

TEST_F(Baselines, ImplicitLearnsAndFittedCodesReproduceTrainingScans) {
  const io::DatasetStore store(dir_->file("store"));
  const ImplicitTrainResult before = trainImplicit(smallImplicit(dir_->file("store"), 1));
  const ImplicitTrainResult after = trainImplicit(smallImplicit(dir_->file("store"), 300));
  ASSERT_EQ(after.steps, 300);
  ASSERT_EQ(after.model.trainingCodes.rows(), 24);
  // training scan 0 (store order) with its learned code: clearly closer than before training
  // (over seeds 0-7 the error falls to 0.41-0.62 of the untrained one in these 300 steps)
  const RowVec<float> z0 = after.model.trainingCodes.row(0);
  const double untrained = meanError(before.model, store, 0, RowVec<float>(before.model.trainingCodes.row(0)));
  const double trained = meanError(after.model, store, 0, z0);
  EXPECT_LT(trained, 0.75 * untrained);
  // a code fitted to that scan's offsets does about as well as the learned one, and better than the prior's mean
  const Mat<float> P = store.canonicalRows(0), O = store.offsets(0, 0, P.rows());
  ImplicitFitOptions fo;
  fo.iterations = 150;
  fo.points = 1500;
  const RowVec<float> fitted = fitImplicitCode(after.model, P, O, fo);
  const double atFit = meanError(after.model, store, 0, fitted);
  const double atMean = meanError(after.model, store, 0, RowVec<float>(after.model.trainingCodes.colwise().mean()));
  EXPECT_LT(atFit, 1.25 * trained);
  EXPECT_LT(atFit, atMean);
}

TEST_F(Baselines, ImplicitTrainingIsTheSameOnOneAndTwoThreads) {
  auto run = [&](int threads) {
    tbb::task_arena arena(threads);
    ImplicitTrainResult r;
    arena.execute([&] { r = trainImplicit(smallImplicit(dir_->file("store"), 12)); });
    return r;
  };
  // two separate runs, on 1 and 2 threads: seeded and thread-count independent
  const ImplicitTrainResult a = run(1), b = run(2);
  EXPECT_EQ(a.model.net.values, b.model.net.values);
  EXPECT_EQ(a.model.trainingCodes, b.model.trainingCodes);
  EXPECT_EQ(a.finalLoss, b.finalLoss);
  ImplicitOptions other = smallImplicit(dir_->file("store"), 12);
  other.seed = 4;
  EXPECT_NE(trainImplicit(other).model.net.values, a.model.net.values);
}

TEST_F(Baselines, ImplicitFileRoundTripsAndBadFilesAreNamed) {
  const ImplicitTrainResult r = trainImplicit(smallImplicit(dir_->file("store"), 5));
  const std::string path = dir_->file("implicit.safetensors");
  writeImplicitModel(path, r.model);
  EXPECT_TRUE(isImplicitModelFile(path));
  EXPECT_FALSE(isLinearModelFile(path));
  const ImplicitModel back = readImplicitModel(path);
  EXPECT_EQ(back.net.values, r.model.net.values);
  EXPECT_EQ(back.trainingCodes, r.model.trainingCodes);
  EXPECT_EQ(back.canonical.vertices, r.model.canonical.vertices);
  EXPECT_EQ(back.canonical.faces, r.model.canonical.faces);
  EXPECT_EQ(back.net.config.skip, 2);
  EXPECT_EQ(back.net.config.positionScale, r.model.net.config.positionScale);
  // damaged copies: each read fails with the file's name and the problem
  auto damaged = [&](const std::string& name, const std::function<void(io::SafetensorsFile&)>& edit,
                     const std::string& what) {
    io::SafetensorsFile f = io::readSafetensors(path);
    edit(f);
    const std::string p = dir_->file(name);
    io::writeSafetensors(p, f);
    st::test::expectThrowContaining<FormatError>([&] { readImplicitModel(p); }, p + ": " + what);
  };
  damaged("missing.safetensors", [](io::SafetensorsFile& f) {
    f.tensors.erase(std::remove_if(f.tensors.begin(), f.tensors.end(),
                                   [](const io::StTensor& t) { return t.name == "implicit.layers.3.bias"; }),
                    f.tensors.end());
  }, "missing tensor implicit.layers.3.bias");
  damaged("shape.safetensors", [](io::SafetensorsFile& f) {
    for (io::StTensor& t : f.tensors)
      if (t.name == "implicit.layers.1.bias") {
        t.shape = {47};
        t.bytes.resize(47 * 4);
      }
  }, "tensor implicit.layers.1.bias has the wrong shape");
  damaged("nan.safetensors", [](io::SafetensorsFile& f) {
    for (io::StTensor& t : f.tensors)
      if (t.name == "implicit.layers.0.weight") {
        const float nan = std::numeric_limits<float>::quiet_NaN();
        std::memcpy(t.bytes.data() + 8, &nan, 4);
      }
  }, "tensor implicit.layers.0.weight holds a non-finite value");
  damaged("format.safetensors", [](io::SafetensorsFile& f) {
    f.metadata["shape_transformer_implicit"] = R"({"format": "shape-transformer-implicit/9"})";
  }, "implicit model metadata: unknown or missing format");
  damaged("sizes.safetensors", [](io::SafetensorsFile& f) {
    nlohmann::json j = nlohmann::json::parse(f.metadata["shape_transformer_implicit"]);
    j["width"] = 5;  // narrower than 3 + code
    f.metadata["shape_transformer_implicit"] = j.dump();
  }, "implicit model: width must exceed 3 + code_size");
}

/// The manifest's first scan of a split (a test failure when there is none).
const io::ManifestScan& firstOfSplit(const io::Manifest& man, const std::string& split) {
  for (const io::ManifestScan& s : man.scans)
    if (s.split == split) return s;
  ADD_FAILURE() << "no scan in split " << split;
  return man.scans.front();
}

TEST_F(Baselines, EvaluateFitsTheImplicitModelsCodes) {
  ImplicitTrainResult r = trainImplicit(smallImplicit(dir_->file("store"), 100));
  const std::string path = dir_->file("implicit-eval.safetensors");
  writeImplicitModel(path, r.model);
  EvaluateOptions o;
  o.model = path;
  o.manifest = dir_->file("ict/manifest.json");
  o.split = "train";
  o.limit = 2;
  o.fitIterations = 60;
  o.json = dir_->file("implicit-eval.json");
  const EvaluateResult e = runEvaluate(o);
  ASSERT_EQ(e.scans, 2u);
  EXPECT_TRUE(std::isfinite(e.meanMm));
  EXPECT_GT(e.meanMm, 0.0);
  EXPECT_GT(e.fitSecondsPerScan, 0.0);
  // the fit's error is the mean error of evaluate: the same scan, fitted directly, gives the same number
  const io::Manifest man = io::readManifest(o.manifest);
  const io::ManifestScan* first = &firstOfSplit(man, "train");
  const Mat<float> scan = io::readPly(first->resolved).vertices;
  ImplicitFitOptions fo;
  fo.iterations = 60;
  fo.seed = 0;  // evaluate seeds scan i's fit with i
  const RowVec<float> z = fitImplicitCode(r.model, r.model.canonical.vertices, scan - r.model.canonical.vertices, fo);
  const double direct = (r.model.canonical.vertices + implicitDecode(r.model.net, r.model.canonical.vertices, z) - scan)
                            .rowwise()
                            .norm()
                            .mean();
  std::ifstream in(o.json);
  const nlohmann::json j = nlohmann::json::parse(in);
  ASSERT_EQ(j["per_scan"].size(), 2u);
  EXPECT_EQ(j["per_scan"][0]["path"], first->path);
  EXPECT_NEAR(j["per_scan"][0]["mean_mm"].get<double>(), direct, 1e-4 * direct);
  o.markers = 10;
  EXPECT_THROW(runEvaluate(o), ValueError);  // markers are transformer input
}

TEST_F(Baselines, EvaluateFitsBaselinesAtATransformersEncoderSamples) {
  PcaOptions po;
  po.data = dir_->file("store");
  po.components = 5;
  const io::LinearShapeModel pca = trainPca(po).model;
  const std::string pcaPath = dir_->file("pca-set.safetensors");
  writeLinearShapeModel(pcaPath, pca);
  const ImplicitTrainResult imp = trainImplicit(smallImplicit(dir_->file("store"), 40));
  const std::string impPath = dir_->file("implicit-set.safetensors");
  writeImplicitModel(impPath, imp.model);
  // a transformer on the same topology with 30 dart-thrown encoder samples (its weights do not matter here)
  io::Model t;
  t.params = initializeParameters(std::make_shared<const ParameterLayout>(st::test::tinyConfig()), 1);
  t.canonical.vertices = imp.model.canonical.vertices;
  t.canonical.faces = imp.model.canonical.faces;
  const geometry::SurfaceSamples ss = geometry::poissonDiskSamples(t.canonical.vertices, t.canonical.faces, 30, 5);
  t.samples = io::EncoderSamples{ss.face, ss.barycentric};
  const std::string tPath = dir_->file("transformer-set.safetensors");
  io::saveModel(tPath, t);
  std::vector<SurfacePoint> pts;
  for (size_t s = 0; s < ss.face.size(); ++s) {
    const auto f = t.canonical.faces.row(ss.face[s]);
    pts.push_back({{Index(f[0]), Index(f[1]), Index(f[2])},
                   {ss.barycentric(Index(s), 0), ss.barycentric(Index(s), 1), ss.barycentric(Index(s), 2)}});
  }
  const io::Manifest man = io::readManifest(dir_->file("ict/manifest.json"));
  const io::ManifestScan* first = &firstOfSplit(man, "val");
  const Mat<float> scan = io::readPly(first->resolved).vertices;
  EvaluateOptions o;
  o.manifest = dir_->file("ict/manifest.json");
  o.split = "val";
  o.limit = 2;
  o.encoderSet = tPath;
  o.json = dir_->file("set.json");
  auto firstScanMean = [&] {
    std::ifstream in(o.json);
    const nlohmann::json j = nlohmann::json::parse(in);
    EXPECT_EQ(j["encoder_set"], tPath);
    EXPECT_EQ(j["per_scan"][0]["path"], first->path);
    return j["per_scan"][0]["mean_mm"].get<double>();
  };
  // PCA: the fit at the 30 samples, measured at every vertex
  o.model = pcaPath;
  const EvaluateResult lin = runEvaluate(o);
  EXPECT_EQ(lin.encoderPoints, 30.0);
  const double linDirect = (linearReconstructAt(pca, scan, pts) - scan).rowwise().norm().mean();
  EXPECT_NEAR(firstScanMean(), linDirect, 1e-5 * linDirect);
  o.encoderSet.clear();
  EXPECT_EQ(runEvaluate(o).encoderPoints, double(scan.rows()));  // without it, every vertex
  o.encoderSet = tPath;
  // the implicit model: its code fitted at the samples (positions and offsets interpolated there)
  o.model = impPath;
  o.fitIterations = 30;
  runEvaluate(o);
  ImplicitFitOptions fo;
  fo.iterations = 30;
  fo.seed = 0;
  const Mat<float>& C = imp.model.canonical.vertices;
  const RowVec<float> z =
      fitImplicitCode(imp.model, interpolateAt(C, pts), interpolateAt(Mat<float>(scan - C), pts), fo);
  const double impDirect = (C + implicitDecode(imp.model.net, C, z) - scan).rowwise().norm().mean();
  EXPECT_NEAR(firstScanMean(), impDirect, 1e-4 * impDirect);
  o.fitIterations = 0;
  // with a mask: the samples whose triangle is inside it, as the transformer's encoder
  std::vector<char> keep(size_t(C.rows()));
  std::ofstream mask(dir_->file("set-mask.txt"));
  for (Index v = 0; v < C.rows(); ++v)
    if ((keep[size_t(v)] = C(v, 0) > 0)) mask << v << "\n";
  mask.close();
  size_t inside = 0;
  for (const SurfacePoint& p : pts)
    inside += keep[size_t(p.corner[0])] && keep[size_t(p.corner[1])] && keep[size_t(p.corner[2])];
  ASSERT_GT(inside, 0u);
  ASSERT_LT(inside, pts.size());
  o.model = pcaPath;
  o.mask = dir_->file("set-mask.txt");
  EXPECT_EQ(runEvaluate(o).encoderPoints, double(inside));
  o.mask.clear();
  // what it refuses: a transformer as the model, vertex selections, another topology
  o.model = tPath;
  st::test::expectThrowContaining<ValueError>([&] { runEvaluate(o); }, "encoderSet is for the baselines");
  o.model = pcaPath;
  o.landmarks = dir_->file("set-mask.txt");
  st::test::expectThrowContaining<ValueError>([&] { runEvaluate(o); }, "it takes mask only");
  o.landmarks.clear();
  io::Model other = t;
  other.canonical.faces.row(0) = other.canonical.faces.row(1);
  io::saveModel(dir_->file("other-set.safetensors"), other);
  o.encoderSet = dir_->file("other-set.safetensors");
  st::test::expectThrowContaining<ShapeError>([&] { runEvaluate(o); }, "is not the topology of " + pcaPath);
}

}  // namespace
}  // namespace st::pipeline
