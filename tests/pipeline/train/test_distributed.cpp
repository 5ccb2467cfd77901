// The MPI layer (pipeline/train/distributed.h) in one process: shares split
// consecutive runs, the group-order sum is the in-order fold, collectives of one
// rank return their input. Several ranks: tests/pipeline/cli/test_mpi.sh.
#include "pipeline/train/distributed.h"

#include <gtest/gtest.h>

#include <bit>
#include <cmath>
#include <limits>
#include <vector>

#include "model/errors.h"

namespace st::pipeline::dist {
namespace {

TEST(Distributed, OneProcessSharesAndFoldsInGroupOrder) {
  EXPECT_FALSE(dist::initialised());
  EXPECT_EQ(dist::rank(), 0);
  EXPECT_EQ(dist::size(), 1);
  for (size_t n : {0, 1, 7, 8, 100})
    for (int ranks : {1, 2, 3, 4}) {
      size_t next = 0;
      for (int r = 0; r < ranks; ++r) {  // consecutive, covering, at most one apart in size
        const dist::Share s = dist::shareOf(n, r, ranks);
        EXPECT_EQ(s.begin, next);
        EXPECT_LE(s.end - s.begin, n / size_t(ranks) + 1);
        EXPECT_GE(s.end - s.begin, n / size_t(ranks));
        next = s.end;
      }
      EXPECT_EQ(next, n);
    }
  // the fold is ((g0 + g1) + g2), element by element: values where the order changes the float sum
  const std::vector<float> g0{1e8f, 1.0f, 3.0f}, g1{-1e8f, 1e-8f, 4.0f}, g2{0.5f, -1.0f, 5.0f};
  std::vector<float> out(3);
  dist::sumInGroupOrder({g0.data(), g1.data(), g2.data()}, 3, {3}, out.data());
  for (size_t i = 0; i < 3; ++i) EXPECT_EQ(out[i], (g0[i] + g1[i]) + g2[i]);
  EXPECT_NE((g0[0] + g1[0]) + g2[0], g0[0] + (g1[0] + g2[0]));  // the case above tells the orders apart
  EXPECT_THROW(dist::sumInGroupOrder({g0.data()}, 3, {2}, out.data()), ValueError);
  EXPECT_EQ(dist::allgatherv(std::vector<double>{1, 2}), (std::vector<double>{1, 2}));
  EXPECT_EQ(dist::anyBits(5u), 5u);
}

TEST(Distributed, AddingGroupsInOrderSumsThemAndFindsEveryNonFiniteSum) {
  // the trainer's single-process sum: the same order as sumInGroupOrder, over a range
  const std::vector<float> g0{1e8f, 1.0f, 3.0f, 7.0f}, g1{-1e8f, 1e-8f, 4.0f, 8.0f}, g2{0.5f, -1.0f, 5.0f, 9.0f};
  std::vector<float> out(4, -1.0f);
  EXPECT_TRUE(dist::addGroupsInOrder({g0.data(), g1.data(), g2.data()}, 1, 3, out.data()));
  EXPECT_EQ(out[0], -1.0f);  // outside the range: untouched
  EXPECT_EQ(out[3], -1.0f);
  for (size_t i = 1; i < 3; ++i) EXPECT_EQ(out[i], (g0[i] + g1[i]) + g2[i]);
  EXPECT_TRUE(dist::addGroupsInOrder({g0.data(), g1.data(), g2.data()}, 0, 4, out.data()));
  EXPECT_EQ(out[0], (g0[0] + g1[0]) + g2[0]);
  EXPECT_NE(out[0], g0[0] + (g1[0] + g2[0]));
  EXPECT_THROW(dist::addGroupsInOrder({}, 0, 4, out.data()), ValueError);
  // finite: the largest float, the smallest subnormal, zeros of both signs; else not
  const float inf = std::numeric_limits<float>::infinity(), nan = std::numeric_limits<float>::quiet_NaN();
  const float big = std::numeric_limits<float>::max(), tiny = std::numeric_limits<float>::denorm_min();
  for (const float v : {big, -big, tiny, 0.0f, -0.0f}) {
    std::vector<float> b(37, 0.0f), sum(37);
    b[29] = v;
    EXPECT_TRUE(dist::addGroupsInOrder({b.data()}, 0, 37, sum.data())) << v;
    EXPECT_EQ(sum[29], v);
    EXPECT_TRUE(dist::allFinite(b.data(), 0, 37)) << v;
  }
  for (const float v : {inf, -inf, nan}) {
    std::vector<float> a(37, 1.0f), b(37, 0.0f), sum(37);
    b[29] = v;
    EXPECT_FALSE(dist::addGroupsInOrder({a.data(), b.data()}, 0, 37, sum.data())) << v;
    EXPECT_TRUE(dist::addGroupsInOrder({a.data(), b.data()}, 0, 29, sum.data())) << v;  // not in the range
    EXPECT_FALSE(dist::allFinite(b.data(), 0, 37)) << v;
    EXPECT_TRUE(dist::allFinite(b.data(), 30, 37)) << v;
  }
  // two finite groups whose sum overflows
  const std::vector<float> h{big, big};
  std::vector<float> sum(2);
  EXPECT_FALSE(dist::addGroupsInOrder({h.data(), h.data()}, 0, 2, sum.data()));
  EXPECT_TRUE(std::isinf(sum[0]));
}

TEST(Distributed, AddingGroupsInOrderIsTheSameFoldForEveryGroupCount) {
  // each group count has its own loop (1 to 8 unrolled, more in runs): every one must add
  // in group order, over a range that starts and ends inside a run, and see a non-finite
  // value in any group
  const size_t n = 1300, begin = 3, end = 1201;
  for (size_t G = 1; G <= 11; ++G) {
    std::vector<std::vector<float>> g(G, std::vector<float>(n));
    uint64_t state = 12345 + G;
    for (size_t k = 0; k < G; ++k)
      for (size_t i = 0; i < n; ++i) {  // signs and magnitudes over 2^-12 .. 2^12: the order shows in the bits
        state = state * 6364136223846793005ull + 1442695040888963407ull;
        const float m = 1.0f + float((state >> 40) & 0xffffff) / float(1 << 24);
        g[k][i] = std::ldexp((state >> 33) & 1 ? -m : m, int((state >> 34) % 25) - 12);
      }
    std::vector<const float*> ptr;
    for (const auto& x : g) ptr.push_back(x.data());
    std::vector<float> out(n, -5.0f);
    ASSERT_TRUE(dist::addGroupsInOrder(ptr, begin, end, out.data())) << G;
    size_t orderShows = 0;
    for (size_t i = 0; i < n; ++i) {
      if (i < begin || i >= end) {
        EXPECT_EQ(out[i], -5.0f) << G << " " << i;
        continue;
      }
      float s = g[0][i], r = g[G - 1][i];
      for (size_t k = 1; k < G; ++k) s += g[k][i];
      for (size_t k = G - 1; k-- > 0;) r += g[k][i];
      EXPECT_EQ(std::bit_cast<uint32_t>(out[i]), std::bit_cast<uint32_t>(s)) << G << " " << i;
      orderShows += s != r;
    }
    if (G >= 3) {
      EXPECT_GT(orderShows, 0u) << G;  // the data can tell the orders apart
    }
    for (size_t k = 0; k < G; ++k) {
      std::vector<float> bad = g[k];
      bad[end - 1] = std::numeric_limits<float>::quiet_NaN();
      std::vector<const float*> q = ptr;
      q[k] = bad.data();
      EXPECT_FALSE(dist::addGroupsInOrder(q, begin, end, out.data())) << G << " " << k;
      EXPECT_TRUE(dist::addGroupsInOrder(q, begin, end - 1, out.data())) << G << " " << k;
    }
  }
}

TEST(Distributed, TheCollectivesOfOneRankReturnItsOwnValues) {
  EXPECT_EQ(rankPrefix(), "");
  EXPECT_EQ(shareSizes(5), (std::vector<long>{5}));
  EXPECT_EQ(allgather(uint64_t(42)), (std::vector<uint64_t>{42}));
  EXPECT_EQ(allgatherv(std::vector<float>{1.5f, 2.5f}), (std::vector<float>{1.5f, 2.5f}));
}

}  // namespace
}  // namespace st::pipeline::dist
