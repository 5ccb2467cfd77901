#include "io/code_json.h"

#include <algorithm>
#include <cmath>
#include <nlohmann/json.hpp>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

namespace {

std::vector<float> codeArray(const nlohmann::json& a, const std::string& file, const std::string& name, int expected) {
  if (!a.is_array()) throw FormatError(file + ": code '" + name + "' is not an array");
  if (expected > 0 && a.size() != size_t(expected))
    throw FormatError(file + ": code '" + name + "' has " + std::to_string(a.size()) + " values, the model expects " +
                      std::to_string(expected));
  if (a.empty()) throw FormatError(file + ": code '" + name + "' is empty");
  std::vector<float> v;
  v.reserve(a.size());
  for (const auto& x : a) {
    if (!x.is_number()) throw FormatError(file + ": code '" + name + "' holds a non-number");
    const double d = x.get<double>();
    if (!std::isfinite(d) || std::abs(d) > 3.0e38)
      throw FormatError(file + ": code '" + name + "' holds a non-finite value");
    v.push_back(float(d));
  }
  return v;
}

}  // namespace

std::vector<NamedCode> readCodes(const std::string& path, int expectedSize) {
  const std::string text = readWholeFile(path);
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    throw FormatError(path + ": not valid JSON (" + e.what() + ")");
  }
  if (!j.is_object()) throw FormatError(path + ": not a JSON object");
  std::vector<NamedCode> out;
  if (j.contains("code")) out.push_back({"code", codeArray(j["code"], path, "code", expectedSize)});
  if (j.contains("codes")) {
    if (!j["codes"].is_object()) throw FormatError(path + ": 'codes' is not an object of name: [values]");
    for (auto it = j["codes"].begin(); it != j["codes"].end(); ++it)
      out.push_back({it.key(), codeArray(it.value(), path, it.key(), expectedSize)});
  }
  if (out.empty()) throw FormatError(path + ": no 'code' or 'codes' entry");
  return out;
}

std::vector<float> readCode(const std::string& path, int expectedSize) {
  std::vector<NamedCode> c = readCodes(path, expectedSize);
  if (c.size() != 1) throw FormatError(path + ": holds " + std::to_string(c.size()) + " codes, expected one");
  return c[0].values;
}

namespace {
std::string numbers(const std::vector<float>& v) {
  std::string s = "[";
  char buf[32];
  for (size_t i = 0; i < v.size(); ++i) {
    std::snprintf(buf, sizeof buf, "%.9g", double(v[i]));
    s += (i ? ", " : "") + std::string(buf);
  }
  return s + "]";
}
}  // namespace

void writeCode(const std::string& path, const std::vector<float>& code, int identitySize) {
  std::string s = "{\"code\": " + numbers(code);
  if (identitySize > 0 && size_t(identitySize) < code.size()) {
    s += ",\n \"identity\": " + numbers(std::vector<float>(code.begin(), code.begin() + identitySize));
    s += ",\n \"expression\": " + numbers(std::vector<float>(code.begin() + identitySize, code.end()));
  }
  AtomicFile f(path);
  f.write(s + "}\n");
  f.commit();
}

std::vector<float> readBlendweights(const std::string& path, const std::vector<std::string>& names) {
  return blendweightsFromJson(readWholeFile(path), names, path);
}

std::vector<float> blendweightsFromJson(const std::string& text, const std::vector<std::string>& names,
                                        const std::string& path) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    throw FormatError(path + ": not valid JSON (" + e.what() + ")");
  }
  if (j.is_object() && j.contains("blendweights")) j = j["blendweights"];
  if (!j.is_object()) throw FormatError(path + ": blend weights must be a JSON object of name: weight");
  std::vector<float> out(names.size(), 0.0f);
  for (auto it = j.begin(); it != j.end(); ++it) {
    const auto at = std::find(names.begin(), names.end(), it.key());
    if (at == names.end()) throw FormatError(path + ": blend weight '" + it.key() + "' is not one of the model's");
    if (!it.value().is_number() || !std::isfinite(it.value().get<double>()))
      throw FormatError(path + ": blend weight '" + it.key() + "' is not a finite number");
    out[size_t(at - names.begin())] = float(it.value().get<double>());
  }
  return out;
}

void writeCodes(const std::string& path, const std::vector<NamedCode>& codes) {
  std::string s = "{\"codes\": {";
  for (size_t i = 0; i < codes.size(); ++i)
    s += (i ? ",\n  " : "\n  ") + nlohmann::json(codes[i].name).dump() + ": " + numbers(codes[i].values);
  s += "\n}}\n";
  AtomicFile f(path);
  f.write(s);
  f.commit();
}

}  // namespace st::io
