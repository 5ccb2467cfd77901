// OpenEXR images of float channels: displacement maps and masks.
//
// Writing: FLOAT (32-bit) channels only, lossless compression only (ZIP or
// PIZ; never DWA, which is lossy on R, G, B even for float data), scanline or
// tiled (with mip-maps), string attributes (space, units, sign convention,
// source), written to memory and then atomically to disk. Reading: every channel as float and
// every string attribute; errors name the file.
//
// Texture space: u to the right, v up; row 0 of an image is its top (v = 1),
// so a texel's row is flipped from v. UDIM tiles: tile 1001 + floor(u) +
// 10 floor(v) covers [floor(u), floor(u) + 1) x [floor(v), floor(v) + 1),
// written as PREFIX.<udim>.exr.
#pragma once
#include <map>
#include <string>
#include <vector>

#include "io/atomic_file.h"

namespace st::io {

enum class ExrCompression { Zip, Piz, None };

struct ExrImage {
  int width = 0, height = 0;
  std::vector<std::string> channelNames;        ///< e.g. "R", "G", "B" or "disp", "mask"
  std::vector<std::vector<float>> channels;     ///< one plane per name, width x height, row 0 = top
  std::map<std::string, std::string> attributes;  ///< string attributes

  /// The plane of a channel by name; FormatError naming `what` when it is missing.
  const std::vector<float>& channel(const std::string& name, const std::string& what) const;
  std::vector<float>& channel(const std::string& name, const std::string& what);
  bool hasChannel(const std::string& name) const;
};

struct ExrWriteOptions {
  ExrCompression compression = ExrCompression::Zip;
  bool tiled = false;
  int tileSize = 64;
  /// Tiled files: mip-map levels down to 1 x 1, each the 2 x 2 box mean of the
  /// level above (sizes rounded down), for renderers that filter textures.
  bool mipmaps = true;
};

/// Writes atomically (nothing is left behind on error). ValueError for an
/// empty image, mismatched planes, duplicate or empty channel names.
void writeExr(const std::string& path, const ExrImage& image, const ExrWriteOptions& options = {});
/// The same into an uncommitted atomic file, which the caller commits (several
/// files can thus be encoded before any of them appears).
void encodeExr(const ExrImage& image, const ExrWriteOptions& options, AtomicFile& file,
               const std::string& what = "exr");
ExrImage readExr(const std::string& path);

/// The UDIM tile of a texture coordinate: 1001 + floor(u) + 10 floor(v), for
/// 0 <= u < 10 and v >= 0; ValueError otherwise.
int udimOf(double u, double v);
/// PREFIX.<udim>.exr
std::string udimPath(const std::string& prefix, int udim);

/// The texel (column x, row y, row 0 at the top) whose centre is nearest to
/// (u, v) inside its UDIM tile, for a tile of width x height texels.
struct Texel {
  int udim = 1001, x = 0, y = 0;
};
Texel texelOf(double u, double v, int width, int height);
/// The texture coordinate of a texel's centre (the inverse of texelOf).
void texelCentre(const Texel& t, int width, int height, double& u, double& v);

/// Gutter padding: texels with mask 0 next to covered ones take the mean of
/// their covered 8-neighbours, ring by ring, `rings` times. Every channel of
/// the image is padded: add a hit-mask channel after padding.
void padGutter(ExrImage& image, const std::vector<float>& mask, int rings);

}  // namespace st::io
