#include "io/manifest.h"

#include <sys/stat.h>

#include <cmath>
#include <filesystem>
#include <map>
#include <nlohmann/json.hpp>
#include <set>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

int Manifest::topologyIndex(const std::string& name) const {
  for (size_t i = 0; i < topologies.size(); ++i)
    if (topologies[i].name == name) return int(i);
  return -1;
}

namespace {

namespace fs = std::filesystem;

std::string resolve(const std::string& base, const std::string& p) {
  if (p.empty() || p[0] == '/') return p;
  return (fs::path(base) / p).lexically_normal().string();
}

double finiteNumber(const nlohmann::json& v, const std::string& where) {
  if (!v.is_number()) throw FormatError(where + " must be a number");
  const double d = v.get<double>();
  if (!std::isfinite(d)) throw FormatError(where + " is not finite");
  return d;
}

std::string stringField(const nlohmann::json& v, const std::string& where) {
  if (!v.is_string()) throw FormatError(where + " must be a string");
  return v.get<std::string>();
}

bool isFile(const std::string& p) {
  struct stat st;
  return ::stat(p.c_str(), &st) == 0 && S_ISREG(st.st_mode);
}

}  // namespace

Manifest parseManifest(const std::string& text, const std::string& path, bool checkFiles) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    throw FormatError(path + ": not valid JSON (" + e.what() + ")");
  }
  if (!j.is_object()) throw FormatError(path + ": the manifest is not a JSON object");
  const std::string base = fs::path(path).parent_path().string();
  Manifest m;
  m.file = path;
  static const std::set<std::string> topKeys = {"units", "topologies", "scans", "generator"};
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!topKeys.count(it.key())) throw FormatError(path + ": unknown key '" + it.key() + "'");
  if (j.contains("units")) {
    m.units = stringField(j["units"], path + ": 'units'");
    if (m.units.empty()) throw FormatError(path + ": 'units' is empty");
  }
  if (j.contains("generator") && !j["generator"].is_object())
    throw FormatError(path + ": 'generator' must be an object");
  if (j.contains("topologies")) {
    const auto& t = j["topologies"];
    if (!t.is_object()) throw FormatError(path + ": 'topologies' must be an object of name: {\"canonical\": path}");
    for (auto it = t.begin(); it != t.end(); ++it) {
      const std::string where = path + ": topologies." + it.key();
      if (it.key().empty()) throw FormatError(path + ": a topology has an empty name");
      if (!it.value().is_object()) throw FormatError(where + " must be an object");
      ManifestTopology top;
      top.name = it.key();
      for (auto f = it.value().begin(); f != it.value().end(); ++f) {
        if (f.key() != "canonical") throw FormatError(where + ": unknown key '" + f.key() + "'");
        top.canonical = resolve(base, stringField(f.value(), where + ".canonical"));
        if (checkFiles && !isFile(top.canonical))
          throw FormatError(where + ".canonical: " + top.canonical + ": no such file");
      }
      m.topologies.push_back(top);
    }
  }
  if (!j.contains("scans")) throw FormatError(path + ": no 'scans' array");
  const auto& scans = j["scans"];
  if (!scans.is_array() || scans.empty()) throw FormatError(path + ": 'scans' must be a non-empty array");
  static const std::set<std::string> scanKeys = {"path",  "subject",      "expression",           "topology",
                                                 "split", "blendweights", "identity_coefficients"};
  std::map<std::string, size_t> seen;
  for (size_t i = 0; i < scans.size(); ++i) {
    const auto& s = scans[i];
    const std::string where = path + ": scans[" + std::to_string(i) + "]";
    if (!s.is_object()) throw FormatError(where + " is not an object");
    for (auto it = s.begin(); it != s.end(); ++it)
      if (!scanKeys.count(it.key())) throw FormatError(where + ": unknown key '" + it.key() + "'");
    ManifestScan sc;
    if (!s.contains("path")) throw FormatError(where + ": no 'path'");
    sc.path = stringField(s["path"], where + ".path");
    if (sc.path.empty()) throw FormatError(where + ".path is empty");
    sc.resolved = resolve(base, sc.path);
    if (s.contains("subject")) sc.subject = stringField(s["subject"], where + ".subject");
    if (s.contains("expression")) sc.expression = stringField(s["expression"], where + ".expression");
    if (s.contains("split")) {
      sc.split = stringField(s["split"], where + ".split");
      if (sc.split != "train" && sc.split != "val" && sc.split != "test")
        throw FormatError(where + ".split: '" + sc.split + "' (expected train, val or test)");
    }
    if (s.contains("topology")) {
      sc.topology = stringField(s["topology"], where + ".topology");
      if (!m.topologies.empty() && m.topologyIndex(sc.topology) < 0)
        throw FormatError(where + ".topology: '" + sc.topology + "' is not in 'topologies'");
    }
    if (s.contains("blendweights")) {
      const auto& b = s["blendweights"];
      if (!b.is_object()) throw FormatError(where + ".blendweights must be an object of name: weight");
      for (auto it = b.begin(); it != b.end(); ++it)
        sc.blendweights.emplace_back(it.key(), finiteNumber(it.value(), where + ".blendweights." + it.key()));
    }
    if (s.contains("identity_coefficients")) {
      const auto& a = s["identity_coefficients"];
      if (!a.is_array()) throw FormatError(where + ".identity_coefficients must be an array");
      for (size_t k = 0; k < a.size(); ++k)
        sc.identityCoefficients.push_back(
            finiteNumber(a[k], where + ".identity_coefficients[" + std::to_string(k) + "]"));
    }
    const std::string key = fs::weakly_canonical(fs::path(sc.resolved)).string();
    if (auto d = seen.find(key); d != seen.end())
      throw FormatError(where + ": " + sc.path + " is already listed as scans[" + std::to_string(d->second) + "]");
    seen[key] = i;
    if (checkFiles && !isFile(sc.resolved)) throw FormatError(where + ": " + sc.resolved + ": no such file");
    m.scans.push_back(std::move(sc));
  }
  return m;
}

Manifest readManifest(const std::string& path, bool checkFiles) {
  return parseManifest(readWholeFile(path), path, checkFiles);
}

}  // namespace st::io
