// What a stage says while it works (pipeline/report.h): nothing without a sink,
// formatted lines and status lines to the sinks that are set.
#include "pipeline/report.h"

#include <gtest/gtest.h>

#include <string>
#include <vector>

namespace st::pipeline {
namespace {

TEST(Report, FormatsIntoTheSinksThatAreSet) {
  EXPECT_EQ(format("%s %d %.2f", "step", 12, 0.125), "step 12 0.12");
  EXPECT_EQ(format("%s", std::string(5000, 'x').c_str()).size(), 5000u);  // longer than any fixed buffer
  Report none;
  EXPECT_FALSE(bool(none));
  none.say("nobody hears %d", 1);  // no sink: nothing, no crash
  none.show(true, "nor %d", 2);
  std::vector<std::string> lines, statuses;
  Report r;
  r.line = [&](const std::string& s) { lines.push_back(s); };
  EXPECT_TRUE(bool(r));
  r.say("train: %d steps", 3);
  r.show(false, "step %d", 4);  // no status sink: the line sink
  ASSERT_EQ(lines.size(), 2u);
  EXPECT_EQ(lines[0], "train: 3 steps");
  EXPECT_EQ(lines[1], "step 4");
  r.status = [&](const std::string& s, bool keep) { statuses.push_back(s + (keep ? " (kept)" : "")); };
  r.show(true, "done %d", 5);
  ASSERT_EQ(statuses.size(), 1u);
  EXPECT_EQ(statuses[0], "done 5 (kept)");
  EXPECT_EQ(lines.size(), 2u);
}

}  // namespace
}  // namespace st::pipeline
