#include "io/safetensors.h"

#include <algorithm>
#include <fstream>
#include <nlohmann/json.hpp>

#include "io/atomic_file.h"
#include "model/errors.h"
#include "model/memory.h"

namespace st::io {

namespace {

struct DTypeInfo {
  DType type;
  const char* name;
  size_t size;
};
constexpr DTypeInfo kDTypes[] = {
    {DType::F64, "F64", 8},   {DType::F32, "F32", 4}, {DType::F16, "F16", 2}, {DType::BF16, "BF16", 2},
    {DType::I64, "I64", 8},   {DType::I32, "I32", 4}, {DType::I16, "I16", 2}, {DType::I8, "I8", 1},
    {DType::U64, "U64", 8},   {DType::U32, "U32", 4}, {DType::U16, "U16", 2}, {DType::U8, "U8", 1},
    {DType::BOOL, "BOOL", 1},
};

constexpr uint64_t kMaxHeader = uint64_t(100) << 20;  // the reference implementation's limit

/// The header's length from the first 8 bytes of a file of `size` bytes (`first`: those
/// bytes, unread when the file is shorter), checked against the limit and the file.
uint64_t headerLength(const uint8_t* first, uint64_t size, const std::string& file) {
  if (size < 8) formatError(file, "truncated: " + std::to_string(size) + " bytes, too short for the 8-byte header length");
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | first[i];
  if (n > kMaxHeader) formatError(file, "header length " + std::to_string(n) + " exceeds the 100 MiB limit");
  if (n > size - 8)
    formatError(file, "header length " + std::to_string(n) + " overruns the file (" + std::to_string(size) + " bytes)");
  return n;
}

/// bytes.resize(n) with the storage allocated first and advised to take huge pages before
/// its pages are first written (a dense basis is hundreds of MB).
void resizeAdvised(std::vector<uint8_t>& bytes, size_t n) {
  bytes.reserve(n);
  adviseHugePages(bytes.data(), n);
  bytes.resize(n);
}


}  // namespace

const char* dtypeName(DType d) {
  for (const auto& i : kDTypes)
    if (i.type == d) return i.name;
  return "?";
}

size_t dtypeSize(DType d) {
  for (const auto& i : kDTypes)
    if (i.type == d) return i.size;
  return 0;
}

int64_t StTensor::elementCount() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

const StTensor* SafetensorsFile::find(const std::string& name) const {
  for (const StTensor& t : tensors)
    if (t.name == name) return &t;
  return nullptr;
}

StTensor& SafetensorsFile::add(std::string name, DType dtype, std::vector<int64_t> shape, const void* data) {
  StTensor t;
  t.name = std::move(name);
  t.dtype = dtype;
  t.shape = std::move(shape);
  const size_t n = size_t(t.elementCount()) * dtypeSize(dtype);
  resizeAdvised(t.bytes, n);
  if (data && n > 0) std::memcpy(t.bytes.data(), data, n);
  tensors.push_back(std::move(t));
  return tensors.back();
}

/// The tensors of a header (`text`, the JSON) over a data region of dataSize bytes, every
/// field and range checked; then each tensor's bytes [begin, end) of the region read by
/// fill(begin, end, bytes), in file order.
template <class Fill>
SafetensorsFile parseHeader(std::string_view text, uint64_t dataSize, const std::string& file, Fill&& fill) {
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(text.begin(), text.end());
  } catch (const nlohmann::json::exception& e) {
    formatError(file, std::string("header is not valid JSON (") + e.what() + ")");
  }
  if (!header.is_object()) formatError(file, "header is not a JSON object");

  SafetensorsFile out;
  struct Range {
    uint64_t begin, end;
    size_t index;
  };
  std::vector<Range> ranges;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& key = it.key();
    const nlohmann::json& v = it.value();
    if (key == "__metadata__") {
      if (!v.is_object()) formatError(file, "__metadata__ is not an object");
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string()) formatError(file, "__metadata__[\"" + m.key() + "\"] is not a string");
        out.metadata[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    const std::string where = "tensor '" + key + "'";
    if (!v.is_object()) formatError(file, where + ": entry is not an object");
    for (auto f = v.begin(); f != v.end(); ++f)
      if (f.key() != "dtype" && f.key() != "shape" && f.key() != "data_offsets")
        formatError(file, where + ": unknown field '" + f.key() + "'");
    if (!v.contains("dtype") || !v["dtype"].is_string()) formatError(file, where + ": missing or non-string dtype");
    if (!v.contains("shape") || !v["shape"].is_array()) formatError(file, where + ": missing or non-array shape");
    if (!v.contains("data_offsets") || !v["data_offsets"].is_array() || v["data_offsets"].size() != 2)
      formatError(file, where + ": data_offsets must be an array [begin, end]");
    StTensor t;
    t.name = key;
    const std::string dt = v["dtype"].get<std::string>();
    bool known = false;
    for (const auto& i : kDTypes)
      if (dt == i.name) {
        t.dtype = i.type;
        known = true;
      }
    if (!known) formatError(file, where + ": unknown dtype '" + dt + "'");
    uint64_t count = 1;
    for (const auto& d : v["shape"]) {
      if (!d.is_number_unsigned()) formatError(file, where + ": shape entries must be non-negative integers");
      const uint64_t dim = d.get<uint64_t>();
      if (dim != 0 && count > (uint64_t(1) << 62) / dim) formatError(file, where + ": shape overflows");
      count *= dim;
      t.shape.push_back(int64_t(dim));
    }
    for (const auto& o : v["data_offsets"])
      if (!o.is_number_unsigned()) formatError(file, where + ": data_offsets must be non-negative integers");
    const uint64_t b = v["data_offsets"][0].get<uint64_t>(), e = v["data_offsets"][1].get<uint64_t>();
    if (b > e) formatError(file, where + ": data_offsets begin > end");
    if (e > dataSize)
      formatError(file, where + ": data_offsets [" + std::to_string(b) + ", " + std::to_string(e) +
                     ") overrun the data region (" + std::to_string(dataSize) + " bytes)");
    if (e - b != count * dtypeSize(t.dtype))
      formatError(file, where + ": " + std::to_string(e - b) + " bytes for shape of " + std::to_string(count) + " " + dt +
                     " elements");
    ranges.push_back({b, e, out.tensors.size()});
    out.tensors.push_back(std::move(t));
  }
  std::sort(ranges.begin(), ranges.end(), [](const Range& a, const Range& b) { return a.begin < b.begin; });
  uint64_t at = 0;
  for (const Range& r : ranges) {
    if (r.begin < at) formatError(file, "tensor '" + out.tensors[r.index].name + "' overlaps another tensor's bytes");
    if (r.begin > at) formatError(file, "tensor '" + out.tensors[r.index].name + "' leaves a gap in the data region");
    at = r.end;
  }
  if (at != dataSize) formatError(file, "the data region has " + std::to_string(dataSize - at) + " unused trailing bytes");
  std::vector<StTensor> ordered;  // in file order, their bytes read only now that the ranges tile the region
  for (const Range& r : ranges) {
    ordered.push_back(std::move(out.tensors[r.index]));
    fill(r.begin, r.end, ordered.back().bytes);
  }
  out.tensors = std::move(ordered);
  return out;
}


SafetensorsFile parseSafetensors(std::string_view bytes, const std::string& file) {
  const uint64_t n = headerLength(reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size(), file);
  const char* data = bytes.data() + 8 + n;
  return parseHeader(bytes.substr(8, size_t(n)), bytes.size() - 8 - n, file,
                     [&](uint64_t b, uint64_t e, std::vector<uint8_t>& to) { to.assign(data + b, data + e); });
}

SafetensorsFile readSafetensors(const std::string& path) {
  // The header first, then each tensor read straight into its bytes: no copy of the whole
  // file (a dense actor's linear model is 585 MB), the same checks and errors as parseSafetensors.
  FileReader in(path);
  const uint64_t size = in.size();
  uint8_t first[8] = {};
  if (size >= 8) in.read(0, first, 8);
  const uint64_t n = headerLength(first, size, path);
  std::string text(size_t(n), '\0');
  in.read(8, text.data(), size_t(n));
  return parseHeader(text, size - 8 - n, path, [&](uint64_t b, uint64_t e, std::vector<uint8_t>& to) {
    resizeAdvised(to, size_t(e - b));
    in.read(8 + n + b, to.data(), to.size());
  });
}

namespace {
/// The file's first part: the 8-byte header length and the JSON header (padded to 8 bytes).
std::string headerBytes(const SafetensorsFile& file) {
  // nlohmann::ordered_json keeps our tensor order in the header.
  nlohmann::ordered_json header;
  if (!file.metadata.empty()) {
    nlohmann::ordered_json meta = nlohmann::ordered_json::object();
    for (const auto& [k, v] : file.metadata) meta[k] = v;
    header["__metadata__"] = meta;
  }
  uint64_t offset = 0;
  for (const StTensor& t : file.tensors) {
    nlohmann::ordered_json e;
    e["dtype"] = dtypeName(t.dtype);
    e["shape"] = t.shape;
    e["data_offsets"] = {offset, offset + t.bytes.size()};
    offset += t.bytes.size();
    header[t.name] = e;
  }
  std::string h = header.dump();
  while (h.size() % 8) h.push_back(' ');
  std::string out(8, '\0');
  uint64_t n = h.size();
  for (int i = 0; i < 8; ++i) out[size_t(i)] = char((n >> (8 * i)) & 0xff);
  out += h;
  return out;
}
}  // namespace

std::string serializeSafetensors(const SafetensorsFile& file) {
  std::string out = headerBytes(file);
  size_t total = out.size();
  for (const StTensor& t : file.tensors) total += t.bytes.size();
  out.reserve(total);
  for (const StTensor& t : file.tensors) out.append(reinterpret_cast<const char*>(t.bytes.data()), t.bytes.size());
  return out;
}

void writeSafetensors(const std::string& path, const SafetensorsFile& file) {
  AtomicFile f(path);  // the header, then each tensor's bytes: serializeSafetensors' bytes, without a copy of them
  f.write(headerBytes(file));
  for (const StTensor& t : file.tensors) f.write(t.bytes.data(), t.bytes.size());
  f.commit();
}

std::string readSafetensorsHeaderText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  unsigned char len[8];
  if (!in.read(reinterpret_cast<char*>(len), 8)) return {};
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = n << 8 | len[i];
  if (n == 0 || n > (uint64_t(100) << 20)) return {};
  std::string header(size_t(n), '\0');
  if (!in.read(header.data(), std::streamsize(n))) return {};
  return header;
}

}  // namespace st::io
