// safetensors: the weight-file container (https://github.com/huggingface/safetensors).
//
// Byte layout:
//   [0, 8)          u64 little-endian N: the header's length in bytes
//   [8, 8 + N)      UTF-8 JSON object: for each tensor
//                     "name": {"dtype": "F32", "shape": [d0, d1, ...],
//                              "data_offsets": [begin, end]}
//                   and optionally "__metadata__": {string: string}
//                   (padded with spaces to a multiple of 8 by our writer)
//   [8 + N, EOF)    the data region; tensor bytes at [begin, end) relative to
//                   it, row-major, little-endian; the ranges tile the region.
//
// The reader trusts nothing: the header length against the file size, the
// JSON syntax, every field's type, dtype names, shapes against byte ranges,
// ranges against the data region, overlaps and holes. Errors are FormatError
// (IoError for files that cannot be read) naming the file and the tensor.
#pragma once
#include <cstdint>
#include <cstring>
#include <map>
#include <string>
#include <string_view>
#include <vector>

namespace st::io {

enum class DType { F64, F32, F16, BF16, I64, I32, I16, I8, U64, U32, U16, U8, BOOL };

const char* dtypeName(DType d);
size_t dtypeSize(DType d);

struct StTensor {
  std::string name;
  DType dtype = DType::F32;
  std::vector<int64_t> shape;
  std::vector<uint8_t> bytes;  ///< little-endian, row-major

  int64_t elementCount() const;
  /// Copies the bytes out as T (T must match the dtype's size).
  template <class T>
  std::vector<T> as() const;
};

struct SafetensorsFile {
  std::map<std::string, std::string> metadata;
  std::vector<StTensor> tensors;  ///< in data-offset order

  const StTensor* find(const std::string& name) const;
  /// A tensor of the shape's element count, copied from data (null: zeros, for the caller to fill).
  StTensor& add(std::string name, DType dtype, std::vector<int64_t> shape, const void* data);
};

SafetensorsFile readSafetensors(const std::string& path);
/// The JSON header of a safetensors file alone (no tensor bytes are read), for telling
/// kinds of model file apart; empty when the file cannot be read as one (the caller's
/// full reader then names the problem).
std::string readSafetensorsHeaderText(const std::string& path);
SafetensorsFile parseSafetensors(std::string_view bytes, const std::string& nameForErrors);
/// Serialises deterministically (tensors in the given order); atomic write.
void writeSafetensors(const std::string& path, const SafetensorsFile& file);
std::string serializeSafetensors(const SafetensorsFile& file);

template <class T>
std::vector<T> StTensor::as() const {
  std::vector<T> out(bytes.size() / sizeof(T));
  if (!out.empty()) std::memcpy(out.data(), bytes.data(), out.size() * sizeof(T));
  return out;
}

}  // namespace st::io
