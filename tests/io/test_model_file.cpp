// Model files (io/model_file.h): the network, its canonical surface, UVs, the
// disentangled and linear variants round-trip bit for bit; every broken file is
// rejected with a message naming the tensor or key.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstring>

#include "io/atomic_file.h"
#include "io/model_file.h"
#include "io/safetensors.h"
#include "model/errors.h"
#include "model/init.h"
#include "tests/common/numeric.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;

Model smallModel() {
  Model m;
  m.params = initializeParameters(std::make_shared<const ParameterLayout>(test::tinyConfig()), 3);
  m.canonical.vertices = test::randomMat(4, 3, 1).cast<float>();
  m.canonical.faces.resize(2, 3);
  m.canonical.faces << 0, 1, 2, 0, 2, 3;
  return m;
}

TEST(ModelFile, RoundTripIsBitIdentical) {
  TempDir dir;
  Model m = smallModel();
  EncoderSamples s;
  s.face = {1, 0};
  s.barycentric.resize(2, 3);
  s.barycentric << 0.2f, 0.3f, 0.5f, 1.0f, 0.0f, 0.0f;
  m.samples = s;
  saveModel(dir.file("m.safetensors"), m);
  const Model r = loadModel(dir.file("m.safetensors"));
  EXPECT_EQ(r.params.values, m.params.values);
  EXPECT_EQ(r.canonical.vertices, m.canonical.vertices);
  EXPECT_EQ(r.canonical.faces, m.canonical.faces);
  ASSERT_TRUE(r.samples);
  EXPECT_EQ(r.samples->face, s.face);
  EXPECT_EQ(r.samples->barycentric, s.barycentric);
  EXPECT_EQ(r.config().offsetScale, m.config().offsetScale);
  EXPECT_EQ(r.config().positionCenter, m.config().positionCenter);
  saveModel(dir.file("m2.safetensors"), r);
  EXPECT_EQ(readWholeFile(dir.file("m2.safetensors")), readWholeFile(dir.file("m.safetensors")));
}

TEST(ModelFile, KeepsItsCanonicalsUvsPerVertexOrPerCorner) {
  TempDir dir;
  Model m = smallModel();
  m.canonical.uv = Mat<float>::Random(m.canonical.vertices.rows(), 2).cwiseAbs();
  saveModel(dir.file("v.safetensors"), m);
  EXPECT_EQ(loadModel(dir.file("v.safetensors")).canonical.uv, m.canonical.uv);
  // seams: per-corner texcoords (one more UV than vertices), as an OBJ with vt gives them
  m.canonical.uv.resize(0, 2);
  m.canonical.texcoords = Mat<float>::Random(m.canonical.vertices.rows() + 1, 2).cwiseAbs();
  m.canonical.faceTexcoords = m.canonical.faces;
  m.canonical.faceTexcoords(0, 0) = int32_t(m.canonical.vertices.rows());
  saveModel(dir.file("c.safetensors"), m);
  const Model r = loadModel(dir.file("c.safetensors"));
  EXPECT_EQ(r.canonical.texcoords, m.canonical.texcoords);
  EXPECT_EQ(r.canonical.faceTexcoords, m.canonical.faceTexcoords);
  EXPECT_EQ(r.canonical.uv.rows(), 0);
  // an index past the texcoords, or one tensor without the other, is refused
  SafetensorsFile f = readSafetensors(dir.file("c.safetensors"));
  for (StTensor& t : f.tensors)
    if (t.name == "canonical.face_texcoords") {
      const int32_t big = 99;
      std::memcpy(t.bytes.data(), &big, 4);
    }
  writeSafetensors(dir.file("bad.safetensors"), f);
  expectThrowContaining<FormatError>([&] { loadModel(dir.file("bad.safetensors")); },
                                     "canonical.face_texcoords' holds texcoord index 99");
  f = readSafetensors(dir.file("c.safetensors"));
  f.tensors.erase(std::find_if(f.tensors.begin(), f.tensors.end(),
                               [](const StTensor& t) { return t.name == "canonical.texcoords"; }));
  writeSafetensors(dir.file("bad2.safetensors"), f);
  expectThrowContaining<FormatError>([&] { loadModel(dir.file("bad2.safetensors")); }, "must come together");
}

TEST(ModelFile, DisentangledModelKeepsItsExpressionMlpAndNames) {
  TempDir dir;
  ModelConfig c = test::tinyConfig();
  c.identityCodeSize = 3;
  c.expressionInputs = 2;
  Model m = smallModel();
  m.params = initializeParameters(std::make_shared<const ParameterLayout>(c), 4);
  m.expressionNames = {"jawOpen", "eyeBlink_L"};
  saveModel(dir.file("d.safetensors"), m);
  const Model r = loadModel(dir.file("d.safetensors"));
  EXPECT_TRUE(r.config().disentangled());
  EXPECT_EQ(r.params.values, m.params.values);
  EXPECT_EQ(r.expressionNames, m.expressionNames);
  // the names are required, one per input, distinct
  SafetensorsFile f = readSafetensors(dir.file("d.safetensors"));
  auto rejected = [&](const std::string& names, const std::string& needle) {
    SafetensorsFile g = f;
    if (names.empty())
      g.metadata.erase("expression_names");
    else
      g.metadata["expression_names"] = names;
    writeSafetensors(dir.file("bad.safetensors"), g);
    expectThrowContaining<FormatError>([&] { loadModel(dir.file("bad.safetensors")); }, needle);
  };
  rejected("", "needs __metadata__[\"expression_names\"]");
  rejected("[\"jawOpen\"]", "array of expression_inputs = 2 names");
  rejected("[\"a\", \"a\"]", "distinct");
  rejected("{", "not JSON");
  m.expressionNames.pop_back();
  EXPECT_THROW(saveModel(dir.file("e.safetensors"), m), ShapeError);
}

Model linearModel() {  // format 2: the tiny config (code 5) with a 3-mode basis
  ModelConfig c = test::tinyConfig();
  c.linearCodeSize = 3;
  Model m = smallModel();
  m.params = initializeParameters(std::make_shared<const ParameterLayout>(c), 4);
  m.linear = LinearBasis<float>{test::randomMat(4, 3, 7).cast<float>(), test::randomMat(12, 3, 8).cast<float>()};
  return m;
}

TEST(ModelFile, LinearModelIsFormatTwoAndRoundTrips) {
  TempDir dir;
  const Model m = linearModel();
  saveModel(dir.file("l.safetensors"), m);
  const SafetensorsFile f = readSafetensors(dir.file("l.safetensors"));
  EXPECT_NE(f.metadata.at("shape_transformer").find("\"format\":\"shape-transformer/2\""), std::string::npos);
  EXPECT_NE(f.metadata.at("shape_transformer").find("\"linear_code_size\":3"), std::string::npos);
  // the basis is stored mode-major [L, V, 3]: mode 1 at vertex 2, coordinate 0
  ASSERT_NE(f.find("linear.basis"), nullptr);
  EXPECT_EQ(f.find("linear.basis")->shape, (std::vector<int64_t>{3, 4, 3}));
  EXPECT_EQ(f.find("linear.basis")->as<float>()[size_t(1 * 12 + 2 * 3 + 0)], m.linear->modes(3 * 2 + 0, 1));
  const Model r = loadModel(dir.file("l.safetensors"));
  EXPECT_EQ(r.config().linearCodeSize, 3);
  ASSERT_TRUE(r.linear);
  EXPECT_EQ(r.linear->mean, m.linear->mean);
  EXPECT_EQ(r.linear->modes, m.linear->modes);
  saveModel(dir.file("l2.safetensors"), r);
  EXPECT_EQ(readWholeFile(dir.file("l2.safetensors")), readWholeFile(dir.file("l.safetensors")));
  // a format-1 model keeps its exact format-1 header
  saveModel(dir.file("p.safetensors"), smallModel());
  const std::string plain = readSafetensors(dir.file("p.safetensors")).metadata.at("shape_transformer");
  EXPECT_NE(plain.find("shape-transformer/1"), std::string::npos);
  EXPECT_EQ(plain.find("linear"), std::string::npos);
  // writing refuses a basis that does not fit the config
  Model wrong = linearModel();
  wrong.linear->modes.conservativeResize(12, 2);
  EXPECT_THROW(saveModel(dir.file("w.safetensors"), wrong), ShapeError);
  Model none = linearModel();
  none.linear.reset();
  EXPECT_THROW(saveModel(dir.file("w.safetensors"), none), ShapeError);
  Model extra = smallModel();
  extra.linear = linearModel().linear;
  EXPECT_THROW(saveModel(dir.file("w.safetensors"), extra), ShapeError);
}

TEST(ModelFile, RejectsABrokenLinearModel) {
  TempDir dir;
  saveModel(dir.file("l.safetensors"), linearModel());
  const SafetensorsFile good = readSafetensors(dir.file("l.safetensors"));
  saveModel(dir.file("p.safetensors"), smallModel());
  const SafetensorsFile plain = readSafetensors(dir.file("p.safetensors"));
  auto rejected = [&](SafetensorsFile f, const std::string& needle) {
    writeSafetensors(dir.file("bad.safetensors"), f);
    expectThrowContaining<FormatError>([&] { loadModel(dir.file("bad.safetensors")); }, needle);
  };
  auto edited = [](SafetensorsFile f, const std::string& from, const std::string& to) {
    std::string& meta = f.metadata["shape_transformer"];
    const auto at = meta.find(from);
    EXPECT_NE(at, std::string::npos) << meta;
    if (at != std::string::npos) meta.replace(at, from.size(), to);
    return f;
  };
  auto without = [](SafetensorsFile f, const std::string& name) {
    for (size_t i = 0; i < f.tensors.size(); ++i)
      if (f.tensors[i].name == name) f.tensors.erase(f.tensors.begin() + long(i));
    return f;
  };
  rejected(without(good, "linear.basis"), "missing tensor 'linear.basis'");
  rejected(without(good, "linear.mean"), "missing tensor 'linear.mean'");
  rejected(edited(good, ",\"linear_code_size\":3", ""), "config key 'linear_code_size' is missing");
  rejected(edited(good, "\"linear_code_size\":3", "\"linear_code_size\":2"), "'linear.basis' has shape [3, 4, 3]");
  rejected(edited(good, "\"linear_code_size\":3", "\"linear_code_size\":0"), "needs linear_code_size >= 1");
  rejected(edited(good, "\"linear_code_size\":3", "\"linear_code_size\":6"), "linear_code_size must be in 0..code_size");
  // format 1 knows no basis: neither the key nor the tensors
  rejected(edited(good, "shape-transformer/2", "shape-transformer/1"), "belongs to format 'shape-transformer/2'");
  SafetensorsFile tensors = plain;
  for (const StTensor& t : good.tensors)
    if (t.name.rfind("linear.", 0) == 0) tensors.tensors.push_back(t);
  rejected(tensors, "belongs to format 'shape-transformer/2' models");
  SafetensorsFile nan = good;
  for (StTensor& t : nan.tensors)
    if (t.name == "linear.basis") {
      const float x = std::nanf("");
      std::memcpy(t.bytes.data(), &x, 4);
    }
  rejected(nan, "tensor 'linear.basis' holds NaN or Inf");
}

/// Edits one tensor of a saved model and expects loadModel to name it.
class ModelValidation : public ::testing::Test {
 protected:
  TempDir dir;
  SafetensorsFile file;
  void SetUp() override {
    saveModel(dir.file("m.safetensors"), smallModel());
    file = readSafetensors(dir.file("m.safetensors"));
  }
  void expectRejected(const std::string& needle) {
    writeSafetensors(dir.file("bad.safetensors"), file);
    expectThrowContaining<FormatError>([&] { loadModel(dir.file("bad.safetensors")); }, needle);
  }
  StTensor& tensor(const std::string& name) {
    for (StTensor& t : file.tensors)
      if (t.name == name) return t;
    throw std::runtime_error("no tensor " + name);
  }
};

TEST_F(ModelValidation, MissingTensor) {
  file.tensors.erase(file.tensors.begin() + 3);
  expectRejected("missing tensor 'encoder.position.1.bias'");
}

TEST_F(ModelValidation, WrongShape) {
  StTensor& t = tensor("decoder.blocks.1.attn.qkv.weight");
  t.shape = {t.shape[1], t.shape[0]};
  expectRejected("tensor 'decoder.blocks.1.attn.qkv.weight' has shape [8, 24], expected [24, 8]");
}

TEST_F(ModelValidation, WrongDtype) {
  tensor("encoder.query").dtype = DType::I32;
  expectRejected("tensor 'encoder.query' has dtype I32, expected F32");
}

TEST_F(ModelValidation, NonFiniteWeight) {
  float nan = std::nanf("");
  std::memcpy(tensor("encoder.code.bias").bytes.data(), &nan, 4);
  expectRejected("tensor 'encoder.code.bias' holds NaN or Inf");
}

TEST_F(ModelValidation, UnknownFormat) {
  std::string& meta = file.metadata["shape_transformer"];
  meta.replace(meta.find("shape-transformer/1"), 19, "shape-transformer/9");
  expectRejected("unknown format");
}

TEST_F(ModelValidation, MissingConfigKey) {
  std::string& meta = file.metadata["shape_transformer"];
  const auto at = meta.find(",\"heads\":2");
  ASSERT_NE(at, std::string::npos) << meta;
  meta.erase(at, 10);
  expectRejected("config key 'heads' is missing");
}

TEST_F(ModelValidation, FaceIndexOutOfRange) {
  int32_t big = 4;
  std::memcpy(tensor("canonical.faces").bytes.data(), &big, 4);
  expectRejected("canonical.faces' holds vertex index 4");
}

TEST_F(ModelValidation, UnknownTensor) {
  float x = 1;
  file.add("encoder.extra", DType::F32, {1}, &x);
  expectRejected("unknown tensor 'encoder.extra'");
}

TEST_F(ModelValidation, NoMetadata) {
  file.metadata.clear();
  expectRejected("not a shape-transformer model");
}

}  // namespace
}  // namespace st::io
