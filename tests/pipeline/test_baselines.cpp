// The PCA baseline: the streamed randomized SVD against an exact SVD of the
// same scans, the model file, and least-squares reconstruction.
#include <gtest/gtest.h>

#include <Eigen/SVD>

#include "io/dataset_store.h"
#include "io/linear_model.h"
#include "io/ply.h"
#include "model/errors.h"
#include "pipeline/baselines.h"
#include "pipeline/prepare.h"
#include "tests/io/test_util.h"
#include "tests/pipeline/fixtures.h"

namespace st::pipeline {
namespace {

using st::test::TempDir;

class Pca : public ::testing::Test {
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
TempDir* Pca::dir_ = nullptr;

TEST_F(Pca, RandomizedSvdMatchesTheExactOneAndTheFileRoundTrips) {
  PcaOptions o;
  o.data = dir_->file("store");
  o.components = 5;
  const PcaResult r = trainPca(o);
  Eigen::RowVectorXd mean;
  const Eigen::MatrixXd A = centred(mean);
  const Eigen::BDCSVD<Eigen::MatrixXd> svd(A, Eigen::ComputeThinV);
  ASSERT_EQ(r.scans, size_t(A.rows()));
  ASSERT_EQ(r.model.identity.rows(), 5);
  for (int j = 0; j < 5; ++j) EXPECT_NEAR(r.singularValues[size_t(j)], svd.singularValues()[j], 1e-6 * svd.singularValues()[0]);
  // the mean, in vertex order
  const Mat<float>& n = r.model.neutral;
  EXPECT_LT((Eigen::Map<const Eigen::RowVectorXf>(n.data(), n.size()).cast<double>() - mean).cwiseAbs().maxCoeff(), 1e-3);
  // each mode is the exact right singular vector (up to sign) times its standard deviation
  for (int j = 0; j < 5; ++j) {
    const Eigen::VectorXd v = r.model.identity.row(j).cast<double>().transpose();
    const double sd = svd.singularValues()[j] / std::sqrt(double(A.rows() - 1));
    const double cosine = std::abs(v.dot(svd.matrixV().col(j))) / v.norm();
    EXPECT_GT(cosine, 1 - 1e-6) << "mode " << j;
    EXPECT_NEAR(v.norm(), sd, 1e-4 * sd) << "mode " << j;
  }
  const double variance = svd.singularValues().squaredNorm();
  EXPECT_NEAR(r.explainedFraction, svd.singularValues().head(5).squaredNorm() / variance, 1e-6);
  // the file: readLinearShapeModel gives it back
  writeLinearShapeModel(dir_->file("pca.safetensors"), r.model);
  EXPECT_TRUE(isLinearModelFile(dir_->file("pca.safetensors")));
  const io::LinearShapeModel back = io::readLinearShapeModel(dir_->file("pca.safetensors"));
  EXPECT_EQ(back.identity, r.model.identity);
  EXPECT_EQ(back.neutral, r.model.neutral);
  EXPECT_EQ(back.faces, r.model.faces);
  EXPECT_EQ(back.expression.rows(), 0);
}

TEST_F(Pca, AllModesReconstructTrainingScansAndMasksFitTheSeenPart) {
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

}  // namespace
}  // namespace st::pipeline
