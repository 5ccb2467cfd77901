// The training flow graph's shape, as a reusable oneTBB flow graph:
//
//   source ──► limiter ──► assemble (reads the store) ──► order ──► consume (serial) ──► sinks
//     plans     N in flight    `assemblers` at a time      sequencer    the trainer        progress, log,
//                 ▲                                                        │                checkpoints
//                 └──────────────────── one decrement per consumed item ───┘
//
// The limiter admits at most `inFlight` items between the source and the end
// of `consume`, so memory stays bounded however fast the source and however
// slow the consumer. Batches reach `consume` in the source's order whatever
// the assemblers' timing (sequencer_node), so the result is deterministic.
// An exception in any body cancels the graph; run() rethrows it after every
// node has stopped. The source stops when next() returns false (end of
// training, a time limit, Ctrl-C).
#pragma once
#include <tbb/flow_graph.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <functional>
#include <memory>
#include <tuple>
#include <vector>

namespace st::pipeline {

struct StepGraphOptions {
  size_t inFlight = 2;    ///< items between the limiter and the end of consume, >= 1
  size_t assemblers = 1;  ///< concurrent assemble() calls, >= 1
};

struct StepGraphStats {
  size_t items = 0;
  size_t maxInFlight = 0;       ///< the most items seen between the limiter and the end of consume
  double consumeSeconds = 0;    ///< time inside consume()
  double waitSeconds = 0;       ///< consume idle, waiting for its next item (after the first)
  double dataWaitFraction() const {
    return consumeSeconds + waitSeconds > 0 ? waitSeconds / (consumeSeconds + waitSeconds) : 0;
  }
};

/// next(plan) -> false when there is nothing more; assemble(plan) -> batch (may
/// run concurrently with itself when assemblers > 1); consume(batch) -> report
/// (serial, in order); each sink(report) runs serially, concurrently with consume.
template <class Plan, class Batch, class Report>
StepGraphStats runStepGraph(const StepGraphOptions& options, const std::function<bool(Plan&)>& next,
                            const std::function<Batch(const Plan&)>& assemble,
                            const std::function<Report(Batch&&)>& consume,
                            const std::vector<std::function<void(const Report&)>>& sinks) {
  namespace flow = tbb::flow;
  using Clock = std::chrono::steady_clock;
  struct Item {
    size_t seq = 0;
    std::shared_ptr<Plan> plan;
  };
  struct Ready {
    size_t seq = 0;
    std::shared_ptr<Batch> batch;
  };
  using ReportPtr = std::shared_ptr<const Report>;
  StepGraphStats stats;
  std::atomic<size_t> inFlight{0}, maxInFlight{0};
  size_t seq = 0;
  bool consumedOne = false;
  Clock::time_point lastEnd{};

  flow::graph g;
  flow::input_node<Item> source(g, [&](tbb::flow_control& fc) -> Item {
    auto plan = std::make_shared<Plan>();
    if (!next(*plan)) {
      fc.stop();
      return {};
    }
    return Item{seq++, std::move(plan)};
  });
  flow::limiter_node<Item> limiter(g, std::max<size_t>(options.inFlight, 1));
  flow::function_node<Item, Ready> assembler(g, std::max<size_t>(options.assemblers, 1), [&](const Item& it) {
    const size_t now = ++inFlight;
    size_t seen = maxInFlight.load();
    while (now > seen && !maxInFlight.compare_exchange_weak(seen, now)) {
    }
    return Ready{it.seq, std::make_shared<Batch>(assemble(*it.plan))};
  });
  flow::sequencer_node<Ready> order(g, [](const Ready& r) { return r.seq; });
  using Ports = std::tuple<ReportPtr, flow::continue_msg>;
  flow::multifunction_node<Ready, Ports> consumer(
      g, flow::serial, [&](const Ready& r, typename flow::multifunction_node<Ready, Ports>::output_ports_type& out) {
        const auto start = Clock::now();
        if (consumedOne) stats.waitSeconds += std::chrono::duration<double>(start - lastEnd).count();
        Batch batch = std::move(*r.batch);
        auto report = std::make_shared<const Report>(consume(std::move(batch)));
        lastEnd = Clock::now();
        stats.consumeSeconds += std::chrono::duration<double>(lastEnd - start).count();
        consumedOne = true;
        ++stats.items;
        --inFlight;
        std::get<1>(out).try_put(flow::continue_msg());
        std::get<0>(out).try_put(report);
      });
  std::vector<std::unique_ptr<flow::function_node<ReportPtr>>> sinkNodes;
  for (const auto& sink : sinks) {
    sinkNodes.push_back(std::make_unique<flow::function_node<ReportPtr>>(
        g, flow::serial, [&sink](const ReportPtr& r) { sink(*r); }));
    flow::make_edge(flow::output_port<0>(consumer), *sinkNodes.back());
  }
  flow::make_edge(source, limiter);
  flow::make_edge(limiter, assembler);
  flow::make_edge(assembler, order);
  flow::make_edge(order, consumer);
  flow::make_edge(flow::output_port<1>(consumer), limiter.decrementer());
  source.activate();
  g.wait_for_all();  // rethrows a body's exception once the graph has stopped
  stats.maxInFlight = maxInFlight.load();
  return stats;
}

}  // namespace st::pipeline
