#include "model/parameters.h"

namespace st {

ParameterLayout::ParameterLayout(const ModelConfig& config) : config_(config) {
  config_.validate();
  const int w = config_.width;
  encPosition = addMlp4("encoder.position", 3, w);
  encOffset = addMlp4("encoder.offset", 3, w);
  encMerge = addLinear("encoder.merge", 2 * w, w);
  encQuery = add("encoder.query", {w});
  for (int b = 0; b < config_.encoderBlocks; ++b)
    encBlocks.push_back(addBlock("encoder.blocks." + std::to_string(b), false));
  encNorm = addNorm("encoder.norm", w);
  encCode = addLinear("encoder.code", w, config_.codeSize);

  decPosition = addMlp4("decoder.position", 3, w);
  for (int i = 0; i < 4; ++i)
    decStyle[i] = addLinear("decoder.style." + std::to_string(i), i == 0 ? config_.codeSize : w, w);
  for (int b = 0; b < config_.decoderBlocks; ++b)
    decBlocks.push_back(addBlock("decoder.blocks." + std::to_string(b), true));
  decNorm = addNorm("decoder.norm", w);
  decOffset = addMlp4("decoder.offset", w, 3);
  if (config_.disentangled())
    decExpression = addMlp4("decoder.expression", config_.expressionInputs, config_.expressionCodeSize());
}

const TensorSlot* ParameterLayout::find(const std::string& name) const {
  auto it = byName_.find(name);
  return it == byName_.end() ? nullptr : &tensors_[it->second];
}

Index ParameterLayout::add(const std::string& name, std::vector<int> shape) {
  TensorSlot t;
  t.name = name;
  t.offset = size_;
  t.shape = std::move(shape);
  size_ += t.size();
  byName_[name] = tensors_.size();
  tensors_.push_back(std::move(t));
  return tensors_.back().offset;
}

LinearSlot ParameterLayout::addLinear(const std::string& prefix, int in, int out) {
  LinearSlot s;
  s.in = in;
  s.out = out;
  s.weight = add(prefix + ".weight", {out, in});
  s.bias = add(prefix + ".bias", {out});
  return s;
}

NormSlot ParameterLayout::addNorm(const std::string& prefix, int dim) {
  NormSlot s;
  s.dim = dim;
  s.weight = add(prefix + ".weight", {dim});
  s.bias = add(prefix + ".bias", {dim});
  return s;
}

Mlp4Slot ParameterLayout::addMlp4(const std::string& prefix, int in, int out) {
  const int w = config_.width;
  Mlp4Slot m;
  for (int i = 0; i < 4; ++i) m[i] = addLinear(prefix + "." + std::to_string(i), i == 0 ? in : w, i == 3 ? out : w);
  return m;
}

BlockSlot ParameterLayout::addBlock(const std::string& p, bool withStyle) {
  const int w = config_.width, hidden = config_.mlpRatio * config_.width;
  BlockSlot b;
  b.begin = size_;
  if (withStyle) {
    b.hasStyle = true;
    b.style = addLinear(p + ".style", w, w);
  }
  b.norm1 = addNorm(p + ".norm1", w);
  b.qkv = addLinear(p + ".attn.qkv", w, 3 * w);
  b.temperature = add(p + ".attn.temperature", {config_.heads});
  b.proj = addLinear(p + ".attn.proj", w, w);
  b.gamma1 = add(p + ".gamma1", {w});
  b.norm3 = addNorm(p + ".norm3", w);
  b.lpi0 = addLinear(p + ".lpi.0", w, w);
  b.lpi1 = addLinear(p + ".lpi.1", w, w);
  b.gamma3 = add(p + ".gamma3", {w});
  b.norm2 = addNorm(p + ".norm2", w);
  b.mlp0 = addLinear(p + ".mlp.0", w, hidden);
  b.mlp1 = addLinear(p + ".mlp.1", hidden, w);
  b.gamma2 = add(p + ".gamma2", {w});
  b.end = size_;
  return b;
}

}  // namespace st
