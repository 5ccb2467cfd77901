#include <gtest/gtest.h>

#include "io/manifest.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;
using test::writeBytes;

TEST(Manifest, ReadsEveryField) {
  TempDir d;
  writeBytes(d.file("rest.ply"), "x");
  writeBytes(d.file("a.ply"), "x");
  writeBytes(d.file("b.ply"), "x");
  const std::string j = R"({"units": "cm", "topologies": {"face": {"canonical": "rest.ply"}},
    "scans": [{"path": "a.ply", "subject": "s1", "expression": "smile", "topology": "face", "split": "val",
               "blendweights": {"jawOpen": 0.25}, "identity_coefficients": [1, -2.5]},
              {"path": ")" +
                        d.file("b.ply") + R"("}]})";
  writeBytes(d.file("m.json"), j);
  const Manifest m = readManifest(d.file("m.json"));
  EXPECT_EQ(m.units, "cm");
  ASSERT_EQ(m.topologies.size(), 1u);
  EXPECT_EQ(m.topologies[0].canonical, d.file("rest.ply"));
  ASSERT_EQ(m.scans.size(), 2u);
  EXPECT_EQ(m.scans[0].resolved, d.file("a.ply"));
  EXPECT_EQ(m.scans[0].split, "val");
  EXPECT_EQ(m.scans[0].blendweights[0].second, 0.25);
  EXPECT_EQ(m.scans[0].identityCoefficients, (std::vector<double>{1, -2.5}));
  EXPECT_EQ(m.scans[1].split, "train");  // the default
  EXPECT_EQ(m.scans[1].topology, "");    // the first scan's vertex order
  EXPECT_EQ(m.topologyIndex("face"), 0);
}

TEST(Manifest, RejectsBadManifests) {
  TempDir d;
  writeBytes(d.file("a.ply"), "x");
  auto bad = [&](const std::string& json, const std::string& needle) {
    writeBytes(d.file("m.json"), json);
    expectThrowContaining<FormatError>([&] { readManifest(d.file("m.json")); }, needle);
  };
  bad("{", "not valid JSON");
  bad(R"({"scans": []})", "'scans' must be a non-empty array");
  bad(R"({"scan": [{"path": "a.ply"}]})", "unknown key 'scan'");
  bad(R"({"scans": [{"path": "a.ply", "colour": 1}]})", "scans[0]: unknown key 'colour'");
  bad(R"({"scans": [{"path": "missing.ply"}]})", "missing.ply: no such file");
  bad(R"({"scans": [{"path": "a.ply"}, {"path": "./a.ply"}]})", "is already listed as scans[0]");
  bad(R"({"scans": [{"path": "a.ply", "split": "training"}]})", "expected train, val or test");
  bad(R"({"topologies": {"face": {}}, "scans": [{"path": "a.ply", "topology": "body"}]})",
      "'body' is not in 'topologies'");
  bad(R"({"scans": [{"path": "a.ply", "blendweights": {"jawOpen": "x"}}]})", "blendweights.jawOpen must be a number");
  bad(R"({"scans": [{"path": 3}]})", "scans[0].path must be a string");
  bad(R"({"topologies": {"face": {"canonical": "none.ply"}}, "scans": [{"path": "a.ply"}]})", "none.ply: no such file");
  expectThrowContaining<IoError>([&] { readManifest(d.file("absent.json")); }, "absent.json");
  // without file checks, missing files are fine
  writeBytes(d.file("m.json"), R"({"scans": [{"path": "later.ply"}]})");
  EXPECT_EQ(readManifest(d.file("m.json"), false).scans.size(), 1u);
}

}  // namespace
}  // namespace st::io
