#include "pipeline/export/displacement.h"

#include <algorithm>
#include <chrono>
#include <Eigen/Geometry>
#include <cmath>
#include <limits>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include "geometry/normals.h"
#include "geometry/uv_raster.h"
#include "model/errors.h"

namespace st::pipeline {

namespace {


/// The surface point and unit interpolated normal of every texel sample, in parallel.
void texelPoints(const std::vector<geometry::TexelSample>& samples, const Mat<float>& V, const io::Faces& F,
                 const Mat<float>& normals, Mat<float>& P, Mat<float>& nrm) {
  const Index N = Index(samples.size());
  P.resize(N, 3);
  nrm.resize(N, 3);
  tbb::parallel_for(tbb::blocked_range<Index>(0, N, 4096), [&](const tbb::blocked_range<Index>& r) {
    for (Index i = r.begin(); i < r.end(); ++i) {
      const geometry::TexelSample& s = samples[size_t(i)];
      P.row(i).setZero();
      nrm.row(i).setZero();
      for (int k = 0; k < 3; ++k) {
        P.row(i) += s.bary[k] * V.row(F(s.face, k));
        nrm.row(i) += s.bary[k] * normals.row(F(s.face, k));
      }
      const float len = nrm.row(i).norm();
      if (len > 0) nrm.row(i) /= len;
    }
  });
}

/// One R x R image (channels R, G, B, disp, zero) and one zero mask per tile
/// that the samples touch; `at[i]` is the index into `tiles` of sample i.
struct TileSet {
  std::vector<int> udims;
  std::vector<io::ExrImage> images;
  std::vector<std::vector<float>> masks;
  std::vector<uint32_t> at;
};
TileSet tilesFor(const std::vector<geometry::TexelSample>& samples, int R) {
  TileSet t;
  t.at.resize(samples.size());
  for (size_t i = 0; i < samples.size(); ++i) {
    if (t.udims.empty() || t.udims.back() != samples[i].udim) {  // samples come tile by tile
      t.udims.push_back(samples[i].udim);
      io::ExrImage im;
      im.width = im.height = R;
      im.channelNames = {"R", "G", "B", "disp"};
      im.channels.assign(4, std::vector<float>(size_t(R) * size_t(R), 0.0f));
      t.images.push_back(std::move(im));
      t.masks.emplace_back(size_t(R) * size_t(R), 0.0f);
    }
    t.at[i] = uint32_t(t.udims.size() - 1);
  }
  return t;
}

/// Pads every tile's gutter, appends the mask channel, and hands the tiles over by UDIM.
std::map<int, io::ExrImage> finishTiles(TileSet& t, int gutter) {
  std::map<int, io::ExrImage> out;
  for (size_t k = 0; k < t.udims.size(); ++k) {
    io::ExrImage& im = t.images[k];
    io::padGutter(im, t.masks[k], gutter);
    im.channelNames.push_back("mask");
    im.channels.push_back(std::move(t.masks[k]));
    out.emplace(t.udims[k], std::move(im));
  }
  return out;
}

}  // namespace

MeshDiagnostics diagnose(const io::Mesh& m) {
  MeshDiagnostics d;
  const bool corners = m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0;
  const bool hasUv = corners || m.uv.rows() == m.vertices.rows();
  std::vector<std::pair<uint64_t, int>> edges;
  edges.reserve(size_t(m.faces.rows()) * 3);
  for (Index f = 0; f < m.faces.rows(); ++f) {
    if (hasUv) {
      const Eigen::Vector2d a = geometry::cornerUv(m, f, 0), b = geometry::cornerUv(m, f, 1), c = geometry::cornerUv(m, f, 2);
      const double area = (b - a).x() * (c - a).y() - (b - a).y() * (c - a).x();
      if (!(std::abs(area) > 1e-18)) ++d.degenerateUvTriangles;
    }
    for (int k = 0; k < 3; ++k) {
      const uint64_t i = uint64_t(m.faces(f, k)), j = uint64_t(m.faces(f, (k + 1) % 3));
      edges.emplace_back(std::min(i, j) << 32 | std::max(i, j), 1);
    }
  }
  std::sort(edges.begin(), edges.end());
  for (size_t i = 0; i < edges.size();) {
    size_t j = i;
    while (j < edges.size() && edges[j].first == edges[i].first) ++j;
    if (j - i > 2) ++d.nonManifoldEdges;
    i = j;
  }
  return d;
}


std::map<int, io::ExrImage> offsetMaps(const Parameters<float>& params, const DecoderCodes<float>& codes,
                                       const Mat<float>& canonical, const io::Mesh& uvMesh,
                                       const OffsetMapOptions& o) {
  if (o.gutter < 0) throw ValueError("offset maps: the gutter must be non-negative");
  if (uvMesh.faces.rows() > 0 && uvMesh.faces.maxCoeff() >= canonical.rows())
    throw ShapeError("offset maps: the UV mesh's faces index vertex " + std::to_string(uvMesh.faces.maxCoeff()) +
                     ", the canonical has " + std::to_string(canonical.rows()));
  const std::vector<geometry::TexelSample> samples = geometry::rasterizeUv(uvMesh, o.resolution);
  if (samples.empty()) throw ValueError("offset maps: no texel is covered by a UV triangle");
  const Mat<float> normals = geometry::vertexNormals(canonical, uvMesh.faces);
  Mat<float> P, nrm;
  texelPoints(samples, canonical, uvMesh.faces, normals, P, nrm);
  Mat<float> off = o.context ? decode(params, codes, P, decoderContext(params, codes, *o.context, o.chunk), o.chunk)
                             : decode(params, codes, P, o.chunk);
  if (o.linear) {
    std::vector<SurfacePoint> at;
    at.reserve(samples.size());
    for (const geometry::TexelSample& s : samples) {
      const auto f = uvMesh.faces.row(s.face);
      at.push_back({{Index(f[0]), Index(f[1]), Index(f[2])}, {s.bary[0], s.bary[1], s.bary[2]}});
    }
    off += linearOffsets(*o.linear, at, Mat<float>(codes.tables[0].leftCols(o.linear->size())), codes.tokenCode);
  }
  if (!off.allFinite()) throw ValueError("offset maps: the decoder produced non-finite offsets");
  const int R = o.resolution;
  TileSet tiles = tilesFor(samples, R);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, samples.size(), 4096), [&](const tbb::blocked_range<size_t>& r) {
    for (size_t i = r.begin(); i < r.end(); ++i) {
      const geometry::TexelSample& s = samples[i];
      io::ExrImage& im = tiles.images[tiles.at[i]];
      const size_t t = size_t(s.y) * size_t(R) + size_t(s.x);
      for (int k = 0; k < 3; ++k) im.channels[size_t(k)][t] = off(Index(i), k);
      im.channels[3][t] = off.row(Index(i)).dot(nrm.row(Index(i)));
      tiles.masks[tiles.at[i]][t] = 1.0f;
    }
  });
  return finishTiles(tiles, o.gutter);
}

BakeResult bakeDisplacement(const io::Mesh& base, const io::Mesh& dense, const BakeOptions& o) {
  if (dense.faces.rows() == 0 || dense.vertices.rows() == 0) throw ValueError("bake: the dense mesh has no faces");
  if (!dense.vertices.allFinite()) throw ValueError("bake: the dense mesh holds NaN or Inf");
  if (o.gutter < 0) throw ValueError("bake: the gutter must be non-negative");
  BakeResult r;
  auto tick = std::chrono::steady_clock::now();
  auto phase = [&](const char* name) {
    const auto now = std::chrono::steady_clock::now();
    r.phases.emplace_back(name, std::chrono::duration<double>(now - tick).count());
    tick = now;
  };
  const geometry::UvLayout L = geometry::layoutOf(base, o.resolution);
  const Mat<float> normals = geometry::vertexNormals(base.vertices, base.faces);
  r.searchDistance = o.searchDistance >= 0 ? o.searchDistance
                                           : 0.05 * double((base.vertices.colwise().maxCoeff() -
                                                            base.vertices.colwise().minCoeff()).norm());
  const int R = o.resolution;
  const size_t texels = size_t(R) * size_t(R);
  std::vector<io::ExrImage> images(L.udims.size());
  std::vector<std::vector<float>> masks(L.udims.size());
  tbb::parallel_for(size_t(0), L.udims.size(), [&](size_t k) {
    images[k].width = images[k].height = R;
    images[k].channelNames = {"R", "G", "B", "disp"};
    images[k].channels.assign(4, std::vector<float>(texels, 0.0f));
    masks[k].assign(texels, 0.0f);
  });
  phase("layout");
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, dense.vertices, dense.faces);
  // the dense triangles' unit normals: a hit on a sheet that faces away from the
  // base's normal is another sheet of a fold (the other lip, an eyelid's far side)
  Mat<float> faceNormal(dense.faces.rows(), 3);
  tbb::parallel_for(tbb::blocked_range<Index>(0, dense.faces.rows(), 4096), [&](const tbb::blocked_range<Index>& rr) {
    for (Index f = rr.begin(); f < rr.end(); ++f) {
      // element by element: Eigen 3-vectors here trip GCC 12's AVX-512 array-bounds warning
      double e1[3], e2[3];
      for (int k = 0; k < 3; ++k) {
        e1[k] = double(dense.vertices(dense.faces(f, 1), k)) - double(dense.vertices(dense.faces(f, 0), k));
        e2[k] = double(dense.vertices(dense.faces(f, 2), k)) - double(dense.vertices(dense.faces(f, 0), k));
      }
      const double n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
      const double len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
      for (int k = 0; k < 3; ++k) faceNormal(f, k) = len > 0 ? float(n[k] / len) : 0.0f;
    }
  });
  // which way the dense surface is wound relative to the base: the majority over
  // rays from (up to 4096 of) the base's vertices, nearest hit either way
  float orient = 1.0f;
  {
    const Index V = base.vertices.rows(), step = std::max<Index>(1, V / 4096);
    long votes = 0;
    for (Index v = 0; v < V; v += step) {
      float p[3], up[3], down[3], far = float(r.searchDistance);
      for (int k = 0; k < 3; ++k) {
        p[k] = base.vertices(v, k);
        up[k] = normals(v, k);
        down[k] = -normals(v, k);
      }
      io::embree::RayHit a, b;
      scene.intersectSerial(p, up, 0.0f, &far, 1, &a);
      scene.intersectSerial(p, down, 0.0f, &far, 1, &b);
      const io::embree::RayHit* h = a.face >= 0 && (b.face < 0 || a.t <= b.t) ? &a : (b.face >= 0 ? &b : nullptr);
      if (h) votes += faceNormal.row(h->face).dot(normals.row(v)) >= 0 ? 1 : -1;
    }
    if (votes < 0) orient = -1.0f;
  }
  phase("scene");
  // per-face tangent frames from the UV derivatives
  auto tangentOf = [&](int32_t f) {
    Eigen::Vector2d uv[3];
    for (int c = 0; c < 3; ++c) uv[c] = geometry::cornerUv(base, f, c);
    const Eigen::Vector3d p0 = base.vertices.row(base.faces(f, 0)).cast<double>().transpose(),
                          p1 = base.vertices.row(base.faces(f, 1)).cast<double>().transpose(),
                          p2 = base.vertices.row(base.faces(f, 2)).cast<double>().transpose();
    const Eigen::Vector3d e1 = p1 - p0, e2 = p2 - p0;
    const double du1 = uv[1].x() - uv[0].x(), dv1 = uv[1].y() - uv[0].y(), du2 = uv[2].x() - uv[0].x(),
                 dv2 = uv[2].y() - uv[0].y();
    const double det = du1 * dv2 - du2 * dv1;
    return Eigen::Vector3d(det != 0 ? ((e1 * dv2 - e2 * dv1) / det).eval() : e1);  // dP/du
  };
  // Band by band, in parallel and without whole-layout buffers: raster, surface
  // points, rays (outwards, then inwards only as far as the outward hit: a
  // nearer one is all that can win), then the texels of the tile.
  struct BandResult {
    size_t texels = 0, misses = 0, backFacing = 0;
    double minDisp = std::numeric_limits<double>::infinity(), maxDisp = -std::numeric_limits<double>::infinity();
  };
  struct Scratch {
    std::vector<geometry::TexelSample> samples;
    std::vector<int32_t> own;
    std::vector<float> weights, points, up, down, far;
    std::vector<io::embree::RayHit> out, in, anyOut, anyIn;
  };
  std::vector<BandResult> results(L.bands.size());
  const float D = float(r.searchDistance);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, L.bands.size(), 1), [&](const tbb::blocked_range<size_t>& range) {
    Scratch w;
    for (size_t j = range.begin(); j < range.end(); ++j) {
      const geometry::UvBand& band = L.bands[j];
      geometry::rasterBand(L, band, w.samples, w.own, w.weights);
      const size_t n = w.samples.size();
      w.points.assign(3 * n, 0.0f);
      w.up.assign(3 * n, 0.0f);
      w.down.resize(3 * n);
      w.far.assign(n, D);
      w.out.resize(n);
      w.in.resize(n);
      for (size_t i = 0; i < n; ++i) {
        const geometry::TexelSample& s = w.samples[i];
        float* p = &w.points[3 * i];
        float* nn = &w.up[3 * i];
        for (int c = 0; c < 3; ++c) {
          const Index v = base.faces(s.face, c);
          for (int k = 0; k < 3; ++k) {
            p[k] += s.bary[c] * base.vertices(v, k);
            nn[k] += s.bary[c] * normals(v, k);
          }
        }
        const float len = std::sqrt(nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]);
        for (int k = 0; k < 3; ++k) {
          if (len > 0) nn[k] /= len;
          w.down[3 * i + size_t(k)] = -nn[k];
        }
      }
      // A hit on a sheet facing away is stepped over (up to 4 times per ray) to the
      // next one: at a fold the sheet this texel's point lies on is the one that
      // faces the base's way. The ray's nearest hit of any facing is kept for the
      // texels whose rays meet no facing sheet.
      auto facing = [&](const io::embree::RayHit& h, const float* nn) {
        return orient * (faceNormal(h.face, 0) * nn[0] + faceNormal(h.face, 1) * nn[1] +
                         faceNormal(h.face, 2) * nn[2]) > 0.0f;
      };
      auto stepOver = [&](size_t i, const float* dir, io::embree::RayHit& h, float limit) {
        const float* nn = &w.up[3 * i];
        const io::embree::RayHit first = h;
        for (int tries = 0; tries < 4 && h.face >= 0 && !facing(h, nn); ++tries) {
          const float t0 = h.t + 1e-5f * D + 1e-6f;
          float o[3], far = limit - t0;
          if (far <= 0) {
            h.face = -1;
            break;
          }
          for (int k = 0; k < 3; ++k) o[k] = w.points[3 * i + size_t(k)] + t0 * dir[k];
          io::embree::RayHit next;
          scene.intersectSerial(o, dir, 0.0f, &far, 1, &next);
          if (next.face >= 0) next.t += t0;
          h = next;
        }
        if (h.face >= 0 && !facing(h, nn)) h.face = -1;
        return first;
      };
      std::vector<io::embree::RayHit>& anyOut = w.anyOut;
      std::vector<io::embree::RayHit>& anyIn = w.anyIn;
      anyOut.resize(n);
      anyIn.resize(n);
      scene.intersectSerial(w.points.data(), w.up.data(), 0.0f, w.far.data(), n, w.out.data());
      for (size_t i = 0; i < n; ++i) {
        anyOut[i] = w.out[i].face >= 0 ? stepOver(i, &w.up[3 * i], w.out[i], D) : w.out[i];
        if (w.out[i].face >= 0) w.far[i] = std::min(D, w.out[i].t);
      }
      scene.intersectSerial(w.points.data(), w.down.data(), 0.0f, w.far.data(), n, w.in.data());
      for (size_t i = 0; i < n; ++i) {
        anyIn[i] = w.in[i];
        if (w.in[i].face >= 0) anyIn[i] = stepOver(i, &w.down[3 * i], w.in[i], w.far[i]);
        if (w.out[i].face < 0 && w.in[i].face < 0) {  // no facing sheet: the nearest hit of any facing
          w.out[i] = anyOut[i];
          w.in[i] = anyIn[i];
          if (anyOut[i].face >= 0 || anyIn[i].face >= 0) ++results[j].backFacing;
        }
      }
      const size_t k = size_t(std::lower_bound(L.udims.begin(), L.udims.end(), band.udim) - L.udims.begin());
      io::ExrImage& im = images[k];
      std::vector<float>& mask = masks[k];
      BandResult& res = results[j];
      res.texels = n;
      for (size_t i = 0; i < n; ++i) {
        const geometry::TexelSample& s = w.samples[i];
        const io::embree::RayHit& a = w.out[i];
        const io::embree::RayHit& b = w.in[i];
        const bool ha = a.face >= 0, hb = b.face >= 0;
        if (!ha && !hb) {
          ++res.misses;
          continue;
        }
        const double t = (ha && (!hb || a.t <= b.t)) ? double(a.t) : -double(b.t);
        const Eigen::Vector3d nrm(w.up[3 * i], w.up[3 * i + 1], w.up[3 * i + 2]);
        const Eigen::Vector3d d = t * nrm;
        Eigen::Vector3d v = d;
        if (o.space == BakeSpace::Tangent) {
          Eigen::Vector3d T = tangentOf(s.face);
          T -= nrm * nrm.dot(T);
          if (T.norm() < 1e-12) T = nrm.unitOrthogonal();
          T.normalize();
          const Eigen::Vector3d B = nrm.cross(T);
          v = o.tangentOrder == TangentOrder::TNB ? Eigen::Vector3d(d.dot(T), d.dot(nrm), d.dot(B))
                                                  : Eigen::Vector3d(d.dot(T), d.dot(B), d.dot(nrm));
        }
        const size_t px = size_t(s.y) * size_t(R) + size_t(s.x);
        for (int c = 0; c < 3; ++c) im.channels[size_t(c)][px] = float(v[c]);
        im.channels[3][px] = float(t);
        mask[px] = 1.0f;
        res.minDisp = std::min(res.minDisp, t);
        res.maxDisp = std::max(res.maxDisp, t);
      }
    }
  });
  device.check("bake: embree intersect");
  size_t hits = 0;
  for (const BandResult& b : results) {
    r.texels += b.texels;
    r.misses += b.misses;
    r.backFacing += b.backFacing;
    if (b.texels > b.misses) {
      r.minDisp = hits ? std::min(r.minDisp, b.minDisp) : b.minDisp;
      r.maxDisp = hits ? std::max(r.maxDisp, b.maxDisp) : b.maxDisp;
      hits += b.texels - b.misses;
    }
  }
  if (r.texels == 0) throw ValueError("bake: no texel is covered by a UV triangle of the base");
  phase("rays and texels");
  std::vector<size_t> perTile(L.udims.size(), 0);
  for (size_t j = 0; j < L.bands.size(); ++j)
    perTile[size_t(std::lower_bound(L.udims.begin(), L.udims.end(), L.bands[j].udim) - L.udims.begin())] +=
        results[j].texels;
  for (size_t k = 0; k < L.udims.size(); ++k) {
    if (!perTile[k]) continue;  // its triangles cover no texel centre: no file
    io::padGutter(images[k], masks[k], o.gutter);
    images[k].channelNames.push_back("mask");
    images[k].channels.push_back(std::move(masks[k]));
    r.tiles.emplace(L.udims[k], std::move(images[k]));
  }
  phase("gutter");
  return r;
}

float sampleMap(const io::ExrImage& im, const std::vector<float>& ch, double u, double v) {
  const double fu = u - std::floor(u), fv = v - std::floor(v);
  const double x = fu * im.width - 0.5, y = (1.0 - fv) * im.height - 0.5;
  const int x0 = int(std::floor(x)), y0 = int(std::floor(y));
  const double ax = x - x0, ay = y - y0;
  auto at = [&](int xx, int yy) {
    xx = std::clamp(xx, 0, im.width - 1);
    yy = std::clamp(yy, 0, im.height - 1);
    return double(ch[size_t(yy) * size_t(im.width) + size_t(xx)]);
  };
  return float((1 - ay) * ((1 - ax) * at(x0, y0) + ax * at(x0 + 1, y0)) +
               ay * ((1 - ax) * at(x0, y0 + 1) + ax * at(x0 + 1, y0 + 1)));
}

Mat<float> displaceAlongNormals(const io::Mesh& m, const std::map<int, io::ExrImage>& tiles) {
  return displaceAlongNormals(m, tiles, geometry::vertexNormals(m.vertices, m.faces));
}

namespace {
/// Each vertex's UV (the first corner's at a seam) and whether some face uses it.
void vertexUvs(const io::Mesh& m, Mat<double>& uv, std::vector<char>& has) {
  const bool corners = m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0;
  if (!corners && m.uv.rows() != m.vertices.rows()) throw ValueError("displace: the mesh has no texture coordinates");
  const Index V = m.vertices.rows();
  uv.resize(V, 2);
  has.assign(size_t(V), 0);
  if (corners) {
    for (Index f = 0; f < m.faces.rows(); ++f)
      for (int c = 0; c < 3; ++c) {
        const Index v = m.faces(f, c);
        if (has[size_t(v)]) continue;
        // element by element: a 2-vector copy trips GCC 12's AVX-512 array-bounds warning
        uv(v, 0) = double(m.texcoords(m.faceTexcoords(f, c), 0));
        uv(v, 1) = double(m.texcoords(m.faceTexcoords(f, c), 1));
        has[size_t(v)] = 1;
      }
  } else {
    uv = m.uv.cast<double>();
    std::fill(has.begin(), has.end(), char(1));
  }
}

const io::ExrImage& tileAt(const std::map<int, io::ExrImage>& tiles, double u, double v, Index vertex) {
  const int udim = io::udimOf(u, v);
  auto it = tiles.find(udim);
  if (it == tiles.end())
    throw ValueError("displace: vertex " + std::to_string(vertex) + " is in UDIM tile " + std::to_string(udim) +
                     ", which was not given");
  return it->second;
}
}  // namespace

Mat<float> displaceAlongNormals(const io::Mesh& m, const std::map<int, io::ExrImage>& tiles, const Mat<float>& n) {
  if (n.rows() != m.vertices.rows() || n.cols() != 3)
    throw ShapeError("displace: " + std::to_string(n.rows()) + " normals for " + std::to_string(m.vertices.rows()) +
                     " vertices");
  Mat<double> uv;
  std::vector<char> has;
  vertexUvs(m, uv, has);
  Mat<float> out = m.vertices;
  for (Index v = 0; v < m.vertices.rows(); ++v) {
    if (!has[size_t(v)]) continue;  // a vertex in no face stays
    const io::ExrImage& t = tileAt(tiles, uv(v, 0), uv(v, 1), v);
    out.row(v) += sampleMap(t, t.channel("disp", "displace"), uv(v, 0), uv(v, 1)) * n.row(v);
  }
  return out;
}

Mat<float> displaceByVectors(const io::Mesh& m, const std::map<int, io::ExrImage>& tiles) {
  Mat<double> uv;
  std::vector<char> has;
  vertexUvs(m, uv, has);
  Mat<float> out = m.vertices;
  for (Index v = 0; v < m.vertices.rows(); ++v) {
    if (!has[size_t(v)]) continue;
    const io::ExrImage& t = tileAt(tiles, uv(v, 0), uv(v, 1), v);
    for (int k = 0; k < 3; ++k)
      out(v, k) += sampleMap(t, t.channel(std::string(1, "RGB"[k]), "displace"), uv(v, 0), uv(v, 1));
  }
  return out;
}


}  // namespace st::pipeline
