#include "io/dataset_store.h"

#include <algorithm>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "io/ply.h"
#include "model/errors.h"

namespace st::io {

uint64_t fnv1a64(const void* data, size_t bytes, uint64_t h) {
  const unsigned char* p = static_cast<const unsigned char*>(data);
  for (size_t i = 0; i < bytes; ++i) {
    h ^= p[i];
    h *= 0x100000001b3ull;
  }
  return h;
}

namespace {

namespace fs = std::filesystem;

std::string hex64(uint64_t v) {
  char b[17];
  std::snprintf(b, sizeof b, "%016llx", static_cast<unsigned long long>(v));
  return b;
}

}  // namespace

std::string storeCanonicalFile(const std::string& dir, size_t t) {
  return (fs::path(dir) / ("canonical." + std::to_string(t) + ".ply")).string();
}
std::string storePermutationFile(const std::string& dir, size_t t) {
  return (fs::path(dir) / ("permutation." + std::to_string(t) + ".i32")).string();
}

void writeStoreHeader(const std::string& dir, const std::string& units, uint64_t seed, const StoreNormalisation& n,
                      const std::vector<StoreTopology>& topologies, const std::vector<StoreScan>& scans,
                      uint64_t offsetsBytes) {
  nlohmann::ordered_json j;
  j["format"] = kStoreFormat;
  j["units"] = units;
  j["seed"] = seed;
  j["normalisation"] = {{"position_center", {n.positionCenter[0], n.positionCenter[1], n.positionCenter[2]}},
                        {"position_scale", n.positionScale},
                        {"offset_scale", n.offsetScale}};
  nlohmann::ordered_json tops = nlohmann::ordered_json::array();
  for (const StoreTopology& t : topologies)
    tops.push_back({{"name", t.name}, {"vertices", t.vertices}, {"faces", t.canonical.faces.rows()}});
  j["topologies"] = tops;
  nlohmann::ordered_json ss = nlohmann::ordered_json::array();
  for (const StoreScan& s : scans) {
    nlohmann::ordered_json e;
    e["path"] = s.path;
    e["subject"] = s.subject;
    e["expression"] = s.expression;
    e["split"] = s.split;
    e["topology"] = s.topology;
    e["offset"] = s.offset;
    e["checksum"] = hex64(s.checksum);
    nlohmann::ordered_json bw = nlohmann::ordered_json::object();
    for (const auto& [k, v] : s.blendweights) bw[k] = v;
    e["blendweights"] = bw;
    if (!s.identityCoefficients.empty()) e["identity_coefficients"] = s.identityCoefficients;
    ss.push_back(e);
  }
  j["scans"] = ss;
  j["offsets_bytes"] = offsetsBytes;
  AtomicFile f((fs::path(dir) / "store.json").string());
  f.write(j.dump(1) + "\n");
  f.commit();
}

DatasetStore::DatasetStore(const std::string& dir) : dir_(dir) {
  const std::string headerPath = (fs::path(dir) / "store.json").string();
  auto fail = [&](const std::string& what) { throw FormatError(headerPath + ": " + what); };
  nlohmann::json j;
  const std::string header = readWholeFile(headerPath);
  fingerprint_ = hex64(fnv1a64(header.data(), header.size()));
  try {
    j = nlohmann::json::parse(header);
  } catch (const nlohmann::json::exception& e) {
    fail(std::string("not valid JSON (") + e.what() + ")");
  }
  try {
    if (!j.is_object() || j.value("format", "") != kStoreFormat)
      fail(std::string("not a ") + kStoreFormat + " store header");
    units_ = j.at("units").get<std::string>();
    seed_ = j.at("seed").get<uint64_t>();
    const auto& n = j.at("normalisation");
    for (int k = 0; k < 3; ++k) norm_.positionCenter[k] = n.at("position_center").at(size_t(k)).get<double>();
    norm_.positionScale = n.at("position_scale").get<double>();
    norm_.offsetScale = n.at("offset_scale").get<double>();
    if (!(norm_.positionScale > 0) || !(norm_.offsetScale > 0) || !std::isfinite(norm_.positionScale) ||
        !std::isfinite(norm_.offsetScale))
      fail("normalisation scales must be positive and finite");
    const auto& tops = j.at("topologies");
    if (!tops.is_array() || tops.empty()) fail("no topologies");
    for (size_t t = 0; t < tops.size(); ++t) {
      StoreTopology top;
      top.name = tops[t].at("name").get<std::string>();
      top.vertices = tops[t].at("vertices").get<Index>();
      if (top.vertices < 1) fail("topology " + std::to_string(t) + " has no vertices");
      top.canonical = readPly(storeCanonicalFile(dir, t));
      if (top.canonical.vertices.rows() != top.vertices)
        fail("canonical." + std::to_string(t) + ".ply has " + std::to_string(top.canonical.vertices.rows()) +
             " vertices, the header says " + std::to_string(top.vertices));
      const std::string perm = readWholeFile(storePermutationFile(dir, t));
      if (perm.size() != size_t(top.vertices) * 4)
        fail("permutation." + std::to_string(t) + ".i32 has " + std::to_string(perm.size()) + " bytes, expected " +
             std::to_string(top.vertices * 4));
      top.permutation.resize(size_t(top.vertices));
      std::memcpy(top.permutation.data(), perm.data(), perm.size());
      std::vector<char> seen(size_t(top.vertices), 0);
      for (int32_t v : top.permutation) {
        if (v < 0 || v >= top.vertices || seen[size_t(v)])
          fail("permutation." + std::to_string(t) + ".i32 is not a permutation");
        seen[size_t(v)] = 1;
      }
      top.rowOf.resize(size_t(top.vertices));
      for (Index r = 0; r < top.vertices; ++r) top.rowOf[size_t(top.permutation[size_t(r)])] = int32_t(r);
      topologies_.push_back(std::move(top));
    }
    const uint64_t total = j.at("offsets_bytes").get<uint64_t>();
    data_ = std::make_unique<PositionalFile>((fs::path(dir) / "offsets.f32").string());
    if (data_->size() != total)
      fail("offsets.f32 has " + std::to_string(data_->size()) + " bytes, the header says " +
           std::to_string(total));
    const auto& scans = j.at("scans");
    if (!scans.is_array() || scans.empty()) fail("no scans");
    for (size_t i = 0; i < scans.size(); ++i) {
      const auto& e = scans[i];
      StoreScan s;
      s.path = e.at("path").get<std::string>();
      s.subject = e.at("subject").get<std::string>();
      s.expression = e.at("expression").get<std::string>();
      s.split = e.at("split").get<std::string>();
      s.topology = e.at("topology").get<int>();
      s.offset = e.at("offset").get<uint64_t>();
      s.checksum = std::stoull(e.at("checksum").get<std::string>(), nullptr, 16);
      for (auto it = e.at("blendweights").begin(); it != e.at("blendweights").end(); ++it)
        s.blendweights.emplace_back(it.key(), it.value().get<double>());
      if (e.contains("identity_coefficients"))
        s.identityCoefficients = e["identity_coefficients"].get<std::vector<double>>();
      if (s.topology < 0 || size_t(s.topology) >= topologies_.size())
        fail("scans[" + std::to_string(i) + "] names topology " + std::to_string(s.topology));
      const uint64_t bytes = uint64_t(topologies_[size_t(s.topology)].vertices) * 12;
      if (s.offset % 4 || s.offset > total || bytes > total - s.offset)
        fail("scans[" + std::to_string(i) + "] (" + s.path + ") lies outside offsets.f32");
      scans_.push_back(std::move(s));
    }
  } catch (const nlohmann::json::exception& e) {
    fail(std::string("malformed header (") + e.what() + ")");
  } catch (const std::invalid_argument&) {
    fail("malformed checksum");
  } catch (const std::out_of_range&) {
    fail("malformed checksum");
  }
}

Mat<float> DatasetStore::offsets(size_t scan, Index begin, Index count) const {
  Mat<float> out(count < 0 ? 0 : count, 3);
  readRows(scan, begin, count, out.data());
  return out;
}

void DatasetStore::readRows(size_t scan, Index begin, Index count, float* dst) const {
  if (scan >= scans_.size()) throw ShapeError(dir_ + ": scan " + std::to_string(scan) + " out of range");
  const StoreScan& s = scans_[scan];
  const Index V = topologies_[size_t(s.topology)].vertices;
  if (begin < 0 || count < 0 || begin + count > V)
    throw ShapeError(dir_ + ": rows [" + std::to_string(begin) + ", " + std::to_string(begin + count) +
                     ") outside scan " + s.path + " (" + std::to_string(V) + " rows)");
  if (count) data_->read(s.offset + uint64_t(begin) * 12, size_t(count) * 12, dst);
  bytesRead_.fetch_add(uint64_t(count) * 12, std::memory_order_relaxed);
}

Mat<float> DatasetStore::canonicalRows(int topology) const {
  const StoreTopology& t = topologies_.at(size_t(topology));
  Mat<float> out(t.vertices, 3);
  for (Index r = 0; r < t.vertices; ++r) out.row(r) = t.canonical.vertices.row(t.permutation[size_t(r)]);
  return out;
}

void DatasetStore::verify() const {
  std::vector<char> buf(size_t(1) << 20);
  for (const StoreScan& s : scans_) {
    const uint64_t bytes = uint64_t(topologies_[size_t(s.topology)].vertices) * 12;
    uint64_t h = fnv1a64(nullptr, 0);
    for (uint64_t done = 0; done < bytes;) {
      const size_t n = size_t(std::min<uint64_t>(buf.size(), bytes - done));
      data_->read(s.offset + done, n, buf.data());
      h = fnv1a64(buf.data(), n, h);
      done += n;
    }
    if (h != s.checksum)
      throw FormatError((fs::path(dir_) / "offsets.f32").string() + ": checksum mismatch for scan " + s.path +
                        " (the store is corrupt; run prepare again)");
  }
}

}  // namespace st::io
