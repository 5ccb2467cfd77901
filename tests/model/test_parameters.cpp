// The parameter layout (model/parameters.h) and the config's checks
// (model/config.h): tensors packed in the spec's order without gaps, each XCiT
// block one contiguous range, the variants' tensors where the spec puts them.
#include "model/parameters.h"

#include <gtest/gtest.h>

#include "model/errors.h"
#include "tests/common/numeric.h"

namespace st {
namespace {

using test::tinyDisentangled;

TEST(Layout, TensorsArePackedInOrderWithoutGapsAndBlocksAreContiguous) {
  const ParameterLayout L(test::tinyConfig());
  Index at = 0;
  for (const TensorSlot& t : L.tensors()) {
    ASSERT_EQ(t.offset, at) << t.name;
    EXPECT_EQ(L.find(t.name), &t) << t.name;
    at += t.size();
  }
  EXPECT_EQ(at, L.size());
  EXPECT_EQ(L.tensors().front().name.rfind("encoder.", 0), 0u);
  EXPECT_EQ(L.find("no.such.tensor"), nullptr);
  // every tensor of a block lies in the block's range, and the ranges follow each other
  for (const auto* blocks : {&L.encBlocks, &L.decBlocks}) {
    ASSERT_EQ(blocks->size(), 2u);
    EXPECT_EQ((*blocks)[0].end, (*blocks)[1].begin);
    for (const BlockSlot& b : *blocks)
      for (const LinearSlot& l : {b.qkv, b.proj, b.lpi0, b.lpi1, b.mlp0, b.mlp1}) {
        EXPECT_GE(l.weight, b.begin);
        EXPECT_LE(l.bias + l.out, b.end);
      }
  }
  EXPECT_TRUE(L.decBlocks[0].hasStyle);
  EXPECT_FALSE(L.encBlocks[0].hasStyle);
  // shapes: [out, in] weights, MLP hidden r * w
  const BlockSlot& b = L.encBlocks[0];
  EXPECT_EQ(b.qkv.out, 3 * 8);
  EXPECT_EQ(b.mlp0.out, 2 * 8);
  EXPECT_EQ(b.mlp1.in, 2 * 8);
  // decay on matrices only
  EXPECT_TRUE(L.find(L.tensors()[0].name)->decays() == (L.tensors()[0].shape.size() == 2));
  const Parameters<float> p(std::make_shared<const ParameterLayout>(test::tinyConfig()));
  EXPECT_EQ(Index(p.values.size()), p.layout->size());
}

TEST(Disentangled, LayoutHasTheExpressionMlpLastAndConfigChecks) {
  const ParameterLayout L(tinyDisentangled());
  const ParameterLayout plain(test::tinyConfig());
  ASSERT_NE(L.find("decoder.expression.0.weight"), nullptr);
  EXPECT_EQ(L.find("decoder.expression.0.weight")->shape, (std::vector<int>{8, 3}));
  EXPECT_EQ(L.find("decoder.expression.3.weight")->shape, (std::vector<int>{2, 8}));
  EXPECT_EQ(L.tensors().back().name, "decoder.expression.3.bias");
  EXPECT_EQ(plain.find("decoder.expression.0.weight"), nullptr);
  ModelConfig bad = tinyDisentangled();
  bad.identityCodeSize = bad.codeSize;  // no room for the expression part
  EXPECT_THROW(bad.validate(), ValueError);
  bad.identityCodeSize = 2;
  bad.expressionInputs = 0;
  EXPECT_THROW(bad.validate(), ValueError);
}

}  // namespace
}  // namespace st
