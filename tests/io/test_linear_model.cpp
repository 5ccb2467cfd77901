// The linear (blendshape) face model file of io/linear_model.h: the bundled
// ICT-FaceKit model against its meshes, a model written by hand (F32 and F16
// modes, names, units, evaluate's arithmetic), and every refusal.
#include "io/linear_model.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "io/ply.h"
#include "io/safetensors.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

const std::string kData = std::string(ST_SOURCE_DIR) + "/data/ict-face/";

TEST(LinearShapeModel, BundledFloat16ModesMatchTheFullPrecisionMeshes) {
  const LinearShapeModel m = readLinearShapeModel(kData + "ict-face-model.safetensors");
  EXPECT_EQ(m.identity.rows(), 100);
  EXPECT_EQ(m.expression.rows(), 57);
  EXPECT_EQ(m.identityNames.size(), 100u);
  EXPECT_EQ(m.expressionNames.size(), 57u);
  const Mesh neutral = readPly(kData + "neutral.ply");
  EXPECT_EQ(m.neutral, neutral.vertices);
  EXPECT_EQ(m.faces, neutral.faces);
  std::vector<double> a(100, 0.0);
  a[3] = 1.0;
  const Mesh id3 = readPly(kData + "identity/identity003.ply");
  EXPECT_LT((m.evaluate(a, {}) - id3.vertices).cwiseAbs().maxCoeff(), 0.005f);  // float16 rounding
}

/// A 3-vertex model: 2 identity modes and 1 expression, modes in `dtype` (F32 or F16).
SafetensorsFile tinyModel(DType dtype) {
  SafetensorsFile f;
  const std::vector<float> neutral = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  const std::vector<int32_t> faces = {0, 1, 2};
  f.add("neutral", DType::F32, {3, 3}, neutral.data());
  f.add("faces", DType::I32, {1, 3}, faces.data());
  // identity 0: +x on every vertex; identity 1: +0.5 y on vertex 2; expression 0: -2 z on vertex 0
  const std::vector<float> id = {1, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.5f, 0};
  const std::vector<float> ex = {0, 0, -2, 0, 0, 0, 0, 0, 0};
  if (dtype == DType::F32) {
    f.add("identity", DType::F32, {2, 3, 3}, id.data());
    f.add("expression", DType::F32, {1, 3, 3}, ex.data());
  } else {  // 1, 0.5 and -2 as IEEE halves
    auto half = [](float v) -> uint16_t { return v == 1 ? 0x3c00 : v == 0.5f ? 0x3800 : v == -2 ? 0xc000 : 0; };
    std::vector<uint16_t> hid, hex;
    for (float v : id) hid.push_back(half(v));
    for (float v : ex) hex.push_back(half(v));
    f.add("identity", DType::F16, {2, 3, 3}, hid.data());
    f.add("expression", DType::F16, {1, 3, 3}, hex.data());
  }
  f.metadata["identity_names"] = R"(["wide", "tall"])";
  f.metadata["expression_names"] = R"(["pout"])";
  f.metadata["units"] = "cm";
  return f;
}

TEST(LinearShapeModel, ReadsAHandWrittenModelInEitherPrecisionAndEvaluatesIt) {
  for (const DType dtype : {DType::F32, DType::F16}) {
    test::TempDir d;
    writeSafetensors(d.file("m.safetensors"), tinyModel(dtype));
    const LinearShapeModel m = readLinearShapeModel(d.file("m.safetensors"));
    EXPECT_EQ(m.identityNames, (std::vector<std::string>{"wide", "tall"}));
    EXPECT_EQ(m.expressionNames, (std::vector<std::string>{"pout"}));
    EXPECT_EQ(m.units, "cm");
    ASSERT_EQ(m.identity.rows(), 2);
    ASSERT_EQ(m.identity.cols(), 9);
    const Mat<float> x = m.evaluate({2.0, -1.0}, {0.25});
    Mat<float> want(3, 3);
    want << 2, 0, -0.5f,  //
        3, 0, 0,          //
        2, 0.5f, 0;
    EXPECT_EQ(x, want);
    EXPECT_EQ(m.evaluate({}, {}), m.neutral);  // no coefficients: the neutral
    EXPECT_EQ(m.evaluate({1.0}, {}).col(0), (Eigen::Vector3f(1, 2, 1)));  // fewer than K: the first modes
    EXPECT_THROW(m.evaluate({0, 0, 0}, {}), ShapeError);
    EXPECT_THROW(m.evaluate({}, {0, 0}), ShapeError);
  }
}

TEST(LinearShapeModel, DefaultNamesAndUnits) {
  test::TempDir d;
  SafetensorsFile f = tinyModel(DType::F32);
  f.metadata.clear();
  writeSafetensors(d.file("m.safetensors"), f);
  const LinearShapeModel m = readLinearShapeModel(d.file("m.safetensors"));
  EXPECT_EQ(m.identityNames, (std::vector<std::string>{"iden0", "iden1"}));
  EXPECT_EQ(m.expressionNames, (std::vector<std::string>{"expr0"}));
  EXPECT_EQ(m.units, "mm");
}

TEST(LinearShapeModel, RejectsBadFiles) {
  test::TempDir d;
  auto refused = [&](const SafetensorsFile& f, const std::string& needle) {
    writeSafetensors(d.file("m.safetensors"), f);
    test::expectThrowContaining<FormatError>([&] { readLinearShapeModel(d.file("m.safetensors")); },
                                             "m.safetensors: " + needle);
  };
  auto without = [](const std::string& name) {
    SafetensorsFile f = tinyModel(DType::F32), out;
    out.metadata = f.metadata;
    for (const StTensor& t : f.tensors)
      if (t.name != name) out.tensors.push_back(t);
    return out;
  };
  for (const char* name : {"neutral", "faces", "identity", "expression"})
    refused(without(name), std::string("missing tensor '") + name + "'");
  auto replaced = [&](const std::string& name, DType dtype, std::vector<int64_t> shape, const void* data) {
    SafetensorsFile f = without(name);
    f.add(name, dtype, shape, data);
    return f;
  };
  const std::vector<float> nine(9, 0.0f), eighteen(18, 0.0f);
  const std::vector<double> nineD(9, 0.0);
  refused(replaced("neutral", DType::F64, {3, 3}, nineD.data()), "tensor 'neutral' must be F32 [V, 3]");
  refused(replaced("neutral", DType::F32, {9}, nine.data()), "tensor 'neutral' must be F32 [V, 3]");
  std::vector<float> nan = nine;
  nan[4] = std::nanf("");
  refused(replaced("neutral", DType::F32, {3, 3}, nan.data()), "tensor 'neutral' holds NaN or Inf");
  const std::vector<float> facesF(3, 0.0f);
  refused(replaced("faces", DType::F32, {1, 3}, facesF.data()), "tensor 'faces' must be I32 [F, 3]");
  const std::vector<int32_t> negative = {0, -1, 2};
  refused(replaced("faces", DType::I32, {1, 3}, negative.data()), "tensor 'faces' holds vertex index -1 out of range");
  const std::vector<int32_t> beyond = {0, 1, 3};
  refused(replaced("faces", DType::I32, {1, 3}, beyond.data()), "tensor 'faces' holds vertex index 3 out of range");
  refused(replaced("identity", DType::F32, {2, 9}, eighteen.data()), "tensor 'identity' must have shape [K, 3, 3]");
  refused(replaced("identity", DType::F32, {1, 2, 3}, eighteen.data()), "tensor 'identity' must have shape [K, 3, 3]");
  refused(replaced("expression", DType::F64, {1, 3, 3}, nineD.data()), "tensor 'expression' must be F16 or F32");
  std::vector<float> inf = nine;
  inf[0] = INFINITY;
  refused(replaced("expression", DType::F32, {1, 3, 3}, inf.data()), "tensor 'expression' holds NaN or Inf");
  SafetensorsFile names = tinyModel(DType::F32);
  names.metadata["identity_names"] = R"(["only one"])";
  refused(names, "metadata 'identity_names' does not match the mode count");
  names.metadata["identity_names"] = R"({"not": "an array"})";
  refused(names, "metadata 'identity_names' is not a JSON array of strings");
}

TEST(LinearShapeModel, HalfToFloat) {
  EXPECT_EQ(halfToFloat(0x3c00), 1.0f);
  EXPECT_EQ(halfToFloat(0xc000), -2.0f);
  EXPECT_EQ(halfToFloat(0x3555), 0.333251953125f);              // the half nearest 1/3
  EXPECT_EQ(halfToFloat(0x0001), std::ldexp(1.0f, -24));       // smallest subnormal
  EXPECT_EQ(halfToFloat(0x03ff), std::ldexp(1023.0f, -24));    // largest subnormal
  EXPECT_EQ(halfToFloat(0x0400), std::ldexp(1.0f, -14));       // smallest normal
  EXPECT_EQ(halfToFloat(0x7bff), 65504.0f);
  EXPECT_EQ(halfToFloat(0x8000), -0.0f);
  EXPECT_TRUE(std::signbit(halfToFloat(0x8000)));
  EXPECT_TRUE(std::isinf(halfToFloat(0x7c00)));
  EXPECT_LT(halfToFloat(0xfc00), 0.0f);
  EXPECT_TRUE(std::isnan(halfToFloat(0x7e00)));
  // every finite half: the float's value is sign * 2^(e - 15) * (1 + m / 1024), or a subnormal
  for (uint32_t h = 0; h < 0x10000; ++h) {
    const uint32_t e = (h >> 10) & 0x1f, m = h & 0x3ff;
    if (e == 31) continue;
    const double mag = e == 0 ? std::ldexp(double(m), -24) : std::ldexp(1.0 + double(m) / 1024.0, int(e) - 15);
    ASSERT_EQ(double(halfToFloat(uint16_t(h))), (h & 0x8000) ? -mag : mag) << std::hex << h;
  }
}

}  // namespace
}  // namespace st::io
