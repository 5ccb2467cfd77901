// model/init.h: the RNG's shuffles (the draws every seeded order in the project is made of).
#include <gtest/gtest.h>

#include <algorithm>
#include <numeric>
#include <vector>

#include "model/init.h"

namespace st {
namespace {

std::vector<int> iota(int n) {
  std::vector<int> v(size_t(n), 0);
  std::iota(v.begin(), v.end(), 0);
  return v;
}

TEST(Shuffle, IsAPermutationDrawnAsFisherYatesFromTheTop) {
  std::vector<int> v = iota(50);
  Rng a(9);
  shuffle(v, a);
  std::vector<int> sorted = v;
  std::sort(sorted.begin(), sorted.end());
  EXPECT_EQ(sorted, iota(50));
  EXPECT_NE(v, iota(50));
  // the same draws as the loop written out
  std::vector<int> w = iota(50);
  Rng b(9);
  for (size_t k = w.size(); k > 1; --k) std::swap(w[k - 1], w[b.next() % k]);
  EXPECT_EQ(v, w);
  EXPECT_EQ(a.next(), b.next());  // and no more draws
  std::vector<int> empty, one{7};
  shuffle(empty, a);
  shuffle(one, a);
  EXPECT_EQ(one, std::vector<int>{7});
}

TEST(Shuffle, EveryPositionIsAboutEquallyLikely) {
  // 3 items, 6000 shuffles: each item lands at each position about 2000 times
  int count[3][3] = {};
  Rng rng(1);
  for (int t = 0; t < 6000; ++t) {
    std::vector<int> v = iota(3);
    shuffle(v, rng);
    for (int p = 0; p < 3; ++p) ++count[v[size_t(p)]][p];
  }
  for (auto& row : count)
    for (int c : row) EXPECT_NEAR(c, 2000, 200);
}

TEST(PartialShuffle, TheFrontIsASampleWithoutReplacementAndTheRestIsKept) {
  std::vector<int> v = iota(20);
  Rng a(4);
  partialShuffle(v, 5, a);
  std::vector<int> sorted = v;
  std::sort(sorted.begin(), sorted.end());
  EXPECT_EQ(sorted, iota(20));  // still a permutation: the front 5 are distinct
  std::vector<int> w = iota(20);
  Rng b(4);
  for (size_t k = 0; k < 5; ++k) std::swap(w[k], w[k + size_t(b.next() % uint64_t(w.size() - k))]);
  EXPECT_EQ(v, w);
  // take beyond the size stops at the size (a full shuffle, n - 1 useful draws)
  std::vector<int> x = iota(4);
  Rng c(2);
  partialShuffle(x, 10, c);
  sorted = x;
  std::sort(sorted.begin(), sorted.end());
  EXPECT_EQ(sorted, iota(4));
  // uniform over the items: each of 4 is first about a quarter of the time
  int first[4] = {};
  Rng d(3);
  for (int t = 0; t < 8000; ++t) {
    std::vector<int> y = iota(4);
    partialShuffle(y, 1, d);
    ++first[y[0]];
  }
  for (int f : first) EXPECT_NEAR(f, 2000, 200);
}

}  // namespace
}  // namespace st
