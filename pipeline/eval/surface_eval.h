// Ray-tested surfaces: how far a decoded mesh is from a reference scan of any
// topology, and back, by Embree rays along vertex normals; error colours and
// a rendered error map (Embree primary rays, simple shading, a colour bar).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "io/mesh.h"

namespace st::pipeline {

/// Per vertex of `from`: the distance to `to` along the vertex normal (both
/// ways, the nearer hit, within searchDistance); NaN where both rays miss.
std::vector<float> surfaceDistances(const io::Mesh& from, const io::Mesh& to, double searchDistance);

struct DistanceStats {
  size_t count = 0, misses = 0;
  double mean = 0, median = 0, p95 = 0, max = 0;
  double missFraction() const { return count ? double(misses) / double(count) : 0; }
};
/// Over the hits (NaN entries are the misses).
DistanceStats distanceStats(const std::vector<float>& distances);

/// A blue-cyan-green-yellow-red ramp over [0, maxError] (clamped); misses magenta. V x 3 bytes.
std::vector<uint8_t> errorColours(const std::vector<float>& distances, double maxError);
void rampColour(double t, uint8_t rgb[3]);

struct Image {
  int width = 0, height = 0;
  std::vector<uint8_t> rgb;
};
/// The colour bar's labels: 0 at the bottom, max / 2 in the middle, max and
/// the units at the top, and a magenta "no hit" key below it (left out when
/// they would take more than half the image's width).
struct ColourBar {
  double max = 1;
  std::string units = "mm";
  bool labels = true;
  bool missKey = true;  ///< the "no hit" key (for maps that can have misses)
};

/// An orthographic front view (looking along -z, y up) of the mesh with its
/// vertex colours interpolated and Lambert-shaded by a headlight, on a dark
/// background; a colour bar of the ramp along the right edge (bottom = 0),
/// labelled in a built-in 5 x 7 pixel font.
Image renderErrorMap(const io::Mesh& mesh, const std::vector<uint8_t>& vertexRgb, int width, int height,
                     const ColourBar& bar = {});

/// Text in the built-in font (digits, a-z (capitals drawn as small letters),
/// space . - + ( ) : / %; other characters as a box), top-left at (x, y),
/// each font pixel `scale` x `scale` image pixels; clipped to the image.
void drawText(Image& image, int x, int y, const std::string& text, int scale, const uint8_t rgb[3]);
/// Its width in image pixels (6 font columns per character, less the last gap).
int textWidth(const std::string& text, int scale);

}  // namespace st::pipeline
