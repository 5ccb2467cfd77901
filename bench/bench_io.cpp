// I/O benchmarks: reading a 500k-vertex, 1M-triangle binary PLY against a raw
// fread of the same file (the DESIGN target: within 2x).
#include <benchmark/benchmark.h>
#include <tbb/global_control.h>
#include <unistd.h>

#include <cstdio>
#include <string>
#include <vector>

#include "io/ply.h"
#include "model/init.h"

namespace st {
namespace {

const std::string& denseMeshPath() {
  static const std::string path = [] {
    const std::string p = "/tmp/st-bench-dense-" + std::to_string(::getpid()) + ".ply";
    io::Mesh m;
    const Index side = 708;  // 708^2 ~ 500k vertices, 2 triangles per grid cell
    m.vertices.resize(side * side, 3);
    Rng rng(1);
    for (Index i = 0; i < side * side; ++i)
      m.vertices.row(i) << float(i % side), float(i / side), float(rng.normal() * 0.1);
    m.faces.resize(2 * (side - 1) * (side - 1), 3);
    Index f = 0;
    for (Index y = 0; y + 1 < side; ++y)
      for (Index x = 0; x + 1 < side; ++x) {
        const int32_t a = int32_t(y * side + x), b = a + 1, c = a + int32_t(side), d = c + 1;
        m.faces.row(f++) << a, b, d;
        m.faces.row(f++) << a, d, c;
      }
    io::writePly(p, m);
    std::atexit([] { std::remove(denseMeshPath().c_str()); });
    return p;
  }();
  return path;
}

void BM_ReadPlyBinary(benchmark::State& state) {
  const std::string& path = denseMeshPath();
  for (auto _ : state) {
    io::Mesh m = io::readPly(path);
    benchmark::DoNotOptimize(m.vertices.data());
  }
  state.counters["vertices"] = 708.0 * 708.0;
}
BENCHMARK(BM_ReadPlyBinary)->Unit(benchmark::kMillisecond)->UseRealTime();

// The same on one thread (the reader's blocks otherwise go to every core).
void BM_ReadPlyBinaryOneThread(benchmark::State& state) {
  const std::string& path = denseMeshPath();
  tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
  for (auto _ : state) {
    io::Mesh m = io::readPly(path);
    benchmark::DoNotOptimize(m.vertices.data());
  }
}
BENCHMARK(BM_ReadPlyBinaryOneThread)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_RawFread(benchmark::State& state) {
  const std::string& path = denseMeshPath();
  for (auto _ : state) {
    std::FILE* f = std::fopen(path.c_str(), "rb");
    std::fseek(f, 0, SEEK_END);
    const long n = std::ftell(f);
    std::fseek(f, 0, SEEK_SET);
    std::vector<char> buf(static_cast<size_t>(n));
    benchmark::DoNotOptimize(std::fread(buf.data(), 1, buf.size(), f));
    std::fclose(f);
  }
}
BENCHMARK(BM_RawFread)->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace
}  // namespace st
