// What a training step costs across MPI ranks (docs/CLUSTER.md), at MODEL-SPEC's
// default size. Run under mpirun; rank 0 reports:
//
//   mpirun -np 2 build/shape-transformer-bench-mpi --benchmark_format=json
//
// - BM_CopyCeiling: memcpy of one gradient (4 x P bytes) on this machine, the
//   limit for moving it between processes that share memory.
// - BM_Allreduce: one MPI_Allreduce (sum) of the flat gradient, the conventional
//   exchange, for comparison.
// - BM_GradientExchange: the trainer's exchange: the step's G gradient groups
//   summed in group order (dist::sumInGroupOrder: one message per group slice and
//   rank, the fold, MPI_Allgatherv), the groups split over the ranks.
// - BM_StepCompute / BM_Step: the README recipe's step (16 scans x (64 + 64)
//   points, 8 gradient groups, this rank's share) without and with the exchange
//   and the sharded AdamW update, the data pipeline left out: steps/s for a given rank x
//   thread split, and the fraction of the GEMM ceiling (bench_model.cpp) it reaches.
//
// Every benchmark has a fixed iteration count: all ranks must run the same
// number of collectives.
#include <benchmark/benchmark.h>
#include <mpi.h>
#include <tbb/global_control.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include "model/adamw.h"
#include "model/init.h"
#include "model/network.h"
#include "pipeline/train/distributed.h"

namespace st {
namespace {

Parameters<float> defaultModel() {
  return initializeParameters(std::make_shared<const ParameterLayout>(ModelConfig{}), 1);
}

Mat<float> randomPoints(Index n, uint64_t seed, double scale) {
  Rng rng(seed);
  Mat<float> m(n, 3);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = float(scale * rng.normal());
  return m;
}

void addCommon(benchmark::State& state, double bytesSent) {
  state.counters["ranks"] = pipeline::dist::size();
  state.counters["threads_per_rank"] = tbb::this_task_arena::max_concurrency();
  state.counters["bytes_sent_per_rank"] = bytesSent;
}

void BM_CopyCeiling(benchmark::State& state) {
  const size_t P = defaultModel().values.size();
  std::vector<float> a(P, 1.0f), b(P);
  for (auto _ : state) {
    std::memcpy(b.data(), a.data(), P * sizeof(float));
    benchmark::ClobberMemory();
  }
  state.counters["GB/s"] = benchmark::Counter(double(P) * 4e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["parameters"] = double(P);
}
BENCHMARK(BM_CopyCeiling)->Iterations(400)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_Allreduce(benchmark::State& state) {
  const size_t P = defaultModel().values.size();
  std::vector<float> a(P, 1.0f), b(P);
  for (auto _ : state) MPI_Allreduce(a.data(), b.data(), int(P), MPI_FLOAT, MPI_SUM, MPI_COMM_WORLD);
  const double N = pipeline::dist::size();
  addCommon(state, 2 * (N - 1) / N * double(P) * 4);  // a ring's send volume
  state.counters["parameters"] = double(P);
}
BENCHMARK(BM_Allreduce)->Iterations(200)->Unit(benchmark::kMicrosecond)->UseRealTime();

/// The send volume per rank of sumInGroupOrder: its groups' slices for the other ranks,
/// then its folded slice to each of them.
double exchangeBytes(size_t P, size_t groups) {
  const int N = pipeline::dist::size(), me = pipeline::dist::rank();
  if (N == 1) return 0;
  const pipeline::dist::Share mine = pipeline::dist::shareOf(groups, me, N);
  const double slice = double(P) / N, own = double(mine.end - mine.begin);
  return own * slice * (N - 1) * 4 + slice * (N - 1) * 4;
}

void BM_GradientExchange(benchmark::State& state) {
  const size_t G = size_t(state.range(0));
  const Parameters<float> p = defaultModel();
  const size_t P = p.values.size();
  const pipeline::dist::Share mine = pipeline::dist::myShare(G);
  std::vector<std::vector<float>> groups(mine.end - mine.begin, std::vector<float>(P, 0.5f));
  std::vector<const float*> ptrs;
  for (const auto& g : groups) ptrs.push_back(g.data());
  const std::vector<long> groupsOf = pipeline::dist::shareSizes(G);
  std::vector<float> out(P);
  for (auto _ : state) pipeline::dist::sumInGroupOrder(ptrs, P, groupsOf, out.data());
  addCommon(state, exchangeBytes(P, G));
  state.counters["parameters"] = double(P);
}
BENCHMARK(BM_GradientExchange)->ArgName("groups")->Arg(8)->Iterations(200)->Unit(benchmark::kMicrosecond)->UseRealTime();

/// The README recipe's step on this rank's share of 8 gradient groups: each group one batched
/// call over its 2 scans; with `exchange`, the groups summed over the ranks and AdamW.
void step(benchmark::State& state, bool exchange) {
  constexpr size_t S = 16, G = 8;
  constexpr Index ne = 64, nd = 64;
  Parameters<float> p = defaultModel();
  const size_t P = p.values.size();
  std::vector<ShapeSample<float>> shapes;
  for (size_t i = 0; i < S; ++i)
    shapes.push_back({randomPoints(ne, 11 + 4 * i, 1.0), randomPoints(ne, 12 + 4 * i, 0.1),
                      randomPoints(nd, 13 + 4 * i, 1.0), randomPoints(nd, 14 + 4 * i, 0.1)});
  const pipeline::dist::Share mine = pipeline::dist::myShare(G);
  const size_t local = mine.end - mine.begin;
  std::vector<Parameters<float>> gg;
  std::vector<Workspace<float>> ws(local);
  for (size_t k = 0; k < local; ++k) gg.emplace_back(p.layout);
  const std::vector<long> groupsOf = pipeline::dist::shareSizes(G);
  Parameters<float> grad(p.layout);
  AdamW<float> opt(*p.layout);
  for (auto _ : state) {
    tbb::parallel_for(size_t(0), local, [&](size_t k) {
      const size_t g = mine.begin + k;
      std::fill(gg[k].values.begin(), gg[k].values.end(), 0.0f);
      std::vector<ShapeSample<float>> part(shapes.begin() + long(g * S / G), shapes.begin() + long((g + 1) * S / G));
      benchmark::DoNotOptimize(batchLossAndGradient(p, part, gg[k], 1.0f / float(S), {}, &ws[k]));
    });
    if (!exchange) continue;
    std::vector<const float*> ptrs;
    for (const auto& g : gg) ptrs.push_back(g.values.data());
    // as the trainer does: this rank's slice of the sum, its slice of the AdamW update, the weights gathered
    const pipeline::dist::Share slice = pipeline::dist::foldInGroupOrder(ptrs, P, groupsOf, grad.values.data());
    opt.step(p, grad, -1, slice.begin, slice.end);
    pipeline::dist::allgatherSlices(p.values.data(), P);
  }
  const double flops = 3 * double(S) * (encoderForwardFlops(p.config(), ne) + decoderForwardFlops(p.config(), nd));
  state.counters["GFLOP/s"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["steps_per_s"] = benchmark::Counter(1.0, benchmark::Counter::kIsIterationInvariantRate);
  addCommon(state, exchange ? exchangeBytes(P, G) : 0.0);
}
void BM_StepCompute(benchmark::State& state) { step(state, false); }
void BM_Step(benchmark::State& state) { step(state, true); }
BENCHMARK(BM_StepCompute)->Iterations(150)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_Step)->Iterations(150)->Unit(benchmark::kMillisecond)->UseRealTime();

class Silent : public benchmark::BenchmarkReporter {
 public:
  bool ReportContext(const Context&) override { return true; }
  void ReportRuns(const std::vector<Run>&) override {}
};

}  // namespace
}  // namespace st

int main(int argc, char** argv) {
  st::pipeline::dist::init(&argc, &argv);
  if (!st::pipeline::dist::initialised()) {
    std::fprintf(stderr, "shape-transformer-bench-mpi: run it under mpirun (mpirun -np 2 %s)\n", argv[0]);
    return 2;
  }
  // ST_THREADS: worker threads per rank (default: what TBB sees, the rank's binding)
  std::unique_ptr<tbb::global_control> threads;
  if (const char* t = std::getenv("ST_THREADS"))
    threads = std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism,
                                                    size_t(std::max(1L, std::strtol(t, nullptr, 10))));
  benchmark::Initialize(&argc, argv);
  if (st::pipeline::dist::rank() == 0) {
    benchmark::RunSpecifiedBenchmarks();
  } else {
    st::Silent silent;
    benchmark::RunSpecifiedBenchmarks(&silent);
  }
  benchmark::Shutdown();
  st::pipeline::dist::finalize();
  return 0;
}
