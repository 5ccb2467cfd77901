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
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <atomic>
#include <chrono>
#include <map>

#include "model/adamw.h"
#include "model/gemm.h"
#include "model/init.h"
#include "model/network.h"
#include "model/ops.h"
#include "pipeline/apps/applications.h"
#include "pipeline/train/distributed.h"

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

/// Runs `work` (returning the FLOPs it did) on every thread at once, on each
/// thread's own buffers, for 0.5 s; GFLOP/s summed over the threads.
template <class F>
double everyThread(int threads, F&& work) {
  std::atomic<double> flops{0};
  const auto t0 = std::chrono::steady_clock::now();
  tbb::task_arena arena(threads);
  arena.execute([&] {
    const auto running = [&] {
      return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < 0.5;
    };
    tbb::parallel_for(0, threads, [&](int) {
      const double f = work(running);
      double expected = flops.load();
      while (!flops.compare_exchange_weak(expected, expected + f)) {
      }
    }, tbb::static_partitioner());
  });
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return flops.load() / seconds * 1e-9;
}

/// The limit for the engine's arithmetic: an in-cache product of the engine's tile
/// shape (256 tokens x 64 by a 64 -> 256 layer) as the engine computes it
/// (ops::linearForward: gemm.h's kernel, or Eigen where that is off), run by every
/// thread on its own buffers at once. Measured once per process and reported beside
/// the other benchmarks.
double ceilingGflops(int threads) {
  static std::map<std::pair<int, bool>, double> cache;
  const auto key = std::make_pair(threads, gemm::available());
  if (cache.count(key)) return cache[key];
  return cache[key] = everyThread(threads, [](auto running) {
    const Index n = 256, in = 64, out = 256;
    Mat<float> X = Mat<float>::Random(n, in), W = Mat<float>::Random(out, in), Y(n, out);
    const RowVec<float> b = RowVec<float>::Zero(out);
    long reps = 0;
    while (running()) {
      for (int k = 0; k < 50; ++k) ops::linearForward<float>(X, W, b, Y);
      reps += 50;
    }
    benchmark::DoNotOptimize(Y.data());
    return 2.0 * double(n * in * out) * double(reps);
  });
}

/// The cores' peak: independent fused multiply-adds on registers only, the widest
/// the build has (16 floats with AVX-512, 8 with AVX2), 24 chains per thread.
double peakGflops(int threads) {
  static std::map<int, double> cache;
  if (cache.count(threads)) return cache[threads];
  return cache[threads] = everyThread(threads, [](auto running) {
    constexpr int chains = 24, lanes = int(Eigen::internal::packet_traits<float>::size);
    using Packet = Eigen::internal::packet_traits<float>::type;
    Packet acc[chains];
    for (int i = 0; i < chains; ++i) acc[i] = Eigen::internal::pset1<Packet>(1.0f + float(i) * 1e-7f);
    const Packet a = Eigen::internal::pset1<Packet>(0.9999999f), c = Eigen::internal::pset1<Packet>(1e-8f);
    long reps = 0;
    while (running()) {
      for (int r = 0; r < 20000; ++r) {
#pragma GCC unroll 24
        for (int i = 0; i < chains; ++i) acc[i] = Eigen::internal::pmadd(acc[i], a, c);
      }
      reps += 20000;
    }
    Packet sum = acc[0];
    for (int i = 1; i < chains; ++i) sum = Eigen::internal::padd(sum, acc[i]);
    benchmark::DoNotOptimize(Eigen::internal::predux(sum));
    return 2.0 * lanes * chains * double(reps);
  });
}

/// Adds the ceiling and the peak (all threads) and the run's fraction of each to a
/// benchmark that reports "GFLOP/s" as an iteration-invariant rate of `flops` per iteration.
void reportCeiling(benchmark::State& state, double flops) {
  const int threads = tbb::this_task_arena::max_concurrency();
  const double ceiling = ceilingGflops(threads), peak = peakGflops(threads);
  state.counters["ceiling_GFLOP/s"] = ceiling;
  state.counters["of_ceiling"] =
      benchmark::Counter(flops * 1e-9 / ceiling, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["peak_GFLOP/s"] = peak;
  state.counters["of_peak"] = benchmark::Counter(flops * 1e-9 / peak, benchmark::Counter::kIsIterationInvariantRate);
}

/// The ceiling as the engine computes it, and Eigen's product of the same shape
/// (kernel:0; the engine's product before gemm.h) in the same run.
void BM_GemmCeiling(benchmark::State& state) {
  const int threads = int(state.range(0));
  const bool kernel = state.range(1) != 0, was = gemm::available();
  double g = 0;
  gemm::setEnabled(kernel && was);
  for (auto _ : state) g = ceilingGflops(threads);
  gemm::setEnabled(was);
  state.counters["GFLOP/s"] = g;
  state.counters["threads"] = threads;
}
BENCHMARK(BM_GemmCeiling)
    ->ArgNames({"threads", "kernel"})
    ->ArgsProduct({{1, 2}, {1, 0}})
    ->Iterations(1)
    ->Unit(benchmark::kMillisecond);

void BM_FmaPeak(benchmark::State& state) {
  const int threads = int(state.range(0));
  double g = 0;
  for (auto _ : state) g = peakGflops(threads);
  state.counters["GFLOP/s"] = g;
  state.counters["threads"] = threads;
}
BENCHMARK(BM_FmaPeak)->ArgNames({"threads"})->Arg(1)->Arg(2)->Iterations(1)->Unit(benchmark::kMillisecond);

void BM_TrainStep(benchmark::State& state) {
  const Index n = state.range(0);
  Parameters<float> p = defaultModel();
  ShapeSample<float> s{randomPoints(n, 1, 1.0), randomPoints(n, 2, 0.1), randomPoints(n, 3, 1.0),
                       randomPoints(n, 4, 0.1)};
  Parameters<float> g(p.layout);
  AdamW<float> opt(*p.layout);
  ChunkOptions o;
  o.chunk = state.range(1);
  Workspace<float> ws;  // a training loop keeps its buffers between steps:
  lossAndGradient(p, s, g, 1.0f, o, &ws);  // the first step's page faults are not a step's cost
  for (auto _ : state) {
    std::fill(g.values.begin(), g.values.end(), 0.0f);
    benchmark::DoNotOptimize(lossAndGradient(p, s, g, 1.0f, o, &ws));
    opt.step(p, g);
  }
  const double flops = 3 * (encoderForwardFlops(p.config(), n) + decoderForwardFlops(p.config(), n));
  state.counters["GFLOP/s"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  reportCeiling(state, flops);
  state.counters["encoder_tokens"] = double(n);
  state.counters["decoder_tokens"] = double(n);
}
BENCHMARK(BM_TrainStep)->ArgNames({"tokens", "chunk"})->Args({20000, 256})->Args({20000, 128})->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);

/// A training step of the README recipes' shape: S scans x (Ne + Nd) points,
/// summed as the trainer does, + AdamW. batched:1: one batched call over every
/// scan (`train --gradient-groups 1`); batched:G >= 2: G gradient groups of
/// consecutive scans, each a batched call on its own workspace and gradient, the
/// groups in parallel and summed in group order (`--gradient-groups G`; the
/// trainer's default is 4 groups for the ICT and format-2 recipes, 8 for the
/// dense actor's); batched:0: per-scan calls in 8 such groups (the trainer
/// before batched calls).
void BM_TrainSmall(benchmark::State& state) {
  const size_t S = size_t(state.range(0));
  const Index ne = state.range(1), nd = state.range(2);
  Parameters<float> p = defaultModel();
  std::vector<ShapeSample<float>> shapes;
  for (size_t i = 0; i < S; ++i)
    shapes.push_back({randomPoints(ne, 11 + 4 * i, 1.0), randomPoints(ne, 12 + 4 * i, 0.1),
                      randomPoints(nd, 13 + 4 * i, 1.0), randomPoints(nd, 14 + 4 * i, 0.1)});
  const size_t batched = size_t(state.range(3));
  const size_t groups = std::min<size_t>(S, batched == 0 ? 8 : batched);
  std::vector<std::vector<ShapeSample<float>>> parts(groups);
  for (size_t k = 0; k < groups; ++k)
    parts[k].assign(shapes.begin() + long(k * S / groups), shapes.begin() + long((k + 1) * S / groups));
  std::vector<Parameters<float>> gg;
  std::vector<Workspace<float>> ws(groups);
  for (size_t g = 0; g < groups; ++g) gg.emplace_back(p.layout);
  Parameters<float> g(p.layout);
  AdamW<float> opt(*p.layout);
  const ChunkOptions chunk;
  const float w = 1.0f / float(S);
  auto group = [&](size_t k) {  // group k's gradient into gg[k]
    std::fill(gg[k].values.begin(), gg[k].values.end(), 0.0f);
    if (batched > 0) {
      benchmark::DoNotOptimize(batchLossAndGradient(p, parts[k], gg[k], w, chunk, &ws[k]));
      return;
    }
    for (const ShapeSample<float>& sh : parts[k]) lossAndGradient(p, sh, gg[k], w, chunk, &ws[k]);
  };
  std::vector<const float*> sums;  // the groups' gradients, summed in group order as the trainer does
  for (const Parameters<float>& x : gg) sums.push_back(x.values.data());
  if (batched == 1) batchLossAndGradient(p, shapes, g, w, chunk, &ws[0]);  // warm, as in training
  if (batched > 1) tbb::parallel_for(size_t(0), groups, group);
  for (auto _ : state) {
    if (batched == 1) {
      std::fill(g.values.begin(), g.values.end(), 0.0f);
      benchmark::DoNotOptimize(batchLossAndGradient(p, shapes, g, w, chunk, &ws[0]));
      opt.step(p, g);
      continue;
    }
    tbb::parallel_for(size_t(0), groups, group);
    std::atomic<bool> finite{true};
    tbb::parallel_for(tbb::blocked_range<size_t>(0, g.values.size(), 16384), [&](const tbb::blocked_range<size_t>& r) {
      if (!pipeline::dist::addGroupsInOrder(sums, r.begin(), r.end(), g.values.data())) finite = false;
    });
    if (!finite) state.SkipWithError("non-finite gradient");
    opt.step(p, g);
  }
  const double flops = 3 * double(S) * (encoderForwardFlops(p.config(), ne) + decoderForwardFlops(p.config(), nd));
  state.counters["GFLOP/s"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  reportCeiling(state, flops);
  state.counters["steps_per_s"] = benchmark::Counter(1.0, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_TrainSmall)->ArgNames({"scans", "enc", "dec", "batched"})->ArgsProduct({{16}, {64}, {64, 128}, {0, 1, 2, 4}})->Args({24, 125, 375, 0})->Args({24, 125, 375, 1})->Args({24, 125, 375, 4})->Args({24, 125, 375, 8})->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);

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
  reportCeiling(state, decoderForwardFlops(p.config(), n));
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
  reportCeiling(state, encoderForwardFlops(p.config(), n));
}
BENCHMARK(BM_Encode)->Arg(20000)->Unit(benchmark::kMillisecond)->UseRealTime();

/// One iteration of `fit` on an ICT-size face (11,248 points, full-set context):
/// the decoder's forward pass and the gradient with respect to the code only
/// (mean-distance loss), against a decode of the same points measured alongside.
void BM_FitIteration(benchmark::State& state) {
  const Index n = state.range(0);
  const Parameters<float> p = defaultModel();
  const Mat<float> pos = randomPoints(n, 15, 1.0), target = randomPoints(n, 16, 0.1);
  const auto codes = DecoderCodes<float>::global(randomPoints(22, 17, 1.0).reshaped<Eigen::RowMajor>().head(64).transpose());
  Workspace<float> ws;
  std::vector<Mat<float>> cg;
  auto decodeSeconds = [&] {
    const auto t0 = std::chrono::steady_clock::now();
    for (int k = 0; k < 5; ++k) benchmark::DoNotOptimize(decode(p, codes, pos, {}, &ws).data());
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 5;
  };
  decodeSeconds();  // warm the workspace
  const double dec = decodeSeconds();
  for (auto _ : state)
    benchmark::DoNotOptimize(decoderLossAndGradient<float>(p, codes, pos, target, nullptr, &cg, 1.0f, {}, &ws,
                                                    DecoderLoss::MeanDistance));
  state.counters["decode_ms"] = dec * 1e3;
  state.counters["decodes_per_iteration"] =
      benchmark::Counter(dec, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_FitIteration)->ArgName("points")->Arg(11248)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);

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

/// The row-wise passes of a training step, one at a time on one tile (256 tokens x w
/// channels, in cache, one thread): ns per element, the figures docs/ENGINE.md's floor
/// of a step adds up ("What bounds a step now"). pass: 0 GELU (forward), 1 GELU with
/// its derivatives kept (the backward's restore), 2 GELU backward from the kept
/// derivatives with the bias sums, 3 LayerNorm forward, 4 LayerNorm backward, 5 a
/// scaled branch's backward (ops::scaleRowsBackward), 6 a residual add (x + gamma u),
/// 7 a copy.
void BM_RowPass(benchmark::State& state) {
  const int pass = int(state.range(0));
  const Index n = 256, w = state.range(1);
  Rng rng(31);
  const auto random = [&](Index rows, Index cols, double scale) {
    Mat<float> m(rows, cols);
    for (Index i = 0; i < m.size(); ++i) m.data()[i] = float(scale * rng.normal());
    return m;
  };
  const Mat<float> X = random(n, w, 2.0), dY = random(n, w, 1.0), U = random(n, w, 1.0);
  const RowVec<float> g = random(1, w, 1.0), b = random(1, w, 1.0);
  Mat<float> Y(n, w), S(n, w), Xh(n, w), D(n, w);
  RowVec<float> rs(n), dg = RowVec<float>::Zero(w), db = RowVec<float>::Zero(w);
  VecMap<float> dgm(dg.data(), w), dbm(db.data(), w);
  ops::geluForwardKeep<float>(X, Y, S);
  ops::layerNormForward<float>(X, g, b, 1e-6f, Xh, rs, Y);
  for (auto _ : state) {
    switch (pass) {
      case 0: ops::geluForward<float>(X, Y); break;
      case 1: ops::geluForwardKeep<float>(X, Y, S); break;
      case 2: {
        const CMatRef<float> kept(S);
        ops::geluBackwardSums<float>(X, &kept, dY, D, &dbm);
        break;
      }
      case 3: ops::layerNormForward<float>(X, g, b, 1e-6f, Xh, rs, Y); break;
      case 4: ops::layerNormBackward<float>(Xh, rs, g, dY, dgm, dbm, D); break;
      case 5: ops::scaleRowsBackward<float>(dY, U, g, &dgm, D, &dbm); break;
      case 6: D = X + (U.array().rowwise() * g.array()).matrix(); break;
      default: D = U; break;
    }
    benchmark::ClobberMemory();
  }
  benchmark::DoNotOptimize(D.data());
  state.counters["ns_per_element"] =
      benchmark::Counter(double(n * w) * 1e-9, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_RowPass)->ArgNames({"pass", "w"})->ArgsProduct({{0, 1, 2, 3, 4, 5, 6, 7}, {64, 256}});

/// The optimizer's step over the default model's parameters (566k), both threads: a
/// cost per training step that does not shrink with the step's tokens.
void BM_AdamW(benchmark::State& state) {
  Parameters<float> p = defaultModel();
  Parameters<float> g(p.layout);
  for (size_t i = 0; i < g.values.size(); ++i) g.values[i] = float(1e-3 * double(i % 97));
  AdamW<float> opt(*p.layout);
  for (auto _ : state) opt.step(p, g);
  state.counters["parameters"] = double(p.values.size());
}
BENCHMARK(BM_AdamW)->Unit(benchmark::kMicrosecond)->UseRealTime();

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

// --eigen (or its first spelling, --eigen-products): the engine's own AVX-512 kernels
// switched off (gemm::setEnabled(false)): every product and row-wise pass (LayerNorm,
// GELU) on Eigen, to compare the engine with and without them in one binary.
int main(int argc, char** argv) {
  int kept = 1;
  for (int i = 1; i < argc; ++i) {
    if (std::string(argv[i]) == "--eigen" || std::string(argv[i]) == "--eigen-products")
      st::gemm::setEnabled(false);
    else
      argv[kept++] = argv[i];
  }
  argc = kept;
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
