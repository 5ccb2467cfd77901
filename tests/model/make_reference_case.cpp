// Writes a test case for scripts/torch_reference.py: a model at the spec's
// default size with every tensor perturbed away from its initial value, a
// non-trivial normalisation, inputs, and this engine's code and offsets.
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <string>

#include "io/model_file.h"
#include "model/init.h"
#include "model/linear_basis.h"
#include "model/network.h"

using namespace st;

static void writeF32(const std::string& path, const Mat<float>& m) {
  std::ofstream f(path, std::ios::binary);
  f.write(reinterpret_cast<const char*>(m.data()), std::streamsize(m.size() * sizeof(float)));
}

static Mat<float> randomMat(Index r, Index c, Rng& rng, double scale, double shift = 0) {
  Mat<float> m(r, c);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = float(shift + scale * rng.normal());
  return m;
}

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: st_reference_case DIR\n");
    return 2;
  }
  const std::string dir = argv[1];
  ModelConfig c;  // the spec's defaults: w 64, 4 heads, 4 + 4 blocks, r 4, C 64
  c.positionCenter = {12.0, -30.0, 55.0};
  c.positionScale = 90.0;
  c.offsetScale = 4.0;
  c.layerNormEps = 1e-5;
  io::Model m;
  m.params = initializeParameters(std::make_shared<const ParameterLayout>(c), 2024);
  Rng rng(99);
  for (float& v : m.params.values) v += float(0.05 * rng.normal());
  // make the temperatures and layer scales clearly different per head / channel
  for (const TensorSlot& t : m.params.layout->tensors())
    if (t.name.find("temperature") != std::string::npos || t.name.find("gamma") != std::string::npos)
      for (Index i = 0; i < t.size(); ++i) m.params.values[size_t(t.offset + i)] = float(0.5 + rng.uniform());
  m.canonical.vertices = randomMat(4, 3, rng, 50.0);
  m.canonical.faces.resize(2, 3);
  m.canonical.faces << 0, 1, 2, 0, 2, 3;
  io::saveModel(dir + "/model.safetensors", m);

  const Mat<float> ep = randomMat(500, 3, rng, 60.0, 10.0), eo = randomMat(500, 3, rng, 5.0);
  const Mat<float> dp = randomMat(700, 3, rng, 60.0, 10.0);
  ChunkOptions opt;
  opt.chunk = 96;
  const RowVec<float> z = encode(m.params, ep, eo, opt);
  const Mat<float> off = decode(m.params, DecoderCodes<float>::global(z), dp, opt);
  writeF32(dir + "/enc_positions.f32", ep);
  writeF32(dir + "/enc_offsets.f32", eo);
  writeF32(dir + "/dec_positions.f32", dp);
  writeF32(dir + "/code.f32", z);
  writeF32(dir + "/offsets.f32", off);
  // MODEL-SPEC "Decoding against a context": 300 other points decoded against the
  // context of the 700 decoder points
  const Mat<float> qp = randomMat(300, 3, rng, 60.0, 10.0);
  const DecoderCodes<float> zc = DecoderCodes<float>::global(z);
  writeF32(dir + "/context_queries.f32", qp);
  writeF32(dir + "/context_offsets.f32", decode(m.params, zc, qp, decoderContext(m.params, zc, dp, opt), opt));

  // A format-2 model (MODEL-SPEC "Linear basis"): 40 of the 64 code entries drive a basis on a
  // 30-vertex canonical; its code of a mesh (the fit at every vertex, the network on the
  // residual) and its offsets at points inside the canonical's triangles.
  {
    ModelConfig lc = c;
    lc.linearCodeSize = 40;
    io::Model l;
    l.params = initializeParameters(std::make_shared<const ParameterLayout>(lc), 2025);
    for (float& v : l.params.values) v += float(0.05 * rng.normal());
    const Index V = 30;
    l.canonical.vertices = randomMat(V, 3, rng, 50.0);
    l.canonical.faces.resize(V - 2, 3);
    for (Index f = 0; f < V - 2; ++f) l.canonical.faces.row(f) << int32_t(f), int32_t(f + 1), int32_t(f + 2);
    l.linear = LinearBasis<float>{randomMat(V, 3, rng, 0.5), randomMat(3 * V, 40, rng, 2.0)};
    const std::string ld = dir + "/linear";
    std::string cmd = "mkdir -p '" + ld + "'";
    if (std::system(cmd.c_str()) != 0) return 1;
    io::saveModel(ld + "/model.safetensors", l);
    const Mat<float> mesh = l.canonical.vertices + randomMat(V, 3, rng, 3.0);
    const std::vector<SurfacePoint> all = vertexPoints(V);
    const Mat<float> offsets = mesh - l.canonical.vertices;
    // encodeCode's arithmetic (pipeline/apps/model_codes.cpp), spelled out on the engine's functions
    const RowVec<float> a = fitLinearCoefficients(*l.linear, all, offsets);
    RowVec<float> lz = encode(l.params, l.canonical.vertices,
                              Mat<float>(offsets - linearOffsets(*l.linear, all, Mat<float>(a))), opt);
    lz.head(40) = a;
    std::vector<SurfacePoint> pts;
    Mat<int32_t> corners(50, 3);
    Mat<float> weights(50, 3);
    for (Index i = 0; i < 50; ++i) {
      const Index f = Index(rng.next() % uint64_t(V - 2));
      const float u = float(rng.uniform()), v = float(rng.uniform()) * (1 - u);
      pts.push_back({{f, f + 1, f + 2}, {u, v, 1 - u - v}});
      corners.row(i) << int32_t(f), int32_t(f + 1), int32_t(f + 2);
      weights.row(i) << u, v, 1 - u - v;
    }
    Mat<float> P = Mat<float>::Zero(50, 3);
    for (Index i = 0; i < 50; ++i)
      for (int k = 0; k < 3; ++k) P.row(i) += weights(i, k) * l.canonical.vertices.row(corners(i, k));
    const Mat<float> loff = decode(l.params, DecoderCodes<float>::global(lz), P, opt) +
                            linearOffsets(*l.linear, pts, Mat<float>(lz.head(40)));
    writeF32(ld + "/mesh.f32", mesh);
    writeF32(ld + "/code.f32", lz);
    writeF32(ld + "/offsets.f32", loff);
    writeF32(ld + "/weights.f32", weights);
    std::ofstream cf(ld + "/corners.i32", std::ios::binary);
    cf.write(reinterpret_cast<const char*>(corners.data()), std::streamsize(corners.size() * sizeof(int32_t)));
  }
  return 0;
}
