// The model config's checks (model/config.h): the defaults and a disentangled
// split pass; each field out of range is a ValueError naming it.
#include "model/config.h"

#include <gtest/gtest.h>

#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "tests/common/temp_dir.h"

namespace st {
namespace {

using test::expectThrowContaining;

TEST(Config, DefaultsAndADisentangledSplitAreValid) {
  ModelConfig c;
  EXPECT_NO_THROW(c.validate());
  EXPECT_EQ(c.headDim(), 16);
  EXPECT_FALSE(c.disentangled());
  EXPECT_EQ(c.expressionCodeSize(), 0);
  c.identityCodeSize = 40;
  c.expressionInputs = 57;
  EXPECT_NO_THROW(c.validate());
  EXPECT_TRUE(c.disentangled());
  EXPECT_EQ(c.expressionCodeSize(), 24);
}

TEST(Config, EachFieldOutOfRangeIsNamed) {
  const double inf = std::numeric_limits<double>::infinity();
  const std::vector<std::pair<std::function<void(ModelConfig&)>, std::string>> cases = {
      {[](ModelConfig& c) { c.width = 0; }, "width"},
      {[](ModelConfig& c) { c.heads = 3; }, "multiple of heads"},
      {[](ModelConfig& c) { c.encoderBlocks = -1; }, "encoder_blocks"},
      {[](ModelConfig& c) { c.decoderBlocks = 65; }, "decoder_blocks"},
      {[](ModelConfig& c) { c.mlpRatio = 0; }, "mlp_ratio"},
      {[](ModelConfig& c) { c.codeSize = 0; }, "code_size"},
      {[](ModelConfig& c) { c.layerNormEps = 0; }, "layer_norm_eps"},
      {[&](ModelConfig& c) { c.positionScale = inf; }, "position_scale"},
      {[](ModelConfig& c) { c.offsetScale = -1; }, "offset_scale"},
      {[](ModelConfig& c) { c.positionCenter[1] = std::numeric_limits<double>::quiet_NaN(); }, "position_center"},
      {[](ModelConfig& c) { c.identityCodeSize = 8; }, "must both be zero or both positive"},
      {[](ModelConfig& c) {
         c.identityCodeSize = c.codeSize;
         c.expressionInputs = 3;
       }, "below code_size"},
      {[](ModelConfig& c) { c.expressionInputs = 5000; }, "expression_inputs"},
  };
  for (const auto& [edit, needle] : cases) {
    SCOPED_TRACE(needle);
    ModelConfig c;
    edit(c);
    expectThrowContaining<ValueError>([&] { c.validate(); }, needle);
  }
}

}  // namespace
}  // namespace st
