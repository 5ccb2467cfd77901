// The one quantile rule of every report (evaluate, evaluate-surface, swaps, error maps).
#include <gtest/gtest.h>

#include <algorithm>
#include <vector>

#include "model/errors.h"
#include "pipeline/eval/statistics.h"

namespace st::pipeline {
namespace {

TEST(Statistics, QuantileIsTheNearestRankOfTheSortedList) {
  std::vector<float> odd{5, 1, 4, 2, 3};  // sorted 1 2 3 4 5
  EXPECT_EQ(quantile(odd, 0.5), 3.0);
  EXPECT_EQ(quantile(odd, 0.0), 1.0);
  EXPECT_EQ(quantile(odd, 1.0), 5.0);
  EXPECT_EQ(quantile(odd, 0.95), 5.0);   // index round(3.8) = 4
  EXPECT_EQ(quantile(odd, 0.6), 3.0);    // index round(2.4) = 2
  EXPECT_EQ(quantile(odd, 0.625), 4.0);  // index round(2.5) = 3: halves round up
  std::vector<float> even{40, 10, 30, 20};
  EXPECT_EQ(quantile(even, 0.5), 30.0);  // the upper middle, as v[n / 2]
  // 21 values: the rule rounds the rank (an earlier error-map scale truncated it)
  std::vector<float> many(21);
  for (int i = 0; i < 21; ++i) many[size_t(i)] = float(20 - i);
  EXPECT_EQ(quantile(many, 0.95), 19.0);  // index round(19.0) = 19
  EXPECT_EQ(quantile(many, 0.97), 19.0);  // round(19.4) = 19, truncation too
  EXPECT_EQ(quantile(many, 0.98), 20.0);  // round(19.6) = 20, truncation would give 19
}

TEST(Statistics, QuantileKeepsTheValuesClampsQAndRefusesEmptyLists) {
  std::vector<float> v{3, 1, 2};
  EXPECT_EQ(quantile(v, -1.0), 1.0);
  EXPECT_EQ(quantile(v, 2.0), 3.0);
  std::sort(v.begin(), v.end());
  EXPECT_EQ(v, (std::vector<float>{1, 2, 3}));  // reordered, never changed
  std::vector<float> empty;
  EXPECT_THROW(quantile(empty, 0.5), ValueError);
}

}  // namespace
}  // namespace st::pipeline
