#include "io/png.h"

#include <zlib.h>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

namespace {

void put32(std::string& s, uint32_t v) {
  for (int k = 3; k >= 0; --k) s.push_back(char((v >> (8 * k)) & 0xff));
}

void chunk(std::string& out, const char type[4], const std::string& data) {
  put32(out, uint32_t(data.size()));
  const std::string body = std::string(type, 4) + data;
  out += body;
  put32(out, uint32_t(crc32(0L, reinterpret_cast<const Bytef*>(body.data()), uInt(body.size()))));
}

}  // namespace

void writePng(const std::string& path, int w, int h, const std::vector<uint8_t>& rgb,
              const std::vector<std::pair<std::string, std::string>>& text) {
  if (w < 1 || h < 1 || rgb.size() != size_t(w) * size_t(h) * 3)
    throw ValueError(path + ": a PNG needs width x height x 3 bytes");
  std::string raw;  // each row: filter byte 0, then the row
  raw.reserve(size_t(h) * (size_t(w) * 3 + 1));
  for (int y = 0; y < h; ++y) {
    raw.push_back(0);
    raw.append(reinterpret_cast<const char*>(&rgb[size_t(y) * size_t(w) * 3]), size_t(w) * 3);
  }
  uLongf zsize = compressBound(uLong(raw.size()));
  std::string z(zsize, '\0');
  if (compress2(reinterpret_cast<Bytef*>(z.data()), &zsize, reinterpret_cast<const Bytef*>(raw.data()),
                uLong(raw.size()), 6) != Z_OK)
    throw IoError(path + ": PNG compression failed");
  z.resize(zsize);
  std::string out("\x89PNG\r\n\x1a\n", 8);
  std::string ihdr;
  put32(ihdr, uint32_t(w));
  put32(ihdr, uint32_t(h));
  ihdr += std::string("\x08\x02\x00\x00\x00", 5);  // 8-bit RGB, deflate, no filter choice, no interlace
  chunk(out, "IHDR", ihdr);
  for (const auto& [k, v] : text) chunk(out, "tEXt", k + std::string(1, '\0') + v);
  chunk(out, "IDAT", z);
  chunk(out, "IEND", "");
  AtomicFile f(path);
  f.write(out);
  f.commit();
}

}  // namespace st::io
