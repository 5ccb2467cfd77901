#include <gtest/gtest.h>

#include "io/code_json.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;
using test::writeBytes;

TEST(CodeJson, RoundTripKeepsEveryFloatBit) {
  TempDir d;
  const std::vector<float> c = {1.0f / 3.0f, -2.5e-30f, 123456.789f, 0.0f, 1e30f};
  writeCode(d.file("c.json"), c);
  EXPECT_EQ(readCode(d.file("c.json"), 5), c);
  writeCodes(d.file("cs.json"), {{"a", c}, {"b\"q", {1, 2, 3, 4, 5}}});
  const auto all = readCodes(d.file("cs.json"), 5);
  ASSERT_EQ(all.size(), 2u);
  EXPECT_EQ(all[0].name, "a");
  EXPECT_EQ(all[0].values, c);
  EXPECT_EQ(all[1].name, "b\"q");
}

TEST(CodeJson, RejectsBadFiles) {
  TempDir d;
  writeBytes(d.file("a.json"), "{\"code\": [1, 2]}");
  expectThrowContaining<FormatError>([&] { readCode(d.file("a.json"), 3); }, "has 2 values, the model expects 3");
  writeBytes(d.file("b.json"), "{\"code\": [1, \"x\"]}");
  expectThrowContaining<FormatError>([&] { readCode(d.file("b.json"), 0); }, "non-number");
  writeBytes(d.file("c.json"), "{\"code\": [1, 2");
  expectThrowContaining<FormatError>([&] { readCode(d.file("c.json"), 0); }, "not valid JSON");
  writeBytes(d.file("d.json"), "{\"other\": 1}");
  expectThrowContaining<FormatError>([&] { readCode(d.file("d.json"), 0); }, "no 'code' or 'codes'");
  writeBytes(d.file("e.json"), "{\"code\": [1e999]}");
  expectThrowContaining<FormatError>([&] { readCode(d.file("e.json"), 0); }, "");
  expectThrowContaining<IoError>([&] { readCode(d.file("missing.json"), 0); }, "missing.json");
}

}  // namespace
}  // namespace st::io
