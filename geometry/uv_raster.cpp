#include "geometry/uv_raster.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <map>

#include "io/exr.h"
#include "model/errors.h"

namespace st::geometry {

/// The UV of corner c of face f.
Eigen::Vector2d cornerUv(const io::Mesh& m, Index f, int c) {
  if (m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0)
    return m.texcoords.row(m.faceTexcoords(f, c)).cast<double>().transpose();
  return m.uv.row(m.faces(f, c)).cast<double>().transpose();
}

UvLayout layoutOf(const io::Mesh& m, int R) {
  if (R < 1 || R > 65536) throw ValueError("UV raster: the resolution must be in 1..65536");
  const bool corners = m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0;
  if (!corners && m.uv.rows() != m.vertices.rows())
    throw ValueError("UV raster: the mesh has no texture coordinates (per corner or per vertex)");
  if (m.faces.rows() == 0) throw ValueError("UV raster: the mesh has no faces");
  UvLayout L;
  L.resolution = R;
  const Index F = m.faces.rows();
  L.tris.resize(size_t(F));
  tbb::parallel_for(tbb::blocked_range<Index>(0, F, 1024), [&](const tbb::blocked_range<Index>& r) {
    for (Index f = r.begin(); f < r.end(); ++f) {
      UvTri& t = L.tris[size_t(f)];
      Eigen::Vector2d uv[3];
      for (int c = 0; c < 3; ++c) uv[c] = cornerUv(m, f, c);
      const Eigen::Vector2d centroid = (uv[0] + uv[1] + uv[2]) / 3.0;
      t.udim = io::udimOf(centroid.x(), centroid.y());
      const double u0 = double((t.udim - 1001) % 10), v0 = double((t.udim - 1001) / 10);
      for (int c = 0; c < 3; ++c) t.p[c] = {(uv[c].x() - u0) * R, (1.0 - (uv[c].y() - v0)) * R};
      const Eigen::Vector2d e1 = t.p[1] - t.p[0], e2 = t.p[2] - t.p[0];
      t.area = e1.x() * e2.y() - e1.y() * e2.x();
      if (!(std::abs(t.area) > 1e-18)) continue;  // degenerate in UV: covers no texel
      const double minx = std::min({t.p[0].x(), t.p[1].x(), t.p[2].x()});
      const double maxx = std::max({t.p[0].x(), t.p[1].x(), t.p[2].x()});
      const double miny = std::min({t.p[0].y(), t.p[1].y(), t.p[2].y()});
      const double maxy = std::max({t.p[0].y(), t.p[1].y(), t.p[2].y()});
      t.x0 = std::max(0, int(std::floor(minx - 0.5)));
      t.x1 = std::min(R - 1, int(std::ceil(maxx - 0.5)));
      t.y0 = std::max(0, int(std::floor(miny - 0.5)));
      t.y1 = std::min(R - 1, int(std::ceil(maxy - 0.5)));
    }
  });
  constexpr int rows = 16;
  const int perTile = (R + rows - 1) / rows;
  std::map<int, std::vector<std::vector<int32_t>>> byTile;
  for (Index f = 0; f < F; ++f) {
    const UvTri& t = L.tris[size_t(f)];
    if (t.x1 < t.x0 || t.y1 < t.y0) continue;
    auto& b = byTile[t.udim];
    if (b.empty()) b.resize(size_t(perTile));
    for (int k = t.y0 / rows; k <= t.y1 / rows; ++k) b[size_t(k)].push_back(int32_t(f));
  }
  for (auto& [udim, b] : byTile) {
    L.udims.push_back(udim);
    for (int k = 0; k < perTile; ++k)
      if (!b[size_t(k)].empty())
        L.bands.push_back({udim, k * rows, std::min(R, (k + 1) * rows), std::move(b[size_t(k)])});
  }
  return L;
}

void rasterBand(const UvLayout& L, const UvBand& band, std::vector<TexelSample>& out, std::vector<int32_t>& own,
                std::vector<float>& weights) {
  const int R = L.resolution;
  own.assign(size_t(band.y1 - band.y0) * size_t(R), -1);
  weights.resize(3 * own.size());
  for (const int32_t f : band.faces) {
    const UvTri& t = L.tris[size_t(f)];
    const Eigen::Vector2d* p = t.p;
    for (int y = std::max(t.y0, band.y0); y <= std::min(t.y1, band.y1 - 1); ++y)
      for (int x = t.x0; x <= t.x1; ++x) {
        const Eigen::Vector2d q(x + 0.5, y + 0.5);
        auto edge = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
          return (b - a).x() * (q - a).y() - (b - a).y() * (q - a).x();
        };
        const double w0 = edge(p[1], p[2]) / t.area, w1 = edge(p[2], p[0]) / t.area, w2 = edge(p[0], p[1]) / t.area;
        constexpr double eps = -1e-9;
        if (w0 < eps || w1 < eps || w2 < eps) continue;
        const size_t i = size_t(y - band.y0) * size_t(R) + size_t(x);
        if (own[i] >= 0) continue;
        own[i] = f;
        weights[3 * i] = float(w0);
        weights[3 * i + 1] = float(w1);
        weights[3 * i + 2] = float(1.0 - w0 - w1);
      }
  }
  out.clear();
  for (size_t i = 0; i < own.size(); ++i)
    if (own[i] >= 0) {
      TexelSample s;
      s.udim = band.udim;
      s.x = int(i % size_t(R));
      s.y = band.y0 + int(i / size_t(R));
      s.face = own[i];
      for (int k = 0; k < 3; ++k) s.bary[k] = weights[3 * i + size_t(k)];
      out.push_back(s);
    }
}

std::vector<TexelSample> rasterizeUv(const io::Mesh& m, int R) {
  const UvLayout L = layoutOf(m, R);
  std::vector<std::vector<TexelSample>> found(L.bands.size());
  tbb::parallel_for(tbb::blocked_range<size_t>(0, L.bands.size(), 1), [&](const tbb::blocked_range<size_t>& r) {
    std::vector<int32_t> own;
    std::vector<float> weights;
    for (size_t j = r.begin(); j < r.end(); ++j) rasterBand(L, L.bands[j], found[j], own, weights);
  });
  size_t total = 0;
  for (const auto& v : found) total += v.size();
  std::vector<TexelSample> out;
  out.reserve(total);
  for (const auto& v : found) out.insert(out.end(), v.begin(), v.end());
  return out;
}

}  // namespace st::geometry
