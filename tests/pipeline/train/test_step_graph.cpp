// The step graph (pipeline/train/step_graph.h): items stay ordered and bounded in
// flight with slow and out-of-order stages; an exception cancels the graph and is
// rethrown where it was started.
#include "pipeline/train/step_graph.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <functional>
#include <thread>
#include <vector>

#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::expectThrowContaining;

TEST(StepGraph, BoundedInFlightWithASlowConsumerAndOrdered) {
  std::atomic<long> produced{0}, consumed{0}, worst{0};
  std::vector<long> order;
  const long N = 40;
  std::function<bool(long&)> next = [&](long& p) {
    if (produced >= N) return false;
    worst = std::max<long>(worst, produced - consumed);
    p = produced++;
    return true;
  };
  std::function<long(const long&)> assemble = [](const long& p) {
    std::this_thread::sleep_for(std::chrono::microseconds(100 * ((p * 7) % 5)));  // out-of-order finishes
    return p;
  };
  std::function<long(long&&)> consume = [&](long&& b) {
    std::this_thread::sleep_for(std::chrono::milliseconds(3));
    ++consumed;
    return b;
  };
  std::vector<std::function<void(const long&)>> sinks = {[&](const long& r) { order.push_back(r); }};
  const StepGraphStats s = runStepGraph<long, long, long>({2, 3}, next, assemble, consume, sinks);
  EXPECT_EQ(s.items, size_t(N));
  EXPECT_LE(s.maxInFlight, 2u);
  // the source runs at most one item ahead of the limiter
  EXPECT_LE(worst.load(), 3);
  ASSERT_EQ(order.size(), size_t(N));
  for (long i = 0; i < N; ++i) EXPECT_EQ(order[size_t(i)], i);
  EXPECT_GT(s.consumeSeconds, 0.0);
}

TEST(StepGraph, AnExceptionCancelsTheGraphAndIsRethrown) {
  std::atomic<long> produced{0};
  std::function<bool(long&)> next = [&](long& p) {
    p = produced++;
    return produced < 100000;
  };
  std::function<long(const long&)> assemble = [](const long& p) { return p; };
  std::function<long(long&&)> consume = [](long&& b) -> long {
    if (b == 5) throw IoError("disk gone");
    return b;
  };
  std::vector<std::function<void(const long&)>> sinks;
  expectThrowContaining<IoError>(
      [&] { runStepGraph<long, long, long>({2, 1}, next, assemble, consume, sinks); }, "disk gone");
  EXPECT_LT(produced.load(), 20);  // the source stopped soon after
}

}  // namespace
}  // namespace st::pipeline
