// Benchmarks of the engine at MODEL-SPEC's default size (w 64, 4 heads,
// 4 + 4 blocks, MLP ratio 4, 64-d code).
//
//   build/shape-transformer-bench --benchmark_format=json
//
// GFLOP/s counts the model's arithmetic (multiply-adds as 2): forward of
// encoder + decoder, and 3x that for a training step (backward ~ 2x forward);
// recomputation inside the engine is not counted, so it is a rate of useful work.
#include <benchmark/benchmark.h>
#include <sys/resource.h>

#include "model/adamw.h"
#include "model/init.h"
#include "model/network.h"
#include "pipeline/applications.h"

namespace st {
namespace {

Mat<float> randomPoints(Index n, uint64_t seed, double scale) {
  Rng rng(seed);
  Mat<float> m(n, 3);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = float(scale * rng.normal());
  return m;
}

Parameters<float> defaultModel() {
  return initializeParameters(std::make_shared<const ParameterLayout>(ModelConfig{}), 1);
}

void BM_TrainStep(benchmark::State& state) {
  const Index n = state.range(0);
  Parameters<float> p = defaultModel();
  ShapeSample<float> s{randomPoints(n, 1, 1.0), randomPoints(n, 2, 0.1), randomPoints(n, 3, 1.0),
                       randomPoints(n, 4, 0.1)};
  Parameters<float> g(p.layout);
  AdamW<float> opt(*p.layout);
  ChunkOptions o;
  o.chunk = state.range(1);
  Workspace<float> ws;  // a training loop keeps its buffers between steps
  for (auto _ : state) {
    std::fill(g.values.begin(), g.values.end(), 0.0f);
    benchmark::DoNotOptimize(lossAndGradient(p, s, g, 1.0f, o, &ws));
    opt.step(p, g);
  }
  const double flops = 3 * (encoderForwardFlops(p.config(), n) + decoderForwardFlops(p.config(), n));
  state.counters["GFLOP/s"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["encoder_tokens"] = double(n);
  state.counters["decoder_tokens"] = double(n);
}
BENCHMARK(BM_TrainStep)->ArgNames({"tokens", "chunk"})->Args({20000, 256})->Args({20000, 128})->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);

void BM_Decode(benchmark::State& state) {
  const Index n = state.range(0);
  const Parameters<float> p = defaultModel();
  const Mat<float> pos = randomPoints(n, 5, 1.0);
  const auto codes = DecoderCodes<float>::global(randomPoints(1, 6, 1.0).cwiseAbs().replicate(1, 22).leftCols(64));
  ChunkOptions o;
  o.chunk = state.range(1);
  o.memoryBudget = state.range(2) ? size_t(1) << 40 : 0;  // 1: store block inputs, 0: recompute them
  for (auto _ : state) benchmark::DoNotOptimize(decode(p, codes, pos, o).data());
  state.counters["points_per_second"] = benchmark::Counter(double(n), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["GFLOP/s"] =
      benchmark::Counter(decoderForwardFlops(p.config(), n) * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_Decode)
    ->ArgNames({"points", "chunk", "stored"})
    ->Args({500000, 256, 1})
    ->Args({500000, 256, 0})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

void BM_Encode(benchmark::State& state) {
  const Index n = state.range(0);
  const Parameters<float> p = defaultModel();
  const Mat<float> pos = randomPoints(n, 7, 1.0), off = randomPoints(n, 8, 0.1);
  for (auto _ : state) benchmark::DoNotOptimize(encode(p, pos, off).data());
  state.counters["points_per_second"] = benchmark::Counter(double(n), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["GFLOP/s"] =
      benchmark::Counter(encoderForwardFlops(p.config(), n) * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_Encode)->Arg(20000)->Unit(benchmark::kMillisecond)->UseRealTime();

/// 4M points in bounded memory: block inputs are recomputed, never stored.
/// Reports the process's peak resident set (includes everything before it).
void BM_DecodeLarge(benchmark::State& state) {
  const Index n = state.range(0);
  const Parameters<float> p = defaultModel();
  const Mat<float> pos = randomPoints(n, 9, 1.0);
  const auto codes = DecoderCodes<float>::global(randomPoints(1, 6, 1.0).cwiseAbs().replicate(1, 22).leftCols(64));
  ChunkOptions o;
  o.memoryBudget = size_t(256) << 20;
  for (auto _ : state) benchmark::DoNotOptimize(decode(p, codes, pos, o).data());
  struct rusage ru;
  getrusage(RUSAGE_SELF, &ru);
  state.counters["peak_rss_MiB"] = double(ru.ru_maxrss) / 1024.0;
  state.counters["points_per_second"] = benchmark::Counter(double(n), benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_DecodeLarge)->Arg(4000000)->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(1);

/// decode-batch: 32 codes x an ICT-size topology (11,248 points), through the
/// flow graph (concurrent decodes) against a plain loop of decodes; rates in meshes/s.
void BM_DecodeBatch(benchmark::State& state) {
  const Parameters<float> p = defaultModel();
  io::Mesh topo;
  topo.vertices = randomPoints(11248, 7, 1.0);
  std::vector<DecoderCodes<float>> codes;
  for (int i = 0; i < 32; ++i) {
    const Mat<float> z = randomPoints(22, 10 + uint64_t(i), 1.0);  // 66 numbers
    codes.push_back(DecoderCodes<float>::global(Eigen::Map<const RowVec<float>>(z.data(), 64)));
  }
  const bool graph = state.range(0) == 1;
  for (auto _ : state) {
    if (graph) {
      pipeline::decodeBatch(p, codes, topo, [](size_t, const io::Mesh& m) { benchmark::DoNotOptimize(m.vertices.data()); }, {});
    } else {
      Workspace<float> ws;
      for (const auto& c : codes) benchmark::DoNotOptimize(decode(p, c, topo.vertices, {}, &ws).data());
    }
  }
  state.counters["meshes_per_s"] = benchmark::Counter(double(codes.size()) * double(state.iterations()), benchmark::Counter::kIsRate);
}
BENCHMARK(BM_DecodeBatch)->ArgNames({"graph"})->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);

}  // namespace
}  // namespace st

BENCHMARK_MAIN();
