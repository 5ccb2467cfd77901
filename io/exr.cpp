#include "io/exr.h"

#include <Iex.h>
#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfIO.h>
#include <ImfInputFile.h>
#include <ImfOutputFile.h>
#include <ImfStringAttribute.h>
#include <ImfTileDescription.h>
#include <ImfThreading.h>
#include <ImfTiledOutputFile.h>
#include <tbb/global_control.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <utility>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <set>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

namespace {

/// An Imf::OStream into an uncommitted AtomicFile: the bytes go straight to
/// its temporary (no copy of the whole file in memory), and nothing appears at
/// the path until the caller commits.
class AtomicOStream : public Imf::OStream {
 public:
  explicit AtomicOStream(AtomicFile& f) : Imf::OStream("atomic file"), file_(f) {}
  void write(const char c[], int n) override { file_.write(c, size_t(n)); }
  uint64_t tellp() override { return file_.tell(); }
  void seekp(uint64_t pos) override { file_.seek(pos); }

 private:
  AtomicFile& file_;
};

Imf::Compression toImf(ExrCompression c) {
  switch (c) {
    case ExrCompression::Zip:
      return Imf::ZIP_COMPRESSION;
    case ExrCompression::Piz:
      return Imf::PIZ_COMPRESSION;
    case ExrCompression::None:
      return Imf::NO_COMPRESSION;
  }
  return Imf::ZIP_COMPRESSION;
}

void check(const ExrImage& im, const ExrWriteOptions& o, const std::string& what) {
  if (im.width < 1 || im.height < 1) throw ValueError(what + ": an EXR image needs at least 1 x 1 texels");
  if (im.channelNames.empty() || im.channelNames.size() != im.channels.size())
    throw ValueError(what + ": every EXR channel needs a name and a plane");
  std::set<std::string> seen;
  for (size_t c = 0; c < im.channels.size(); ++c) {
    if (im.channelNames[c].empty() || !seen.insert(im.channelNames[c]).second)
      throw ValueError(what + ": EXR channel names must be non-empty and distinct ('" + im.channelNames[c] + "')");
    if (im.channels[c].size() != size_t(im.width) * size_t(im.height))
      throw ValueError(what + ": EXR channel '" + im.channelNames[c] + "' has " +
                       std::to_string(im.channels[c].size()) + " values for " + std::to_string(im.width) + " x " +
                       std::to_string(im.height) + " texels");
  }
  if (o.tiled && o.tileSize < 1) throw ValueError(what + ": the EXR tile size must be positive");
}

}  // namespace

const std::vector<float>& ExrImage::channel(const std::string& name, const std::string& what) const {
  for (size_t c = 0; c < channelNames.size(); ++c)
    if (channelNames[c] == name) return channels[c];
  throw FormatError(what + ": no channel '" + name + "'");
}

std::vector<float>& ExrImage::channel(const std::string& name, const std::string& what) {
  return const_cast<std::vector<float>&>(std::as_const(*this).channel(name, what));
}

bool ExrImage::hasChannel(const std::string& name) const {
  return std::find(channelNames.begin(), channelNames.end(), name) != channelNames.end();
}

void encodeExr(const ExrImage& im, const ExrWriteOptions& o, AtomicFile& file, const std::string& what) {
  check(im, o, what);
  // OpenEXR compresses line blocks in its own thread pool: as many threads as TBB may use
  const int threads =
      int(std::max<size_t>(1, tbb::global_control::active_value(tbb::global_control::max_allowed_parallelism)));
  if (Imf::globalThreadCount() != threads) Imf::setGlobalThreadCount(threads);
  try {
    Imf::Header header(im.width, im.height);
    header.compression() = toImf(o.compression);
    for (const auto& [k, v] : im.attributes) header.insert(k, Imf::StringAttribute(v));
    Imf::FrameBuffer fb;
    for (size_t c = 0; c < im.channels.size(); ++c) {
      header.channels().insert(im.channelNames[c], Imf::Channel(Imf::FLOAT));
      fb.insert(im.channelNames[c], Imf::Slice(Imf::FLOAT, const_cast<char*>(reinterpret_cast<const char*>(im.channels[c].data())),
                                               sizeof(float), sizeof(float) * size_t(im.width)));
    }
    AtomicOStream out(file);
    if (o.tiled) {
      header.setTileDescription(Imf::TileDescription(unsigned(o.tileSize), unsigned(o.tileSize),
                                                     o.mipmaps ? Imf::MIPMAP_LEVELS : Imf::ONE_LEVEL,
                                                     Imf::ROUND_DOWN));
      Imf::TiledOutputFile exr(out, header, threads);
      exr.setFrameBuffer(fb);
      exr.writeTiles(0, exr.numXTiles(0) - 1, 0, exr.numYTiles(0) - 1, 0);
      // mip levels: each the 2 x 2 box mean of the one above (sizes rounded down; a
      // side already at 1 texel stays, and its pair is the texel itself)
      std::vector<std::vector<float>> level = im.channels;
      int w = im.width, h = im.height;
      for (int l = 1; o.mipmaps && l < exr.numLevels(); ++l) {
        const int lw = exr.levelWidth(l), lh = exr.levelHeight(l);
        for (std::vector<float>& plane : level) {
          std::vector<float> next(size_t(lw) * size_t(lh));
          for (int y = 0; y < lh; ++y)
            for (int x = 0; x < lw; ++x) {
              const size_t x0 = size_t(2 * x), x1 = size_t(std::min(2 * x + 1, w - 1));
              const size_t r0 = size_t(2 * y) * size_t(w), r1 = size_t(std::min(2 * y + 1, h - 1)) * size_t(w);
              next[size_t(y) * size_t(lw) + size_t(x)] =
                  0.25f * (plane[r0 + x0] + plane[r0 + x1] + plane[r1 + x0] + plane[r1 + x1]);
            }
          plane = std::move(next);
        }
        w = lw;
        h = lh;
        Imf::FrameBuffer lfb;
        for (size_t c = 0; c < level.size(); ++c)
          lfb.insert(im.channelNames[c], Imf::Slice(Imf::FLOAT, reinterpret_cast<char*>(level[c].data()), sizeof(float),
                                                    sizeof(float) * size_t(w)));
        exr.setFrameBuffer(lfb);
        exr.writeTiles(0, exr.numXTiles(l) - 1, 0, exr.numYTiles(l) - 1, l);
      }
    } else {
      Imf::OutputFile exr(out, header, threads);
      exr.setFrameBuffer(fb);
      exr.writePixels(im.height);
    }
  } catch (const Iex::BaseExc& e) {
    throw IoError(what + ": OpenEXR: " + std::string(e.what()));
  }
}

void writeExr(const std::string& path, const ExrImage& im, const ExrWriteOptions& o) {
  AtomicFile f(path);
  encodeExr(im, o, f, path);
  f.commit();
}

ExrImage readExr(const std::string& path) {
  if (std::FILE* f = std::fopen(path.c_str(), "rb"))
    std::fclose(f);
  else
    throw IoError(path + ": cannot open for reading");
  ExrImage im;
  try {
    Imf::InputFile file(path.c_str(), 1);
    const Imf::Header& h = file.header();
    const Imath::Box2i dw = h.dataWindow();
    im.width = dw.max.x - dw.min.x + 1;
    im.height = dw.max.y - dw.min.y + 1;
    if (im.width < 1 || im.height < 1) throw FormatError(path + ": empty data window");
    for (auto it = h.begin(); it != h.end(); ++it)
      if (const auto* s = dynamic_cast<const Imf::StringAttribute*>(&it.attribute())) im.attributes[it.name()] = s->value();
    Imf::FrameBuffer fb;
    const size_t n = size_t(im.width) * size_t(im.height);
    for (auto it = h.channels().begin(); it != h.channels().end(); ++it) {
      im.channelNames.push_back(it.name());
      im.channels.emplace_back(n);
    }
    for (size_t c = 0; c < im.channels.size(); ++c) {
      char* base = reinterpret_cast<char*>(im.channels[c].data()) -
                   (ptrdiff_t(dw.min.x) + ptrdiff_t(dw.min.y) * im.width) * ptrdiff_t(sizeof(float));
      fb.insert(im.channelNames[c], Imf::Slice(Imf::FLOAT, base, sizeof(float), sizeof(float) * size_t(im.width)));
    }
    file.setFrameBuffer(fb);
    file.readPixels(dw.min.y, dw.max.y);
  } catch (const Iex::BaseExc& e) {
    throw FormatError(path + ": not a readable OpenEXR file (" + std::string(e.what()) + ")");
  }
  return im;
}

int udimOf(double u, double v) {
  if (!(u >= 0 && u < 10 && v >= 0 && std::isfinite(v)))
    throw ValueError("UDIM: texture coordinate (" + std::to_string(u) + ", " + std::to_string(v) +
                     ") is outside u in [0, 10), v >= 0");
  return 1001 + int(std::floor(u)) + 10 * int(std::floor(v));
}

std::string udimPath(const std::string& prefix, int udim) { return prefix + "." + std::to_string(udim) + ".exr"; }

Texel texelOf(double u, double v, int width, int height) {
  Texel t;
  t.udim = udimOf(u, v);
  const double fu = u - std::floor(u), fv = v - std::floor(v);
  t.x = std::min(width - 1, std::max(0, int(std::floor(fu * width))));
  t.y = std::min(height - 1, std::max(0, int(std::floor((1.0 - fv) * height))));  // row 0 at the top: v flipped
  return t;
}

void texelCentre(const Texel& t, int width, int height, double& u, double& v) {
  const int k = t.udim - 1001;
  u = double(k % 10) + (t.x + 0.5) / width;
  v = double(k / 10) + 1.0 - (t.y + 0.5) / height;
}

void padGutter(ExrImage& im, const std::vector<float>& mask, int rings) {
  const int W = im.width, H = im.height;
  if (mask.size() != size_t(W) * size_t(H)) throw ValueError("gutter: the mask does not match the image");
  std::vector<char> filled(mask.size());
  for (size_t i = 0; i < mask.size(); ++i) filled[i] = mask[i] > 0;
  for (int r = 0; r < rings; ++r) {
    std::vector<char> next = filled;
    // each texel reads `filled` and writes only itself: rows in parallel
    tbb::parallel_for(0, H, [&](int y) {
      for (int x = 0; x < W; ++x) {
        const size_t i = size_t(y) * size_t(W) + size_t(x);
        if (filled[i]) continue;
        int count = 0;
        for (int dy = -1; dy <= 1; ++dy)
          for (int dx = -1; dx <= 1; ++dx) {
            const int xx = x + dx, yy = y + dy;
            if ((dx || dy) && xx >= 0 && yy >= 0 && xx < W && yy < H && filled[size_t(yy) * size_t(W) + size_t(xx)])
              ++count;
          }
        if (!count) continue;
        for (std::vector<float>& ch : im.channels) {
          double sum = 0;
          for (int dy = -1; dy <= 1; ++dy)
            for (int dx = -1; dx <= 1; ++dx) {
              const int xx = x + dx, yy = y + dy;
              if ((dx || dy) && xx >= 0 && yy >= 0 && xx < W && yy < H && filled[size_t(yy) * size_t(W) + size_t(xx)])
                sum += ch[size_t(yy) * size_t(W) + size_t(xx)];
            }
          ch[i] = float(sum / count);
        }
        next[i] = 1;
      }
    });
    filled.swap(next);
  }
}

}  // namespace st::io
