// prepare -> dataset store: the store reads back exactly, is deterministic,
// detects corruption, and a failed prepare leaves nothing behind.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "geometry/subdivision.h"
#include "io/atomic_file.h"
#include "io/dataset_store.h"
#include "io/manifest.h"
#include "io/ply.h"
#include "model/errors.h"
#include "pipeline/data/prepare.h"
#include "pipeline/data/synth.h"
#include "tests/common/fixtures.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

namespace fs = std::filesystem;
using st::test::expectThrowContaining;
using st::test::TempDir;

class Prepare : public ::testing::Test {
 protected:
  TempDir dir;
  std::string data, store;
  void SetUp() override {
    data = dir.file("ict");
    store = dir.file("store");
    test::synthIct(data, 30, 3, 6, 3);
  }
  void prepare(const std::string& out, uint64_t seed = 5) {
    PrepareOptions o;
    o.manifest = data + "/manifest.json";
    o.out = out;
    o.seed = seed;
    runPrepare(o);
  }
};

TEST_F(Prepare, StoreReadsBackExactly) {
  prepare(store);
  const io::DatasetStore st(store);
  st.verify();
  const io::Manifest man = io::readManifest(data + "/manifest.json");
  ASSERT_EQ(st.scans().size(), 36u);
  ASSERT_EQ(st.topologies().size(), 1u);
  const io::StoreTopology& top = st.topologies()[0];
  // canonical = mean of the 30 training scans
  Eigen::MatrixXd sum = Eigen::MatrixXd::Zero(top.vertices, 3);
  std::vector<Mat<float>> meshes;
  double sq = 0, n = 0;
  for (const auto& s : man.scans) meshes.push_back(io::readPly(s.resolved).vertices);
  for (size_t i = 0; i < 30; ++i) sum += meshes[i].cast<double>();
  const Mat<float> mean = (sum / 30.0).cast<float>();
  EXPECT_EQ(top.canonical.vertices, mean);
  EXPECT_EQ(top.canonical.faces.rows(), 22288);
  for (size_t i = 0; i < 36; ++i) {
    const Mat<float> rows = st.offsets(i, 0, top.vertices);
    for (Index r = 0; r < top.vertices; ++r) {
      const int32_t v = top.permutation[size_t(r)];
      const Eigen::RowVector3f want = meshes[i].row(v) - mean.row(v);
      ASSERT_EQ(rows.row(r), want) << "scan " << i << " row " << r;
    }
    if (i < 30) {
      sq += rows.cast<double>().squaredNorm();
      n += double(rows.size());
    }
  }
  EXPECT_NEAR(st.normalisation().offsetScale, std::sqrt(sq / n), 1e-9 * std::sqrt(sq / n));
  EXPECT_EQ(st.scans()[35].split, "val");
  EXPECT_EQ(st.scans()[0].identityCoefficients.size(), 100u);
  // a partial read is the same rows
  EXPECT_EQ(st.offsets(7, 100, 50), st.offsets(7, 0, top.vertices).middleRows(100, 50));
  EXPECT_THROW(st.offsets(7, top.vertices - 5, 10), ShapeError);
  // the stored order is a real shuffle
  int fixed = 0;
  for (Index r = 0; r < top.vertices; ++r) fixed += top.permutation[size_t(r)] == r;
  EXPECT_LT(fixed, 20);
}

TEST_F(Prepare, DeterministicAndSeeded) {
  prepare(store, 5);
  prepare(dir.file("again"), 5);
  prepare(dir.file("other"), 6);
  EXPECT_EQ(io::readWholeFile(store + "/offsets.f32"), io::readWholeFile(dir.file("again") + "/offsets.f32"));
  EXPECT_EQ(io::readWholeFile(store + "/store.json"), io::readWholeFile(dir.file("again") + "/store.json"));
  EXPECT_NE(io::readWholeFile(store + "/offsets.f32"), io::readWholeFile(dir.file("other") + "/offsets.f32"));
  prepare(store, 6);  // replaces the earlier store
  EXPECT_EQ(io::readWholeFile(store + "/offsets.f32"), io::readWholeFile(dir.file("other") + "/offsets.f32"));
}

TEST_F(Prepare, DetectsCorruptionAndTruncation) {
  prepare(store);
  {
    std::fstream f(store + "/offsets.f32", std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(11248 * 12 * 4 + 100);
    f.put('\x55');
  }
  const io::DatasetStore st(store);
  expectThrowContaining<FormatError>([&] { st.verify(); }, "checksum mismatch for scan scans/s0001_e01.ply");
  fs::resize_file(store + "/offsets.f32", 1000);
  expectThrowContaining<FormatError>([&] { io::DatasetStore s2(store); }, "offsets.f32 has 1000 bytes");
  fs::remove(store + "/permutation.0.i32");
  expectThrowContaining<IoError>([&] { io::DatasetStore s3(store); }, "permutation.0.i32");
}

TEST_F(Prepare, MixedTopologiesShareOneCanonicalSurface) {
  // A second topology: the 30 training scans subdivided once (edge midpoints),
  // so its mean lies exactly on the main canonical's triangles.
  const io::Mesh restFine = test::addSubdividedTopology(data, 30);
  const io::Mesh rest = io::readPly(data + "/neutral.ply");
  prepare(store);
  const io::DatasetStore st(store);
  ASSERT_EQ(st.topologies().size(), 2u);
  const io::StoreTopology& coarse = st.topologies()[0];
  const io::StoreTopology& top = st.topologies()[1];
  EXPECT_EQ(top.vertices, restFine.vertices.rows());
  // the projected fine canonical is (to float rounding) the subdivided coarse canonical
  const Mat<float> expect = geometry::subdivideLinear(coarse.canonical.vertices, rest.faces, rest.vertices.rows() + 1, nullptr);
  EXPECT_LT((top.canonical.vertices - expect).cwiseAbs().maxCoeff(), 1e-3f);
  // a fine scan's offsets are its positions minus the fine canonical
  const size_t s = 36 + 5;
  ASSERT_EQ(st.scans()[s].topology, 1);
  const io::Mesh scan = io::readPly(data + "/scans/fine_5.ply");
  const Mat<float> rows = st.offsets(s, 0, top.vertices);
  for (Index r = 0; r < top.vertices; r += 97) {
    const int32_t v = top.permutation[size_t(r)];
    EXPECT_EQ(rows.row(r), Eigen::RowVector3f(scan.vertices.row(v) - top.canonical.vertices.row(v)));
  }
}

TEST_F(Prepare, RejectsJunkHeaders) {
  prepare(store);
  const std::string header = io::readWholeFile(store + "/store.json");
  auto bad = [&](const std::string& text, const std::string& needle) {
    st::test::writeBytes(store + "/store.json", text);
    expectThrowContaining<FormatError>([&] { io::DatasetStore s(store); }, needle);
  };
  bad("{not json", "store.json: not valid JSON");
  bad("{\"format\": \"other\"}", "not a shape-transformer-store/1 store header");
  nlohmann::json j = nlohmann::json::parse(header);
  j["scans"][3]["offset"] = 1ull << 40;
  bad(j.dump(), "scans[3] (scans/s0001_e00.ply) lies outside offsets.f32");
  j = nlohmann::json::parse(header);
  j["normalisation"]["offset_scale"] = -1.0;
  bad(j.dump(), "normalisation scales must be positive");
  j = nlohmann::json::parse(header);
  j["scans"][0].erase("split");
  bad(j.dump(), "malformed header");
}

TEST_F(Prepare, BadScanFailsCleanly) {
  io::Mesh tri = io::readPly(std::string(ST_SOURCE_DIR) + "/tests/assets/triangle.ply");
  io::writePly(data + "/scans/s0004_e01.ply", tri);
  expectThrowContaining<FormatError>([&] { prepare(store); }, "s0004_e01.ply: 3 vertices, topology 'face' has 11248");
  EXPECT_FALSE(fs::exists(store));
  for (const auto& e : fs::directory_iterator(dir.path()))
    EXPECT_EQ(e.path().filename().string().find("store.tmp"), std::string::npos) << e.path();
  // an existing folder that is not a store is never replaced
  fs::create_directories(dir.file("precious"));
  PrepareOptions o;
  o.manifest = data + "/manifest.json";
  o.out = dir.file("precious");
  io::writePly(data + "/scans/s0004_e01.ply", io::readPly(data + "/scans/s0004_e00.ply"));
  expectThrowContaining<IoError>([&] { runPrepare(o); }, "is not a dataset store; refusing to replace it");
}

}  // namespace
}  // namespace st::pipeline
