// Training curves as SVG (pipeline/eval/plot.h): the loss, its running mean and
// the validation error as polylines with a point per step, written atomically; a
// folder that does not exist is named.
#include "pipeline/eval/plot.h"

#include <gtest/gtest.h>

#include <filesystem>
#include <limits>
#include <regex>

#include "io/atomic_file.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::expectThrowContaining;
using st::test::TempDir;

size_t pointsOf(const std::string& polyline) {
  const std::regex pair(R"([-0-9.]+,[-0-9.]+)");
  return size_t(std::distance(std::sregex_iterator(polyline.begin(), polyline.end(), pair), std::sregex_iterator()));
}

TEST(Plot, CurvesHaveAPointPerStepOnEachSeriesAndSkipNonFiniteValues) {
  TempDir dir;
  const std::string path = dir.file("c.svg");
  const double nan = std::numeric_limits<double>::quiet_NaN();
  writeTrainingCurves(path, {1, 2, 3, 4, 5}, {1.0, 0.5, nan, 0.2, 0.1}, {2, 4, 5}, {3.0, 2.5, nan}, "validation (mm)");
  const std::string svg = io::readWholeFile(path);
  EXPECT_NE(svg.find("<svg"), std::string::npos);
  EXPECT_NE(svg.find("validation (mm)"), std::string::npos);
  std::vector<size_t> counts;
  const std::regex line(R"(<polyline[^>]*points="([^"]*)\")");
  for (auto it = std::sregex_iterator(svg.begin(), svg.end(), line); it != std::sregex_iterator(); ++it)
    counts.push_back(pointsOf((*it)[1].str()));
  ASSERT_EQ(counts.size(), 3u);
  EXPECT_EQ(counts[0], 4u);  // the loss, light: the NaN left out
  EXPECT_EQ(counts[1], 4u);  // its running mean (over one step in so short a run)
  EXPECT_EQ(counts[2], 2u);  // the validation error
}

TEST(Plot, AMissingFolderIsNamedAndNothingIsWritten) {
  TempDir dir;
  const std::string path = dir.file("no/such/c.svg");
  expectThrowContaining<IoError>([&] { writeTrainingCurves(path, {1}, {1.0}, {}, {}, "v"); }, "no/such");
  EXPECT_FALSE(std::filesystem::exists(path));
}

}  // namespace
}  // namespace st::pipeline
