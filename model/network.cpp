// The network's cost model (FLOPs per point); the templates are in
// network_impl.h, instantiated by network_float.cpp and network_double.cpp.
#include "model/network.h"

#include <algorithm>

namespace st {

namespace {
double blockFlops(const ModelConfig& c) {
  const double w = c.width, r = c.mlpRatio, dh = c.headDim();
  // qkv + proj + lpi + mlp + (Q^T K and V A^T per head)
  return 2 * (3 * w * w + w * w + 2 * w * w + 2 * r * w * w) + 2 * 2 * w * dh;
}
double mlp4Flops(double in, double w, double out) { return 2 * (in * w + 2 * w * w + w * out); }
}  // namespace

Index batchChunk(Index tokens, Index chunk) {
  // Up to 5 chunks' worth of tokens: the fewest tiles of up to 5/4 chunk (at most 4), so a
  // gradient group of a few scans is one tile, one slab, adding straight into its gradient,
  // and an ICT batch's 16 x 64 + 16 encoder tokens make 4 tiles of 272 (not 8 of 144: half
  // the slab buffers to zero and sum, 3 % faster steps). More: a multiple of 4 tiles of at
  // most a chunk, so they spread evenly over 2 or 4 threads. Equal tiles but for the last,
  // rows rounded up to 16.
  chunk = std::max<Index>(1, chunk);
  const Index least = (tokens + chunk - 1) / chunk;
  const Index tiles = 4 * tokens <= 5 * 4 * chunk ? std::max<Index>(1, (4 * tokens + 5 * chunk - 1) / (5 * chunk))
                                                   : (least + 3) / 4 * 4;
  return std::max<Index>(1, ((tokens + tiles - 1) / tiles + 15) / 16 * 16);
}

double encoderForwardFlops(const ModelConfig& c, Index points) {
  const double w = c.width, dh = c.headDim();
  // After the last block only the query token is read: that block needs Q, K
  // and their sums from every token, the rest for one token only.
  const double lastBlock = 2 * (2 * w * w) + 2 * w * dh;
  const double perToken = 2 * mlp4Flops(3, w, w) + 2 * 2 * w * w + (c.encoderBlocks - 1) * blockFlops(c) + lastBlock;
  return perToken * double(points);
}

double decoderForwardFlops(const ModelConfig& c, Index points) {
  const double w = c.width;
  const double perToken = mlp4Flops(3, w, w) + mlp4Flops(w, w, 3) + c.decoderBlocks * blockFlops(c);
  return perToken * double(points);
}

}  // namespace st
