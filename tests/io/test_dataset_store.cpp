// The dataset store (io/dataset_store.h), written by hand here rather than by
// prepare: rows come back from positioned reads as written, in the permuted
// order; the header's claims are checked against the files; verify() finds a
// flipped byte.
#include <gtest/gtest.h>

#include <cstdio>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>

#include "io/atomic_file.h"
#include "io/dataset_store.h"
#include "io/ply.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using st::test::expectThrowContaining;
using st::test::TempDir;

/// A store of one 5-vertex topology and 3 scans; scan s's row r is (100 s + r, -r, 0.5 s).
class Store : public ::testing::Test {
 protected:
  void SetUp() override {
    Mesh canonical;
    canonical.vertices.resize(5, 3);
    for (Index v = 0; v < 5; ++v) canonical.vertices.row(v) << float(v), float(2 * v), 1.0f;
    canonical.faces.resize(2, 3);
    canonical.faces << 0, 1, 2, 2, 3, 4;
    writePly(storeCanonicalFile(dir.path(), 0), canonical);
    const int32_t perm[5] = {3, 0, 4, 1, 2};
    test::writeBytes(storePermutationFile(dir.path(), 0), std::string(reinterpret_cast<const char*>(perm), sizeof perm));
    std::string data;
    for (int s = 0; s < 3; ++s) {
      StoreScan scan;
      scan.path = "scan" + std::to_string(s) + ".ply";
      scan.subject = "A";
      scan.expression = "e" + std::to_string(s);
      scan.split = s == 2 ? "val" : "train";
      scan.offset = data.size();
      std::string bytes;
      for (int r = 0; r < 5; ++r) {
        const float row[3] = {float(100 * s + r), float(-r), 0.5f * float(s)};
        bytes.append(reinterpret_cast<const char*>(row), sizeof row);
      }
      scan.checksum = fnv1a64(bytes.data(), bytes.size());
      scan.blendweights = {{"smile", 0.25 * s}};
      data += bytes;
      scans.push_back(scan);
    }
    test::writeBytes(dir.file("offsets.f32"), data);
    StoreTopology top;
    top.name = "face";
    top.vertices = 5;
    top.canonical = canonical;
    norm.positionScale = 2;
    norm.offsetScale = 0.5;
    topologies = {top};
    writeStoreHeader(dir.path(), "mm", 7, norm, topologies, scans, data.size());
  }
  /// store.json, edited by `edit`.
  void editHeader(const std::function<void(nlohmann::json&)>& edit) {
    nlohmann::json j = nlohmann::json::parse(readWholeFile(dir.file("store.json")));
    edit(j);
    test::writeBytes(dir.file("store.json"), j.dump());
  }
  TempDir dir;
  std::vector<StoreScan> scans;
  std::vector<StoreTopology> topologies;
  StoreNormalisation norm;
};

TEST_F(Store, RowsComeBackAsWrittenAndTheHeaderRoundTrips) {
  const DatasetStore s(dir.path());
  EXPECT_EQ(s.units(), "mm");
  EXPECT_EQ(s.seed(), 7u);
  EXPECT_EQ(s.normalisation().positionScale, 2);
  EXPECT_EQ(s.normalisation().offsetScale, 0.5);
  ASSERT_EQ(s.scans().size(), 3u);
  EXPECT_EQ(s.scans()[2].split, "val");
  EXPECT_EQ(s.scans()[1].expression, "e1");
  ASSERT_EQ(s.scans()[2].blendweights.size(), 1u);
  EXPECT_EQ(s.scans()[2].blendweights[0].second, 0.5);
  // a window of rows of one scan, and the same rows through readRows
  const Mat<float> w = s.offsets(1, 2, 3);
  ASSERT_EQ(w.rows(), 3);
  for (Index r = 0; r < 3; ++r) {
    EXPECT_EQ(w(r, 0), float(100 + 2 + r));
    EXPECT_EQ(w(r, 1), -float(2 + r));
    EXPECT_EQ(w(r, 2), 0.5f);
  }
  float raw[6];
  s.readRows(2, 0, 2, raw);
  EXPECT_EQ(raw[0], 200.0f);
  EXPECT_EQ(raw[3], 201.0f);
  EXPECT_EQ(s.offsets(0, 5, 0).rows(), 0);
  EXPECT_EQ(s.bytesRead(), uint64_t(3 + 2) * 12);  // the rows returned, 12 bytes each
  // the canonical positions in the store's row order: row r is vertex perm[r]
  const Mat<float> rows = s.canonicalRows(0);
  const int32_t perm[5] = {3, 0, 4, 1, 2};
  for (Index r = 0; r < 5; ++r) EXPECT_EQ(rows(r, 0), float(perm[r]));
  // the store's own inverse: the row of every vertex
  const StoreTopology& t = s.topologies()[0];
  ASSERT_EQ(t.rowOf.size(), 5u);
  for (Index r = 0; r < 5; ++r) EXPECT_EQ(t.rowOf[size_t(perm[r])], int32_t(r));
  // the fingerprint is the header's FNV-1a, and follows its bytes
  const std::string header = readWholeFile(dir.path() + "/store.json");
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(fnv1a64(header.data(), header.size())));
  EXPECT_EQ(s.fingerprint(), std::string(hex));
  EXPECT_NO_THROW(s.verify());
  EXPECT_EQ(s.bytesRead(), uint64_t(3 + 2) * 12);  // verify's reads are not counted
}

TEST_F(Store, ReadsOutsideAScanAreRefused) {
  const DatasetStore s(dir.path());
  expectThrowContaining<ShapeError>([&] { s.offsets(0, 3, 3); }, "outside scan scan0.ply");
  expectThrowContaining<ShapeError>([&] { s.offsets(0, -1, 1); }, "outside scan");
  expectThrowContaining<ShapeError>([&] { s.offsets(3, 0, 1); }, "scan 3 out of range");
}

TEST_F(Store, AFlippedByteIsFoundByVerifyAndNamesTheScan) {
  std::string data = readWholeFile(dir.file("offsets.f32"));
  data[60 + 13] ^= 0x10;  // a byte of scan 1 (each scan is 60 bytes)
  test::writeBytes(dir.file("offsets.f32"), data);
  const DatasetStore s(dir.path());  // the header still fits the file
  expectThrowContaining<FormatError>([&] { s.verify(); }, "checksum mismatch for scan scan1.ply");
}

TEST_F(Store, HeadersThatDisagreeWithTheFilesAreRefused) {
  const std::string header = readWholeFile(dir.file("store.json"));
  auto restore = [&] { test::writeBytes(dir.file("store.json"), header); };
  editHeader([](nlohmann::json& j) { j["offsets_bytes"] = 170; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "offsets.f32 has 180 bytes");
  restore();
  editHeader([](nlohmann::json& j) { j["scans"][2]["offset"] = 124; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "scans[2] (scan2.ply) lies outside");
  restore();
  editHeader([](nlohmann::json& j) { j["scans"][0]["topology"] = 1; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "names topology 1");
  restore();
  editHeader([](nlohmann::json& j) { j["topologies"][0]["vertices"] = 4; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "canonical.0.ply has 5 vertices");
  restore();
  editHeader([](nlohmann::json& j) { j["normalisation"]["offset_scale"] = -1; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "positive and finite");
  restore();
  editHeader([](nlohmann::json& j) { j["format"] = "something-else/1"; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "store.json: not a");
  restore();
  editHeader([](nlohmann::json& j) { j["scans"][1]["checksum"] = "xyz"; });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "malformed checksum");
  restore();
  editHeader([](nlohmann::json& j) { j["scans"][1].erase("split"); });
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "malformed header");
  restore();
  test::writeBytes(dir.file("store.json"), "{not json");
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "not valid JSON");
  restore();
  EXPECT_NO_THROW(DatasetStore s(dir.path()));
}

TEST_F(Store, ABadPermutationOrAMissingFileIsRefused) {
  const int32_t twice[5] = {3, 0, 4, 1, 3};
  test::writeBytes(storePermutationFile(dir.path(), 0), std::string(reinterpret_cast<const char*>(twice), sizeof twice));
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "permutation.0.i32 is not a permutation");
  test::writeBytes(storePermutationFile(dir.path(), 0), std::string(12, '\0'));
  expectThrowContaining<FormatError>([&] { DatasetStore s(dir.path()); }, "has 12 bytes, expected 20");
  std::filesystem::remove(dir.file("offsets.f32"));
  EXPECT_THROW(DatasetStore s(dir.path()), Error);
  expectThrowContaining<IoError>([&] { DatasetStore s(dir.file("nowhere")); }, "store.json");
}

TEST(Fnv1a, KnownValuesAndChaining) {
  // FNV-1a 64: the offset basis for no bytes, the published value for "a"
  EXPECT_EQ(fnv1a64(nullptr, 0), 0xcbf29ce484222325ull);
  EXPECT_EQ(fnv1a64("a", 1), 0xaf63dc4c8601ec8cull);
  // hashing in two pieces is hashing the whole
  const std::string text = "shape-transformer";
  EXPECT_EQ(fnv1a64(text.data() + 5, text.size() - 5, fnv1a64(text.data(), 5)), fnv1a64(text.data(), text.size()));
}

}  // namespace
}  // namespace st::io
