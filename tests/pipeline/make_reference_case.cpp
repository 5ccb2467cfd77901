// Writes a test case for scripts/torch_reference.py: a model at the spec's
// default size with every tensor perturbed away from its initial value, a
// non-trivial normalisation, inputs, and this engine's code and offsets.
#include <cstdio>
#include <fstream>
#include <string>

#include "io/model_file.h"
#include "model/init.h"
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
  return 0;
}
