// The safetensors container (io/safetensors.h): bytes round-trip exactly; every
// malformed header or data region is a FormatError naming the problem.
#include "io/safetensors.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cstring>

#include "io/atomic_file.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;

/// Builds a raw safetensors file from a header string and a data region.
std::string rawFile(const std::string& header, const std::string& data) {
  std::string out(8, '\0');
  const uint64_t n = header.size();
  for (int i = 0; i < 8; ++i) out[size_t(i)] = char((n >> (8 * i)) & 0xff);
  return out + header + data;
}

TEST(Safetensors, RoundTripIsBitIdentical) {
  TempDir dir;
  SafetensorsFile f;
  f.metadata["k"] = "v";
  std::vector<float> a = {1.5f, -2.25f, 3e-8f, 7.0f, 0.0f, -0.0f};
  std::vector<int32_t> b = {1, -2, 3};
  f.add("a", DType::F32, {2, 3}, a.data());
  f.add("b", DType::I32, {3}, b.data());
  writeSafetensors(dir.file("x.safetensors"), f);
  const std::string bytes = readWholeFile(dir.file("x.safetensors"));
  const SafetensorsFile g = readSafetensors(dir.file("x.safetensors"));
  EXPECT_EQ(g.metadata.at("k"), "v");
  ASSERT_NE(g.find("a"), nullptr);
  EXPECT_EQ(g.find("a")->shape, (std::vector<int64_t>{2, 3}));
  EXPECT_EQ(g.find("a")->as<float>(), a);
  EXPECT_EQ(g.find("b")->as<int32_t>(), b);
  EXPECT_EQ(serializeSafetensors(g), bytes);  // write(read(x)) == x
  EXPECT_EQ((uint8_t(bytes[0]) + 8) % 8, 0);  // header padded to 8 bytes
}

TEST(Safetensors, RejectsMalformedContainers) {
  const std::string good = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  const std::string data(8, '\0');
  EXPECT_NO_THROW(parseSafetensors(rawFile(good, data), "f"));
  expectThrowContaining<FormatError>([] { parseSafetensors("abc", "f.st"); }, "f.st: truncated");
  std::string lying = rawFile(good, data);
  lying[0] = char(0xff);
  lying[1] = char(0x7f);
  expectThrowContaining<FormatError>([&] { parseSafetensors(lying, "f"); }, "overruns the file");
  expectThrowContaining<FormatError>([&] { parseSafetensors(rawFile("{not json", data), "f"); }, "not valid JSON");
  expectThrowContaining<FormatError>([&] { parseSafetensors(rawFile("[1,2]", ""), "f"); }, "not a JSON object");
  expectThrowContaining<FormatError>(
      [&] { parseSafetensors(rawFile(R"({"a":{"dtype":"Q8","shape":[2],"data_offsets":[0,8]}})", data), "f"); },
      "unknown dtype");
  expectThrowContaining<FormatError>(
      [&] { parseSafetensors(rawFile(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})", data), "f"); },
      "tensor 'a': 8 bytes for shape of 3");
  expectThrowContaining<FormatError>(
      [&] { parseSafetensors(rawFile(R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})", data), "f"); },
      "overrun the data region");
  expectThrowContaining<FormatError>(
      [&] {
        parseSafetensors(rawFile(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                                 R"("b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})",
                                 data),
                         "f");
      },
      "overlaps");
  expectThrowContaining<FormatError>(
      [&] { parseSafetensors(rawFile(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})", data), "f"); },
      "gap");
  expectThrowContaining<FormatError>(
      [&] { parseSafetensors(rawFile(R"({"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,8]}})", data), "f"); },
      "non-negative");
  expectThrowContaining<FormatError>([&] { parseSafetensors(rawFile(R"({"__metadata__":{"x":1}})", ""), "f"); },
                                     "not a string");
  expectThrowContaining<IoError>([] { readSafetensors("/nonexistent/m.safetensors"); }, "/nonexistent/m.safetensors");
}

// readSafetensors reads the header, then each tensor straight from the file: the same
// tensors as parsing the whole file's bytes, and the same error for every malformed one.
TEST(Safetensors, ReadingTheFileIsParsingItsBytes) {
  TempDir dir;
  SafetensorsFile f;
  f.metadata["k"] = "v";
  std::vector<float> big(3 << 20);  // 12 MiB: past the huge-page advice's threshold
  for (size_t i = 0; i < big.size(); ++i) big[i] = float(i % 977) - 0.5f;
  const std::vector<int32_t> small = {4, -5, 6};
  f.add("small", DType::I32, {3}, small.data());
  f.add("big", DType::F32, {int64_t(big.size())}, big.data());
  writeSafetensors(dir.file("x.safetensors"), f);
  const std::string bytes = readWholeFile(dir.file("x.safetensors"));
  const SafetensorsFile read = readSafetensors(dir.file("x.safetensors")), parsed = parseSafetensors(bytes, "x");
  ASSERT_EQ(read.tensors.size(), 2u);
  for (size_t i = 0; i < 2; ++i) {
    EXPECT_EQ(read.tensors[i].name, parsed.tensors[i].name);
    EXPECT_EQ(read.tensors[i].shape, parsed.tensors[i].shape);
    EXPECT_EQ(read.tensors[i].bytes, parsed.tensors[i].bytes);
  }
  EXPECT_EQ(read.find("big")->as<float>(), big);
  EXPECT_EQ(serializeSafetensors(read), bytes);
  const std::string good = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  std::string lying = rawFile(good, std::string(8, '\0'));
  lying[0] = char(0xff);
  lying[1] = char(0x7f);
  const std::vector<std::pair<std::string, std::string>> bad = {
      {"abc", "truncated"},
      {lying, "overruns the file"},
      {rawFile("{not json", std::string(8, '\0')), "not valid JSON"},
      {rawFile(R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})", std::string(8, '\0')),
       "overrun the data region"},
      {rawFile(good, std::string(12, '\0')), "unused trailing bytes"},
  };
  for (const auto& [file, why] : bad) {
    AtomicFile out(dir.file("bad.st"));
    out.write(file);
    out.commit();
    expectThrowContaining<FormatError>([&] { parseSafetensors(file, dir.file("bad.st")); }, why);
    expectThrowContaining<FormatError>([&] { readSafetensors(dir.file("bad.st")); }, why);
    expectThrowContaining<FormatError>([&] { readSafetensors(dir.file("bad.st")); }, dir.file("bad.st") + ": ");
  }
}

}  // namespace
}  // namespace st::io
