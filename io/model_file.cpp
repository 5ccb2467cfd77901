#include "io/model_file.h"

#include <cmath>
#include <new>
#include <nlohmann/json.hpp>
#include <set>

#include "io/atomic_file.h"
#include "io/safetensors.h"
#include "model/errors.h"

namespace st::io {

namespace {


std::string shapeString(const std::vector<int64_t>& s) {
  std::string out = "[";
  for (size_t i = 0; i < s.size(); ++i) out += (i ? ", " : "") + std::to_string(s[i]);
  return out + "]";
}

const StTensor& require(const SafetensorsFile& f, const std::string& file, const std::string& name, DType dtype,
                        const std::vector<int64_t>& shape) {
  const StTensor* t = f.find(name);
  if (!t) formatError(file, "missing tensor '" + name + "'");
  if (t->dtype != dtype)
    formatError(file, "tensor '" + name + "' has dtype " + dtypeName(t->dtype) + ", expected " + dtypeName(dtype));
  bool ok = t->shape.size() == shape.size();
  for (size_t i = 0; ok && i < shape.size(); ++i) ok = shape[i] < 0 || t->shape[i] == shape[i];
  if (!ok) {
    std::string want = "[";
    for (size_t i = 0; i < shape.size(); ++i) want += (i ? ", " : "") + (shape[i] < 0 ? "N" : std::to_string(shape[i]));
    formatError(file, "tensor '" + name + "' has shape " + shapeString(t->shape) + ", expected " + want + "]");
  }
  return *t;
}

/// An F32 tensor of rows x cols floats (its shape checked by require) as a matrix over its
/// bytes, without a copy (they are float objects: the byte buffer's storage holds them,
/// written in the host's little-endian order), FormatError unless every value is finite.
Eigen::Map<const Mat<float>> finiteView(const StTensor& t, Index rows, Index cols, const std::string& file) {
  if (t.bytes.size() != size_t(rows * cols) * sizeof(float))
    formatError(file, "tensor '" + t.name + "' does not hold " + std::to_string(rows * cols) + " floats");
  const Eigen::Map<const Mat<float>> m(std::launder(reinterpret_cast<const float*>(t.bytes.data())), rows, cols);
  if (!m.allFinite()) formatError(file, "tensor '" + t.name + "' holds NaN or Inf");
  return m;
}

std::vector<float> finiteFloats(const StTensor& t, const std::string& file) {
  std::vector<float> v = t.as<float>();
  for (float x : v)
    if (!std::isfinite(x)) formatError(file, "tensor '" + t.name + "' holds NaN or Inf");
  return v;
}

const std::set<std::string> kConfigKeys = {"format",
                                           "width",
                                           "heads",
                                           "encoder_blocks",
                                           "decoder_blocks",
                                           "mlp_ratio",
                                           "code_size",
                                           "layer_norm_eps",
                                           "position_center",
                                           "position_scale",
                                           "offset_scale",
                                           "units",
                                           "identity_code_size",
                                           "expression_inputs",
                                           "linear_code_size"};

}  // namespace

std::string configToJson(const ModelConfig& c) {
  nlohmann::ordered_json j;
  j["format"] = c.linearCodeSize > 0 ? kModelFormatLinear : kModelFormat;
  j["width"] = c.width;
  j["heads"] = c.heads;
  j["encoder_blocks"] = c.encoderBlocks;
  j["decoder_blocks"] = c.decoderBlocks;
  j["mlp_ratio"] = c.mlpRatio;
  j["code_size"] = c.codeSize;
  j["layer_norm_eps"] = c.layerNormEps;
  j["position_center"] = c.positionCenter;
  j["position_scale"] = c.positionScale;
  j["offset_scale"] = c.offsetScale;
  j["units"] = c.units;
  j["identity_code_size"] = c.identityCodeSize;
  j["expression_inputs"] = c.expressionInputs;
  if (c.linearCodeSize > 0) j["linear_code_size"] = c.linearCodeSize;
  return j.dump();
}

ModelConfig configFromJson(const std::string& text, const std::string& where, bool requireAll,
                           const ModelConfig& defaults, bool validate) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    throw FormatError(where + ": config is not valid JSON (" + e.what() + ")");
  }
  if (!j.is_object()) throw FormatError(where + ": config is not a JSON object");
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!kConfigKeys.count(it.key())) throw FormatError(where + ": unknown config key '" + it.key() + "'");
  // format 1 has no linear basis (its files never hold the key); format 2 requires it
  bool linearFormat = false;
  if (j.contains("format")) {
    const bool known = j["format"].is_string() && (j["format"].get<std::string>() == kModelFormat ||
                                                   j["format"].get<std::string>() == kModelFormatLinear);
    if (!known)
      throw FormatError(where + ": unknown format " + j["format"].dump() + " (this build reads '" + kModelFormat +
                        "' and '" + kModelFormatLinear + "')");
    linearFormat = j["format"].get<std::string>() == kModelFormatLinear;
    if (!linearFormat && j.contains("linear_code_size"))
      throw FormatError(where + ": config key 'linear_code_size' belongs to format '" + kModelFormatLinear + "'");
  }
  if (requireAll)
    for (const std::string& k : kConfigKeys)
      if (!j.contains(k) && (k != "linear_code_size" || linearFormat))
        throw FormatError(where + ": config key '" + k + "' is missing");
  ModelConfig c = defaults;
  auto getInt = [&](const char* key, int& dst) {
    if (!j.contains(key)) return;
    if (!j[key].is_number_integer()) throw FormatError(where + ": config key '" + key + "' must be an integer");
    const int64_t v = j[key].get<int64_t>();
    if (v < 0 || v > (int64_t(1) << 30)) throw FormatError(where + ": config key '" + key + "' is out of range");
    dst = int(v);
  };
  auto getNum = [&](const char* key, double& dst) {
    if (!j.contains(key)) return;
    if (!j[key].is_number()) throw FormatError(where + ": config key '" + key + "' must be a number");
    dst = j[key].get<double>();
  };
  getInt("width", c.width);
  getInt("heads", c.heads);
  getInt("encoder_blocks", c.encoderBlocks);
  getInt("decoder_blocks", c.decoderBlocks);
  getInt("mlp_ratio", c.mlpRatio);
  getInt("code_size", c.codeSize);
  getInt("identity_code_size", c.identityCodeSize);
  getInt("expression_inputs", c.expressionInputs);
  getInt("linear_code_size", c.linearCodeSize);
  getNum("layer_norm_eps", c.layerNormEps);
  getNum("position_scale", c.positionScale);
  getNum("offset_scale", c.offsetScale);
  if (j.contains("position_center")) {
    const auto& pc = j["position_center"];
    if (!pc.is_array() || pc.size() != 3)
      throw FormatError(where + ": config key 'position_center' must be an array of 3 numbers");
    for (size_t i = 0; i < 3; ++i) {
      if (!pc[i].is_number()) throw FormatError(where + ": config key 'position_center' must hold numbers");
      c.positionCenter[i] = pc[i].get<double>();
    }
  }
  if (j.contains("units")) {
    if (!j["units"].is_string()) throw FormatError(where + ": config key 'units' must be a string");
    c.units = j["units"].get<std::string>();
  }
  if (validate) {
    try {
      c.validate();
    } catch (const ValueError& e) {
      throw FormatError(where + ": " + e.what());
    }
  }
  if (c.encoderBlocks < 1 || c.decoderBlocks < 1)
    throw FormatError(where + ": encoder_blocks and decoder_blocks must be at least 1");
  if (linearFormat && c.linearCodeSize < 1)
    throw FormatError(where + ": format '" + std::string(kModelFormatLinear) + "' needs linear_code_size >= 1");
  return c;
}

Model loadModel(const std::string& path) { return modelFromSafetensors(readSafetensors(path), path); }

Model modelFromBytes(const std::string& bytes, const std::string& path) {
  return modelFromSafetensors(parseSafetensors(bytes, path), path);
}

Model modelFromSafetensors(const SafetensorsFile& f, const std::string& path) {
  auto meta = f.metadata.find("shape_transformer");
  if (meta == f.metadata.end()) formatError(path, "no __metadata__[\"shape_transformer\"]: not a shape-transformer model");
  const ModelConfig config = configFromJson(meta->second, path, true);
  auto layout = std::make_shared<const ParameterLayout>(config);
  Model m;
  m.params = Parameters<float>(layout);
  std::set<std::string> known;
  for (const TensorSlot& t : layout->tensors()) {
    std::vector<int64_t> shape(t.shape.begin(), t.shape.end());
    const StTensor& st = require(f, path, t.name, DType::F32, shape);
    const std::vector<float> v = finiteFloats(st, path);
    std::copy(v.begin(), v.end(), m.params.values.begin() + t.offset);
    known.insert(t.name);
  }
  // canonical surface
  const StTensor& cv = require(f, path, "canonical.vertices", DType::F32, {-1, 3});
  const StTensor& cf = require(f, path, "canonical.faces", DType::I32, {-1, 3});
  known.insert({"canonical.vertices", "canonical.faces"});
  const int64_t V = cv.shape[0], F = cf.shape[0];
  if (V < 1) formatError(path, "tensor 'canonical.vertices' is empty");
  const std::vector<float> vv = finiteFloats(cv, path);
  m.canonical.vertices = Eigen::Map<const Mat<float>>(vv.data(), V, 3);
  const std::vector<int32_t> ff = cf.as<int32_t>();
  for (int32_t i : ff)
    if (i < 0 || i >= V)
      formatError(path, "tensor 'canonical.faces' holds vertex index " + std::to_string(i) + " outside [0, " +
                     std::to_string(V) + ")");
  m.canonical.faces = Eigen::Map<const Faces>(ff.data(), F, 3);
  if (f.find("canonical.uv")) {
    const StTensor& uv = require(f, path, "canonical.uv", DType::F32, {V, 2});
    const std::vector<float> u = finiteFloats(uv, path);
    m.canonical.uv = Eigen::Map<const Mat<float>>(u.data(), V, 2);
    known.insert("canonical.uv");
  }
  const bool hasTc = f.find("canonical.texcoords"), hasFtc = f.find("canonical.face_texcoords");
  if (hasTc != hasFtc) formatError(path, "canonical.texcoords and canonical.face_texcoords must come together");
  if (hasTc) {  // per-corner UVs (seams): texcoords indexed per face corner
    const StTensor& tc = require(f, path, "canonical.texcoords", DType::F32, {-1, 2});
    const StTensor& ftc = require(f, path, "canonical.face_texcoords", DType::I32, {F, 3});
    known.insert({"canonical.texcoords", "canonical.face_texcoords"});
    const int64_t T = tc.shape[0];
    const std::vector<float> t = finiteFloats(tc, path);
    const std::vector<int32_t> idx = ftc.as<int32_t>();
    for (int32_t i : idx)
      if (i < 0 || i >= T)
        formatError(path, "tensor 'canonical.face_texcoords' holds texcoord index " + std::to_string(i) + " outside [0, " +
                       std::to_string(T) + ")");
    m.canonical.texcoords = Eigen::Map<const Mat<float>>(t.data(), T, 2);
    m.canonical.faceTexcoords = Eigen::Map<const Faces>(idx.data(), F, 3);
  }
  const bool hasFace = f.find("encoder.samples.face"), hasBary = f.find("encoder.samples.barycentric");
  if (hasFace != hasBary) formatError(path, "encoder.samples.face and encoder.samples.barycentric must come together");
  if (hasFace) {
    const StTensor& sf = require(f, path, "encoder.samples.face", DType::I32, {-1});
    const int64_t S = sf.shape[0];
    const StTensor& sb = require(f, path, "encoder.samples.barycentric", DType::F32, {S, 3});
    known.insert({"encoder.samples.face", "encoder.samples.barycentric"});
    if (S < 1) formatError(path, "tensor 'encoder.samples.face' is empty");
    EncoderSamples s;
    s.face = sf.as<int32_t>();
    for (int32_t i : s.face)
      if (i < 0 || i >= F)
        formatError(path, "tensor 'encoder.samples.face' holds face index " + std::to_string(i) + " outside [0, " +
                       std::to_string(F) + ")");
    const std::vector<float> b = finiteFloats(sb, path);
    s.barycentric = Eigen::Map<const Mat<float>>(b.data(), S, 3);
    for (int64_t i = 0; i < S; ++i) {
      const auto r = s.barycentric.row(i);
      if (r.minCoeff() < -1e-4f || std::abs(r.sum() - 1.0f) > 1e-4f)
        formatError(path, "tensor 'encoder.samples.barycentric' row " + std::to_string(i) + " is not a barycentric weight");
    }
    m.samples = std::move(s);
  }
  const bool hasMean = f.find("statistics.code_mean"), hasCov = f.find("statistics.code_covariance");
  if (hasMean != hasCov) formatError(path, "statistics.code_mean and statistics.code_covariance must come together");
  if (hasMean) {
    const int64_t C = config.codeSize;
    const std::vector<float> mu = finiteFloats(require(f, path, "statistics.code_mean", DType::F32, {C}), path);
    const std::vector<float> cov =
        finiteFloats(require(f, path, "statistics.code_covariance", DType::F32, {C, C}), path);
    CodeDistribution d;
    d.mean = Eigen::Map<const RowVec<float>>(mu.data(), C).cast<double>();
    d.covariance = Eigen::Map<const Mat<float>>(cov.data(), C, C).cast<double>();
    for (int64_t i = 0; i < C; ++i)
      if (d.covariance(i, i) < 0) formatError(path, "tensor 'statistics.code_covariance' has a negative diagonal entry");
    if (!d.covariance.isApprox(d.covariance.transpose(), 1e-4))
      formatError(path, "tensor 'statistics.code_covariance' is not symmetric");
    known.insert({"statistics.code_mean", "statistics.code_covariance"});
    m.codeDistribution = std::move(d);
  }
  if (config.disentangled()) {
    const auto names = f.metadata.find("expression_names");
    if (names == f.metadata.end())
      formatError(path, "a disentangled model needs __metadata__[\"expression_names\"] (its blend-weight names)");
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(names->second);
    } catch (const nlohmann::json::exception&) {
      formatError(path, "__metadata__[\"expression_names\"] is not JSON");
    }
    if (!j.is_array() || j.size() != size_t(config.expressionInputs))
      formatError(path, "__metadata__[\"expression_names\"] must be an array of expression_inputs = " +
                     std::to_string(config.expressionInputs) + " names");
    std::set<std::string> seen;
    for (const auto& n : j) {
      if (!n.is_string() || n.get<std::string>().empty() || !seen.insert(n.get<std::string>()).second)
        formatError(path, "__metadata__[\"expression_names\"] must hold distinct, non-empty strings");
      m.expressionNames.push_back(n.get<std::string>());
    }
  }
  if (f.find("statistics.expression_support")) {
    if (!config.disentangled())
      formatError(path, "tensor 'statistics.expression_support' belongs to disentangled models; this one is not");
    m.expressionSupport = finiteFloats(require(f, path, "statistics.expression_support", DType::F32, {V}), path);
    for (float x : m.expressionSupport)
      if (x < 0) formatError(path, "tensor 'statistics.expression_support' holds a negative extent");
    known.insert("statistics.expression_support");
  }
  const bool hasLinearMean = f.find("linear.mean"), hasLinearBasis = f.find("linear.basis");
  if (config.linearCodeSize > 0) {
    const int64_t L = config.linearCodeSize;
    const std::vector<float> mean = finiteFloats(require(f, path, "linear.mean", DType::F32, {V, 3}), path);
    // the basis (hundreds of MB on a dense scan) read in place: no copy of it but its transpose
    const Eigen::Map<const Mat<float>> basis = finiteView(require(f, path, "linear.basis", DType::F32, {L, V, 3}),
                                                          L, 3 * V, path);
    known.insert({"linear.mean", "linear.basis"});
    m.linear = LinearBasis<float>::fromModeMajor(Eigen::Map<const Mat<float>>(mean.data(), V, 3), basis);
  } else if (hasLinearMean || hasLinearBasis) {
    formatError(path, "tensor '" + std::string(hasLinearMean ? "linear.mean" : "linear.basis") + "' belongs to format '" +
                   kModelFormatLinear + "' models (linear_code_size > 0); this one has none");
  }
  if (const auto recipe = f.metadata.find("training_recipe"); recipe != f.metadata.end()) m.recipe = recipe->second;
  const bool checkpoint = f.metadata.count("training") > 0;
  for (const StTensor& t : f.tensors)
    if (!known.count(t.name) && !(checkpoint && t.name.rfind("training.", 0) == 0))
      formatError(path, "unknown tensor '" + t.name + "'");
  return m;
}

void saveModel(const std::string& path, const Model& m) { writeSafetensors(path, modelToSafetensors(m)); }

SafetensorsFile modelToSafetensors(const Model& m) {
  SafetensorsFile f;
  f.metadata["shape_transformer"] = configToJson(m.config());
  f.metadata["format"] = "pt";  // lets the reference `safetensors` loaders open it as PyTorch tensors
  if (!m.recipe.empty()) f.metadata["training_recipe"] = m.recipe;
  if (m.config().disentangled()) {
    if (m.expressionNames.size() != size_t(m.config().expressionInputs))
      throw ShapeError("model: " + std::to_string(m.expressionNames.size()) + " expression names for " +
                       std::to_string(m.config().expressionInputs) + " expression inputs");
    f.metadata["expression_names"] = nlohmann::json(m.expressionNames).dump();
  }
  const ParameterLayout& L = *m.params.layout;
  for (const TensorSlot& t : L.tensors())
    f.add(t.name, DType::F32, std::vector<int64_t>(t.shape.begin(), t.shape.end()), m.params.data() + t.offset);
  const Index V = m.canonical.vertices.rows();
  f.add("canonical.vertices", DType::F32, {V, 3}, m.canonical.vertices.data());
  f.add("canonical.faces", DType::I32, {m.canonical.faces.rows(), 3}, m.canonical.faces.data());
  if (m.canonical.uv.size()) f.add("canonical.uv", DType::F32, {V, 2}, m.canonical.uv.data());
  if (m.canonical.texcoords.rows() > 0 && m.canonical.faceTexcoords.rows() == m.canonical.faces.rows()) {
    f.add("canonical.texcoords", DType::F32, {m.canonical.texcoords.rows(), 2}, m.canonical.texcoords.data());
    f.add("canonical.face_texcoords", DType::I32, {m.canonical.faces.rows(), 3}, m.canonical.faceTexcoords.data());
  }
  if (m.samples) {
    f.add("encoder.samples.face", DType::I32, {int64_t(m.samples->face.size())}, m.samples->face.data());
    f.add("encoder.samples.barycentric", DType::F32, {m.samples->barycentric.rows(), 3}, m.samples->barycentric.data());
  }
  if (m.codeDistribution) {
    const int64_t C = m.config().codeSize;
    const RowVec<float> mu = m.codeDistribution->mean.cast<float>();
    const Mat<float> cov = m.codeDistribution->covariance.cast<float>();
    if (mu.size() != C || cov.rows() != C || cov.cols() != C)
      throw ShapeError("model: the code distribution does not match the code size " + std::to_string(C));
    f.add("statistics.code_mean", DType::F32, {C}, mu.data());
    f.add("statistics.code_covariance", DType::F32, {C, C}, cov.data());
  }
  if (!m.expressionSupport.empty()) {
    if (!m.config().disentangled()) throw ShapeError("model: an expression support needs a disentangled model");
    if (Index(m.expressionSupport.size()) != V)
      throw ShapeError("model: " + std::to_string(m.expressionSupport.size()) + " expression support values for " +
                       std::to_string(V) + " canonical vertices");
    f.add("statistics.expression_support", DType::F32, {V}, m.expressionSupport.data());
  }
  const int64_t modes = m.config().linearCodeSize;
  if (modes > 0) {
    if (!m.linear) throw ShapeError("model: linear_code_size " + std::to_string(modes) + " but no linear basis");
    m.linear->validate();
    if (m.linear->vertices() != V || m.linear->size() != modes)
      throw ShapeError("model: the linear basis (" + std::to_string(m.linear->vertices()) + " vertices, " +
                       std::to_string(m.linear->size()) + " modes) does not match the canonical surface (" +
                       std::to_string(V) + ") and linear_code_size (" + std::to_string(modes) + ")");
    f.add("linear.mean", DType::F32, {V, 3}, m.linear->mean.data());
    // transposed straight into the tensor's bytes (hundreds of MB on a dense scan: no copy)
    StTensor& basis = f.add("linear.basis", DType::F32, {modes, V, 3}, nullptr);
    m.linear->modeMajorInto(std::launder(reinterpret_cast<float*>(basis.bytes.data())));
  } else if (m.linear) {
    throw ShapeError("model: a linear basis needs linear_code_size > 0 in the config");
  }
  return f;
}

}  // namespace st::io
