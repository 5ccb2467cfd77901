#include "pipeline/eval/surface_eval.h"

#include <algorithm>
#include <cstdio>
#include <cmath>
#include <limits>

#include "geometry/normals.h"
#include "io/embree/scene.h"
#include "model/errors.h"
#include "pipeline/eval/statistics.h"
#include "pipeline/export/displacement.h"

namespace st::pipeline {

std::vector<float> surfaceDistances(const io::Mesh& from, const io::Mesh& to, double searchDistance) {
  if (from.vertices.rows() == 0 || from.faces.rows() == 0) throw ValueError("the mesh has no faces");
  if (to.vertices.rows() == 0 || to.faces.rows() == 0) throw ValueError("the reference has no faces");
  if (!(searchDistance > 0)) throw ValueError("the search distance must be positive");
  const Mat<float> n = geometry::vertexNormals(from.vertices, from.faces);
  const Mat<float> back = -n;
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, to.vertices, to.faces);
  const float D = float(searchDistance);
  const std::vector<io::embree::RayHit> a = scene.intersect(from.vertices, n, 0.0f, D),
                                        b = scene.intersect(from.vertices, back, 0.0f, D);
  std::vector<float> d(size_t(from.vertices.rows()), std::numeric_limits<float>::quiet_NaN());
  for (size_t i = 0; i < d.size(); ++i) {
    if (n.row(Index(i)).squaredNorm() == 0) continue;  // an unused vertex: no normal, no ray
    if (a[i].face >= 0) d[i] = a[i].t;
    if (b[i].face >= 0 && !(d[i] <= b[i].t)) d[i] = b[i].t;
  }
  return d;
}

DistanceStats distanceStats(const std::vector<float>& d) {
  DistanceStats s;
  s.count = d.size();
  std::vector<float> hits;
  for (float v : d)
    if (std::isnan(v))
      ++s.misses;
    else
      hits.push_back(v);
  if (hits.empty()) return s;
  double sum = 0;
  for (float v : hits) sum += v;
  s.mean = sum / double(hits.size());
  s.median = quantile(hits, 0.5);
  s.p95 = quantile(hits, 0.95);
  s.max = double(*std::max_element(hits.begin(), hits.end()));
  return s;
}

void rampColour(double t, uint8_t rgb[3]) {
  // blue -> cyan -> green -> yellow -> red
  static const double stops[5][3] = {{0.15, 0.25, 0.9}, {0.1, 0.8, 0.9}, {0.2, 0.8, 0.2}, {0.95, 0.85, 0.1},
                                     {0.85, 0.1, 0.1}};
  t = std::clamp(std::isfinite(t) ? t : 1.0, 0.0, 1.0) * 4.0;
  const int k = std::min(3, int(t));
  const double f = t - k;
  for (int c = 0; c < 3; ++c) rgb[c] = uint8_t(std::lround(255.0 * ((1 - f) * stops[k][c] + f * stops[k + 1][c])));
}

std::vector<uint8_t> errorColours(const std::vector<float>& d, double maxError) {
  std::vector<uint8_t> rgb(d.size() * 3);
  for (size_t i = 0; i < d.size(); ++i) {
    if (std::isnan(d[i])) {
      rgb[3 * i] = 230;
      rgb[3 * i + 1] = 0;
      rgb[3 * i + 2] = 230;
    } else {
      rampColour(maxError > 0 ? double(d[i]) / maxError : 0.0, &rgb[3 * i]);
    }
  }
  return rgb;
}

namespace {

/// 5 x 7 glyphs, one byte per row (top first), bit 4 = the left column.
const uint8_t* glyph(char ch) {
  static const uint8_t box[7] = {0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F};
  static const uint8_t blank[7] = {0, 0, 0, 0, 0, 0, 0};
  static const uint8_t digits[10][7] = {
      {0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E}, {0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E},
      {0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F}, {0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E},
      {0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02}, {0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E},
      {0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E}, {0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08},
      {0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E}, {0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C}};
  static const uint8_t letters[26][7] = {
      {0, 0, 0x0E, 0x01, 0x0F, 0x11, 0x0F},          {0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E},
      {0, 0, 0x0E, 0x10, 0x10, 0x11, 0x0E},          {0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F},
      {0, 0, 0x0E, 0x11, 0x1F, 0x10, 0x0E},          {0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08},
      {0, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x0E},       {0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11},
      {0x04, 0, 0x0C, 0x04, 0x04, 0x04, 0x0E},       {0x02, 0, 0x06, 0x02, 0x02, 0x12, 0x0C},
      {0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12},    {0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E},
      {0, 0, 0x1A, 0x15, 0x15, 0x11, 0x11},          {0, 0, 0x16, 0x19, 0x11, 0x11, 0x11},
      {0, 0, 0x0E, 0x11, 0x11, 0x11, 0x0E},          {0, 0, 0x1E, 0x11, 0x1E, 0x10, 0x10},
      {0, 0, 0x0D, 0x13, 0x0F, 0x01, 0x01},          {0, 0, 0x16, 0x19, 0x10, 0x10, 0x10},
      {0, 0, 0x0E, 0x10, 0x0E, 0x01, 0x1E},          {0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06},
      {0, 0, 0x11, 0x11, 0x11, 0x13, 0x0D},          {0, 0, 0x11, 0x11, 0x11, 0x0A, 0x04},
      {0, 0, 0x11, 0x11, 0x15, 0x15, 0x0A},          {0, 0, 0x11, 0x0A, 0x04, 0x0A, 0x11},
      {0, 0, 0x11, 0x11, 0x0F, 0x01, 0x0E},          {0, 0, 0x1F, 0x02, 0x04, 0x08, 0x1F}};
  static const uint8_t dot[7] = {0, 0, 0, 0, 0, 0x0C, 0x0C}, minus[7] = {0, 0, 0, 0x1F, 0, 0, 0},
                       plus[7] = {0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0}, open[7] = {0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02},
                       close[7] = {0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08}, colon[7] = {0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0},
                       slash[7] = {0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10},
                       percent[7] = {0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03};
  if (ch >= '0' && ch <= '9') return digits[ch - '0'];
  if (ch >= 'a' && ch <= 'z') return letters[ch - 'a'];
  if (ch >= 'A' && ch <= 'Z') return letters[ch - 'A'];
  switch (ch) {
    case ' ': return blank;
    case '.': return dot;
    case '-': return minus;
    case '+': return plus;
    case '(': return open;
    case ')': return close;
    case ':': return colon;
    case '/': return slash;
    case '%': return percent;
    default: return box;
  }
}

/// A short label for a scale value: up to 3 significant digits, no trailing zeros.
std::string label(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.3g", v);
  return buf;
}

}  // namespace

int textWidth(const std::string& text, int scale) {
  return text.empty() ? 0 : (6 * int(text.size()) - 1) * scale;
}

void drawText(Image& im, int x, int y, const std::string& text, int scale, const uint8_t rgb[3]) {
  for (size_t c = 0; c < text.size(); ++c) {
    const uint8_t* g = glyph(text[c]);
    for (int row = 0; row < 7; ++row)
      for (int col = 0; col < 5; ++col) {
        if (!(g[row] >> (4 - col) & 1)) continue;
        for (int dy = 0; dy < scale; ++dy)
          for (int dx = 0; dx < scale; ++dx) {
            const int px = x + (int(c) * 6 + col) * scale + dx, py = y + row * scale + dy;
            if (px < 0 || py < 0 || px >= im.width || py >= im.height) continue;
            std::copy(rgb, rgb + 3, &im.rgb[(size_t(py) * size_t(im.width) + size_t(px)) * 3]);
          }
      }
  }
}

Image renderErrorMap(const io::Mesh& m, const std::vector<uint8_t>& vrgb, int W, int H, const ColourBar& cb) {
  if (W < 16 || H < 16 || W > 16384 || H > 16384) throw ValueError("render: the image size must be in 16..16384");
  if (vrgb.size() != size_t(m.vertices.rows()) * 3) throw ShapeError("render: one colour per vertex is needed");
  if (m.faces.rows() == 0) throw ValueError("render: the mesh has no faces");
  Image im;
  im.width = W;
  im.height = H;
  im.rgb.assign(size_t(W) * size_t(H) * 3, 40);
  const int bar = std::max(8, W / 24), margin = bar / 2, fs = std::max(1, (W + 256) / 512);  // font scale
  const std::string top = label(cb.max) + " " + cb.units, mid = label(0.5 * cb.max), key = "no hit";
  int labelW = std::max({textWidth(top, fs), textWidth(key, fs) + 10 * fs}) + 2 * fs;
  const bool labels = cb.labels && W - bar - 2 * margin - labelW >= W / 2;  // too narrow: the bar alone
  if (!labels) labelW = 0;
  const int viewW = W - bar - 2 * margin - labelW;
  const Eigen::RowVector3f lo = m.vertices.colwise().minCoeff(), hi = m.vertices.colwise().maxCoeff();
  const double sx = double(hi[0] - lo[0]), sy = double(hi[1] - lo[1]);
  const double scale = 0.95 * std::min(viewW / std::max(sx, 1e-9), H / std::max(sy, 1e-9));  // pixels per unit
  const double cx = 0.5 * double(lo[0] + hi[0]), cy = 0.5 * double(lo[1] + hi[1]);
  // primary rays: one per pixel, from in front of the mesh along -z
  const Index n = Index(viewW) * H;
  Mat<float> O(n, 3), D(n, 3);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < viewW; ++x) {
      const Index i = Index(y) * viewW + x;
      O(i, 0) = float(cx + (x + 0.5 - 0.5 * viewW) / scale);
      O(i, 1) = float(cy - (y + 0.5 - 0.5 * H) / scale);
      O(i, 2) = hi[2] + 1.0f + 0.01f * float(std::max(sx, sy));
      D.row(i) << 0.0f, 0.0f, -1.0f;
    }
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, m.vertices, m.faces);
  const std::vector<io::embree::RayHit> hits = scene.intersect(O, D, 0.0f, std::numeric_limits<float>::infinity());
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < viewW; ++x) {
      const io::embree::RayHit& h = hits[size_t(y) * size_t(viewW) + size_t(x)];
      if (h.face < 0) continue;
      const auto f = m.faces.row(h.face);
      const Eigen::RowVector3f a = m.vertices.row(f[0]), b = m.vertices.row(f[1]), c = m.vertices.row(f[2]);
      const Eigen::RowVector3f e1 = b - a, e2 = c - a;
      Eigen::RowVector3f nrm(e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]);
      const float len = nrm.norm();
      const double shade = 0.25 + 0.75 * (len > 0 ? std::abs(double(nrm[2] / len)) : 1.0);  // headlight along z
      uint8_t* px = &im.rgb[(size_t(y) * size_t(W) + size_t(x + margin)) * 3];
      for (int k = 0; k < 3; ++k) {
        const double col = h.bary[0] * vrgb[size_t(f[0]) * 3 + size_t(k)] + h.bary[1] * vrgb[size_t(f[1]) * 3 + size_t(k)] +
                           h.bary[2] * vrgb[size_t(f[2]) * 3 + size_t(k)];
        px[k] = uint8_t(std::clamp(std::lround(col * shade), 0L, 255L));
      }
    }
  // the colour bar: bottom = 0, top = the scale's maximum
  const int bx0 = W - bar - margin / 2, by0 = H / 10, by1 = H - H / 10;
  for (int y = by0; y < by1; ++y) {
    uint8_t rgb[3];
    rampColour(double(by1 - 1 - y) / double(std::max(1, by1 - by0 - 1)), rgb);
    for (int x = bx0; x < bx0 + bar && x < W; ++x) std::copy(rgb, rgb + 3, &im.rgb[(size_t(y) * size_t(W) + size_t(x)) * 3]);
  }
  if (labels) {  // right-aligned left of the bar, centred on their ticks
    const uint8_t ink[3] = {230, 230, 230}, magenta[3] = {230, 0, 230};
    const int right = bx0 - 2 * fs, half = 7 * fs / 2;
    auto at = [&](const std::string& t, int y) { drawText(im, right - textWidth(t, fs), y - half, t, fs, ink); };
    at(top, by0);
    at(mid, (by0 + by1) / 2);
    at("0", by1 - 1);
    // the miss key: a magenta square and its words, under the bar
    const int ky = std::min(H - 8 * fs, by1 + half + 3 * fs), kx = right - textWidth(key, fs) - 10 * fs;
    for (int y = ky; cb.missKey && y < ky + 7 * fs && y < H; ++y)
      for (int x = kx; x < kx + 7 * fs; ++x)
        if (x >= 0) std::copy(magenta, magenta + 3, &im.rgb[(size_t(y) * size_t(W) + size_t(x)) * 3]);
    if (cb.missKey) drawText(im, right - textWidth(key, fs), ky, key, fs, ink);
  }
  return im;
}

}  // namespace st::pipeline
