// Option values turned into engine types (pipeline/cli/command_values.h).
#include "pipeline/cli/command_values.h"

#include <gtest/gtest.h>

#include "io/code_json.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::expectThrowContaining;
using st::test::TempDir;

TEST(CommandValues, ChunkOptionsAreCheckedAndConverted) {
  const ChunkOptions c = chunkOptions(64, 1.5);
  EXPECT_EQ(c.chunk, 64);
  EXPECT_EQ(c.memoryBudget, size_t(1.5 * 1024 * 1024));
  EXPECT_EQ(chunkOptions(256).memoryBudget, size_t(512) << 20);
  expectThrowContaining<ValueError>([] { chunkOptions(0); }, "--chunk must be at least 1");
  expectThrowContaining<ValueError>([] { chunkOptions(8, -1); }, "--memory-budget");
}

TEST(CommandValues, CommaListsKeepEveryItem) {
  EXPECT_EQ(commaList("a.ply,b.ply,c.ply"), (std::vector<std::string>{"a.ply", "b.ply", "c.ply"}));
  EXPECT_EQ(commaList("one"), (std::vector<std::string>{"one"}));
  EXPECT_TRUE(commaList("").empty());
}

TEST(CommandValues, PerVertexCodesBecomeATableWithARowPerVertex) {
  TempDir dir;
  const std::string path = dir.file("pv.json");
  std::vector<io::NamedCode> codes;
  for (const char* name : {"2", "1", "0"}) {  // any order
    const float i = float(name[0] - '0');
    codes.push_back({name, {i, 10 * i}});
  }
  io::writeCodes(path, codes);
  const DecoderCodes<float> c = readPerVertexCodes(path, 2, 3);
  ASSERT_EQ(c.tables.size(), 1u);
  ASSERT_EQ(c.tables[0].rows(), 3);
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(c.tables[0](i, 0), float(i));
    EXPECT_EQ(c.tables[0](i, 1), float(10 * i));
    EXPECT_EQ(c.tokenCode[size_t(i)], i);
  }
  expectThrowContaining<ShapeError>([&] { readPerVertexCodes(path, 2, 4); }, "pv.json");
  codes.erase(codes.begin());  // vertex 2's code missing, another in its place
  codes.push_back({"7", {7.0f, 70.0f}});
  io::writeCodes(path, codes);
  expectThrowContaining<ValueError>([&] { readPerVertexCodes(path, 2, 3); }, "no code named '2'");
}

}  // namespace
}  // namespace st::pipeline
