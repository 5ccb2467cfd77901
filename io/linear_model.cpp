#include "io/linear_model.h"

#include <cmath>
#include <cstring>
#include <nlohmann/json.hpp>

#include "io/safetensors.h"
#include "model/errors.h"

namespace st::io {

float halfToFloat(uint16_t h) {
  const uint32_t sign = uint32_t(h & 0x8000) << 16, exp = (h >> 10) & 0x1f, man = h & 0x3ff;
  uint32_t bits;
  if (exp == 0) {
    if (man == 0) {
      bits = sign;
    } else {  // subnormal: normalise
      int e = -1;
      uint32_t m = man;
      do {
        ++e;
        m <<= 1;
      } while (!(m & 0x400));
      bits = sign | uint32_t(127 - 15 - e) << 23 | (m & 0x3ff) << 13;
    }
  } else if (exp == 31) {
    bits = sign | 0x7f800000 | man << 13;
  } else {
    bits = sign | (exp + 127 - 15) << 23 | man << 13;
  }
  float f;
  std::memcpy(&f, &bits, 4);
  return f;
}

namespace {


const StTensor& need(const SafetensorsFile& f, const std::string& file, const char* name) {
  const StTensor* t = f.find(name);
  if (!t) formatError(file, std::string("missing tensor '") + name + "'");
  return *t;
}

Mat<float> modes(const StTensor& t, const std::string& file, int64_t V) {
  if (t.shape.size() != 3 || t.shape[1] != V || t.shape[2] != 3)
    formatError(file, "tensor '" + t.name + "' must have shape [K, " + std::to_string(V) + ", 3]");
  Mat<float> m(t.shape[0], 3 * V);
  if (t.dtype == DType::F32) {
    const std::vector<float> v = t.as<float>();
    std::copy(v.begin(), v.end(), m.data());
  } else if (t.dtype == DType::F16) {
    const std::vector<uint16_t> v = t.as<uint16_t>();
    for (size_t i = 0; i < v.size(); ++i) m.data()[i] = halfToFloat(v[i]);
  } else {
    formatError(file, "tensor '" + t.name + "' must be F16 or F32");
  }
  if (!m.allFinite()) formatError(file, "tensor '" + t.name + "' holds NaN or Inf");
  return m;
}

std::vector<std::string> names(const SafetensorsFile& f, const std::string& file, const char* key, Index count) {
  std::vector<std::string> out;
  auto it = f.metadata.find(key);
  if (it != f.metadata.end()) {
    try {
      out = nlohmann::json::parse(it->second).get<std::vector<std::string>>();
    } catch (const nlohmann::json::exception&) {
      formatError(file, std::string("metadata '") + key + "' is not a JSON array of strings");
    }
  }
  if (out.empty())
    for (Index i = 0; i < count; ++i) out.push_back(std::string(key).substr(0, 4) + std::to_string(i));
  if (Index(out.size()) != count) formatError(file, std::string("metadata '") + key + "' does not match the mode count");
  return out;
}

}  // namespace

LinearShapeModel readLinearShapeModel(const std::string& path) {
  const SafetensorsFile f = readSafetensors(path);
  LinearShapeModel m;
  const StTensor& n = need(f, path, "neutral");
  if (n.dtype != DType::F32 || n.shape.size() != 2 || n.shape[1] != 3 || n.shape[0] < 1)
    formatError(path, "tensor 'neutral' must be F32 [V, 3]");
  const int64_t V = n.shape[0];
  const std::vector<float> nv = n.as<float>();
  m.neutral = Eigen::Map<const Mat<float>>(nv.data(), V, 3);
  if (!m.neutral.allFinite()) formatError(path, "tensor 'neutral' holds NaN or Inf");
  const StTensor& fc = need(f, path, "faces");
  if (fc.dtype != DType::I32 || fc.shape.size() != 2 || fc.shape[1] != 3)
    formatError(path, "tensor 'faces' must be I32 [F, 3]");
  const std::vector<int32_t> fv = fc.as<int32_t>();
  for (int32_t i : fv)
    if (i < 0 || i >= V) formatError(path, "tensor 'faces' holds vertex index " + std::to_string(i) + " out of range");
  m.faces = Eigen::Map<const Faces>(fv.data(), fc.shape[0], 3);
  m.identity = modes(need(f, path, "identity"), path, V);
  m.expression = modes(need(f, path, "expression"), path, V);
  m.identityNames = names(f, path, "identity_names", m.identity.rows());
  m.expressionNames = names(f, path, "expression_names", m.expression.rows());
  if (auto u = f.metadata.find("units"); u != f.metadata.end()) m.units = u->second;
  return m;
}

Mat<float> LinearShapeModel::evaluate(const std::vector<double>& a, const std::vector<double>& b) const {
  if (Index(a.size()) > identity.rows() || Index(b.size()) > expression.rows())
    throw ShapeError("linear model: more coefficients than modes");
  Eigen::Matrix<double, 1, Eigen::Dynamic> x =
      Eigen::Map<const Eigen::Matrix<float, 1, Eigen::Dynamic>>(neutral.data(), neutral.size()).cast<double>();
  for (size_t k = 0; k < a.size(); ++k)
    if (a[k] != 0) x += a[k] * identity.row(Index(k)).cast<double>();
  for (size_t j = 0; j < b.size(); ++j)
    if (b[j] != 0) x += b[j] * expression.row(Index(j)).cast<double>();
  Mat<float> out(neutral.rows(), 3);
  Eigen::Map<Eigen::Matrix<float, 1, Eigen::Dynamic>>(out.data(), out.size()) = x.cast<float>();
  return out;
}

}  // namespace st::io
