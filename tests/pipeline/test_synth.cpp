// `synth ict` has DATA.md's statistics, reproduces its meshes from the
// manifest's true coefficients, and splits by subject.
#include <gtest/gtest.h>

#include <cmath>
#include <map>
#include <nlohmann/json.hpp>
#include <set>

#include "io/atomic_file.h"
#include "io/linear_model.h"
#include "io/manifest.h"
#include "io/ply.h"
#include "pipeline/synth.h"
#include "tests/io/test_util.h"

namespace st::pipeline {
namespace {

class SynthIct : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new test::TempDir();
    SynthIctOptions o;
    o.out = dir_->path();
    o.count = 600;
    o.perSubject = 3;
    o.valCount = 90;
    o.seed = 7;
    runSynthIct(o);
    manifest_ = new nlohmann::json(nlohmann::json::parse(io::readWholeFile(dir_->file("manifest.json"))));
    model_ = new io::LinearShapeModel(io::readLinearShapeModel(bundledFaceModel()));
  }
  static void TearDownTestSuite() {
    delete dir_;
    delete manifest_;
    delete model_;
  }
  static test::TempDir* dir_;
  static nlohmann::json* manifest_;
  static io::LinearShapeModel* model_;
};
test::TempDir* SynthIct::dir_ = nullptr;
nlohmann::json* SynthIct::manifest_ = nullptr;
io::LinearShapeModel* SynthIct::model_ = nullptr;

TEST_F(SynthIct, CoefficientStatisticsMatchDataMd) {
  const auto& scans = (*manifest_)["scans"];
  ASSERT_EQ(scans.size(), 690u);
  std::map<std::string, std::vector<double>> bySubject;
  double sum = 0, sum2 = 0, n = 0, active = 0, draws = 0, wsum = 0;
  for (const auto& s : scans) {
    const auto a = s["identity_coefficients"].get<std::vector<double>>();
    ASSERT_EQ(a.size(), 100u);
    const std::string subj = s["subject"];
    if (bySubject.count(subj)) {
      EXPECT_EQ(bySubject[subj], a) << "one identity per subject";
    } else {
      bySubject[subj] = a;
      for (double x : a) {
        EXPECT_LE(std::abs(x), 3.0);
        sum += x;
        sum2 += x * x;
        ++n;
      }
    }
    for (auto it = s["blendweights"].begin(); it != s["blendweights"].end(); ++it) {
      const double w = it.value();
      EXPECT_GT(w, 0.0);
      EXPECT_LT(w, 1.0);
      wsum += w;
      ++active;
    }
    draws += 57;
  }
  EXPECT_EQ(bySubject.size(), 230u);  // 200 train + 30 val subjects
  const double mean = sum / n, var = sum2 / n - mean * mean;
  EXPECT_NEAR(mean, 0.0, 0.03);               // 23,000 draws: sd of the mean ~0.007
  EXPECT_NEAR(std::sqrt(var), 0.9975, 0.02);  // a normal clipped to [-3, 3]
  EXPECT_NEAR(active / draws, 0.1, 0.01);     // 39,330 Bernoulli(0.1): sd ~0.0015
  EXPECT_NEAR(wsum / active, 0.5, 0.03);      // U(0, 1)
}

TEST_F(SynthIct, ManifestReadsBack) {
  const io::Manifest m = io::readManifest(dir_->file("manifest.json"));
  ASSERT_EQ(m.scans.size(), 690u);
  EXPECT_EQ(m.units, "mm");
  EXPECT_EQ(m.topologies.at(0).canonical, dir_->file("neutral.ply"));
  EXPECT_EQ(m.scans.back().split, "val");
  EXPECT_EQ(m.scans[0].identityCoefficients.size(), 100u);
}

TEST_F(SynthIct, SplitIsBySubject) {
  std::set<std::string> train, val;
  for (const auto& s : (*manifest_)["scans"])
    (s["split"] == "train" ? train : val).insert(s["subject"].get<std::string>());
  for (const auto& v : val) EXPECT_FALSE(train.count(v)) << v;
  EXPECT_EQ(val.size(), 30u);
}

TEST_F(SynthIct, MeshesAreTheLinearModelAtTheTrueCoefficients) {
  const auto& scans = (*manifest_)["scans"];
  for (size_t i : {size_t(0), size_t(1), size_t(599), size_t(689)}) {
    const auto& s = scans[i];
    std::vector<double> b(57, 0.0);
    for (auto it = s["blendweights"].begin(); it != s["blendweights"].end(); ++it) {
      const auto& names = model_->expressionNames;
      const auto at = std::find(names.begin(), names.end(), it.key());
      ASSERT_NE(at, names.end());
      b[size_t(at - names.begin())] = it.value();
    }
    const Mat<float> ref = model_->evaluate(s["identity_coefficients"].get<std::vector<double>>(), b);
    const io::Mesh m = io::readPly(dir_->file(s["path"].get<std::string>()));
    EXPECT_EQ(m.vertices, ref) << s["path"];
  }
}

TEST(SynthIctModel, Float16ModesMatchTheFullPrecisionMeshes) {
  const io::LinearShapeModel m = io::readLinearShapeModel(bundledFaceModel());
  EXPECT_EQ(m.identity.rows(), 100);
  EXPECT_EQ(m.expression.rows(), 57);
  const io::Mesh neutral = io::readPly(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral.ply");
  EXPECT_EQ(m.neutral, neutral.vertices);
  EXPECT_EQ(m.faces, neutral.faces);
  std::vector<double> a(100, 0.0);
  a[3] = 1.0;
  const io::Mesh id3 = io::readPly(std::string(ST_SOURCE_DIR) + "/data/ict-face/identity/identity003.ply");
  EXPECT_LT((m.evaluate(a, {}) - id3.vertices).cwiseAbs().maxCoeff(), 0.005f);  // float16 rounding
}

TEST(SynthIctModel, HalfToFloat) {
  EXPECT_EQ(io::halfToFloat(0x3c00), 1.0f);
  EXPECT_EQ(io::halfToFloat(0xc000), -2.0f);
  EXPECT_EQ(io::halfToFloat(0x0001), std::ldexp(1.0f, -24));  // smallest subnormal
  EXPECT_EQ(io::halfToFloat(0x7bff), 65504.0f);
  EXPECT_TRUE(std::isinf(io::halfToFloat(0x7c00)));
  EXPECT_TRUE(std::isnan(io::halfToFloat(0x7e00)));
}

}  // namespace
}  // namespace st::pipeline
