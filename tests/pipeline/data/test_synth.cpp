// `synth ict` has DATA.md's statistics, reproduces its meshes from the
// manifest's true coefficients, and splits by subject.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <nlohmann/json.hpp>
#include <set>

#include "geometry/subdivision.h"
#include "io/atomic_file.h"
#include "io/linear_model.h"
#include "io/manifest.h"
#include "io/ply.h"
#include "model/errors.h"
#include "pipeline/data/bundled.h"
#include "pipeline/data/synth.h"
#include "tests/common/temp_dir.h"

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

TEST(SynthDenseActor, CorrespondenceDetailAndDeterminism) {
  test::TempDir d;
  SynthDenseActorOptions o;
  o.out = d.file("a");
  o.scans = 24;
  o.vertices = 40000;  // one subdivision level: fast
  o.seed = 2;
  runSynthDenseActor(o);
  o.out = d.file("b");
  runSynthDenseActor(o);
  const io::LinearShapeModel m = io::readLinearShapeModel(bundledFaceModel());
  io::Faces faces;
  const Mat<float> canonical = geometry::subdivideLinear(m.neutral, m.faces, 40000, &faces);
  const io::Mesh rest = io::readPly(d.file("a/neutral.ply"));
  EXPECT_EQ(rest.vertices, canonical);
  EXPECT_EQ(rest.faces.rows(), 4 * m.faces.rows());
  EXPECT_GE(rest.vertices.rows(), 40000);
  const io::Manifest man = io::readManifest(d.file("a/manifest.json"));
  ASSERT_EQ(man.scans.size(), 24u);
  double foreheadActive = 0, foreheadQuiet = 0, nActive = 0, nQuiet = 0, poreSq = 0, poreN = 0;
  for (size_t s = 0; s < man.scans.size(); ++s) {
    const auto& sc = man.scans[s];
    EXPECT_EQ(io::readWholeFile(sc.resolved), io::readWholeFile(d.file("b/" + sc.path))) << "deterministic";
    std::vector<double> b(size_t(m.expression.rows()), 0.0);
    double brow = 0;
    for (const auto& [name, w] : sc.blendweights) {
      const auto at = std::find(m.expressionNames.begin(), m.expressionNames.end(), name);
      b[size_t(at - m.expressionNames.begin())] = w;
      if (name.rfind("browInnerUp", 0) == 0 || name.rfind("browOuterUp", 0) == 0) brow = std::max(brow, w);
    }
    const Mat<float> base = geometry::subdivideLinear(m.evaluate(sc.identityCoefficients, b), m.faces, 40000, nullptr);
    const io::Mesh scan = io::readPly(sc.resolved);
    ASSERT_EQ(scan.vertices.rows(), base.rows());
    const Eigen::VectorXf detail = (scan.vertices - base).rowwise().norm();
    EXPECT_LT(detail.maxCoeff(), 1.5f) << sc.path;  // pores <= 0.16 mm, wrinkles <= 0.8 + 0.5 mm
    for (Index i = 0; i < canonical.rows(); ++i) {
      const float x = canonical(i, 0), y = canonical(i, 1), z = canonical(i, 2);
      if (z > 60 && y > 70 && y < 95 && std::abs(x) < 30) {  // the middle of the forehead
        (brow > 0.5 ? foreheadActive : foreheadQuiet) += detail[i];
        (brow > 0.5 ? nActive : nQuiet) += 1;
      }
      if (y < -20 && z > 60) {  // the chin and lips: pores only
        poreSq += double(detail[i]) * detail[i];
        ++poreN;
      }
    }
  }
  ASSERT_GT(nActive, 0);
  ASSERT_GT(nQuiet, 0);
  const double poreRms = std::sqrt(poreSq / poreN);
  EXPECT_GT(poreRms, 0.02);  // sub-millimetre skin texture, DATA.md's 0.05-0.2 mm amplitude
  EXPECT_LT(poreRms, 0.2);
  EXPECT_GT(foreheadActive / nActive, 2 * foreheadQuiet / nQuiet);  // brow raises add forehead lines
}

}  // namespace
}  // namespace st::pipeline
