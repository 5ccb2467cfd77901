#include "pipeline/displacement.h"

#include <algorithm>
#include <Eigen/Geometry>
#include <cmath>

#include "model/errors.h"

namespace st::pipeline {

namespace {

/// The UV of corner c of face f.
Eigen::Vector2d cornerUv(const io::Mesh& m, Index f, int c) {
  if (m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0)
    return m.texcoords.row(m.faceTexcoords(f, c)).cast<double>().transpose();
  return m.uv.row(m.faces(f, c)).cast<double>().transpose();
}

}  // namespace

std::vector<TexelSample> rasterizeUv(const io::Mesh& m, int R) {
  if (R < 1 || R > 65536) throw ValueError("UV raster: the resolution must be in 1..65536");
  const bool corners = m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0;
  if (!corners && m.uv.rows() != m.vertices.rows())
    throw ValueError("UV raster: the mesh has no texture coordinates (per corner or per vertex)");
  if (m.faces.rows() == 0) throw ValueError("UV raster: the mesh has no faces");
  std::map<int, std::vector<int32_t>> owner;  // per tile: the covering face per texel, -1 none
  std::map<int, std::vector<float>> baryOf;   // per tile: 3 weights per texel
  const size_t texels = size_t(R) * size_t(R);
  for (Index f = 0; f < m.faces.rows(); ++f) {
    Eigen::Vector2d uv[3];
    for (int c = 0; c < 3; ++c) uv[c] = cornerUv(m, f, c);
    const Eigen::Vector2d centroid = (uv[0] + uv[1] + uv[2]) / 3.0;
    const int udim = io::udimOf(centroid.x(), centroid.y());
    const double u0 = double((udim - 1001) % 10), v0 = double((udim - 1001) / 10);
    // pixel space of the tile: x right, y down (row 0 at v = 1)
    Eigen::Vector2d p[3];
    for (int c = 0; c < 3; ++c) p[c] = {(uv[c].x() - u0) * R, (1.0 - (uv[c].y() - v0)) * R};
    const double area = (p[1] - p[0]).x() * (p[2] - p[0]).y() - (p[1] - p[0]).y() * (p[2] - p[0]).x();
    if (!(std::abs(area) > 1e-18)) continue;  // degenerate in UV: covers no texel
    auto& own = owner[udim];
    auto& bw = baryOf[udim];
    if (own.empty()) {
      own.assign(texels, -1);
      bw.assign(3 * texels, 0.0f);
    }
    const double minx = std::min({p[0].x(), p[1].x(), p[2].x()}), maxx = std::max({p[0].x(), p[1].x(), p[2].x()});
    const double miny = std::min({p[0].y(), p[1].y(), p[2].y()}), maxy = std::max({p[0].y(), p[1].y(), p[2].y()});
    const int x0 = std::max(0, int(std::floor(minx - 0.5))), x1 = std::min(R - 1, int(std::ceil(maxx - 0.5)));
    const int y0 = std::max(0, int(std::floor(miny - 0.5))), y1 = std::min(R - 1, int(std::ceil(maxy - 0.5)));
    for (int y = y0; y <= y1; ++y)
      for (int x = x0; x <= x1; ++x) {
        const Eigen::Vector2d q(x + 0.5, y + 0.5);
        auto edge = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
          return (b - a).x() * (q - a).y() - (b - a).y() * (q - a).x();
        };
        const double w0 = edge(p[1], p[2]) / area, w1 = edge(p[2], p[0]) / area, w2 = edge(p[0], p[1]) / area;
        constexpr double eps = -1e-9;
        if (w0 < eps || w1 < eps || w2 < eps) continue;
        const size_t i = size_t(y) * size_t(R) + size_t(x);
        if (own[i] >= 0) continue;  // ties go to the first triangle
        own[i] = int32_t(f);
        bw[3 * i] = float(w0);
        bw[3 * i + 1] = float(w1);
        bw[3 * i + 2] = float(1.0 - w0 - w1);
      }
  }
  std::vector<TexelSample> out;
  for (const auto& [udim, own] : owner)
    for (size_t i = 0; i < texels; ++i)
      if (own[i] >= 0) {
        TexelSample s;
        s.udim = udim;
        s.x = int(i % size_t(R));
        s.y = int(i / size_t(R));
        s.face = own[i];
        for (int k = 0; k < 3; ++k) s.bary[k] = baryOf.at(udim)[3 * i + size_t(k)];
        out.push_back(s);
      }
  return out;
}

MeshDiagnostics diagnose(const io::Mesh& m) {
  MeshDiagnostics d;
  const bool corners = m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0;
  const bool hasUv = corners || m.uv.rows() == m.vertices.rows();
  std::vector<std::pair<uint64_t, int>> edges;
  edges.reserve(size_t(m.faces.rows()) * 3);
  for (Index f = 0; f < m.faces.rows(); ++f) {
    if (hasUv) {
      const Eigen::Vector2d a = cornerUv(m, f, 0), b = cornerUv(m, f, 1), c = cornerUv(m, f, 2);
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

Mat<float> vertexNormals(const Mat<float>& v, const io::Faces& faces) {
  std::vector<double> n(size_t(v.rows()) * 3, 0.0);
  for (Index f = 0; f < faces.rows(); ++f) {
    double e1[3], e2[3];
    for (int k = 0; k < 3; ++k) {
      e1[k] = double(v(faces(f, 1), k)) - double(v(faces(f, 0), k));
      e2[k] = double(v(faces(f, 2), k)) - double(v(faces(f, 0), k));
    }
    const double w[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
                         e1[0] * e2[1] - e1[1] * e2[0]};  // twice the area, along the normal
    for (int c = 0; c < 3; ++c)
      for (int k = 0; k < 3; ++k) n[size_t(faces(f, c)) * 3 + size_t(k)] += w[k];
  }
  Mat<float> out(v.rows(), 3);
  for (Index i = 0; i < v.rows(); ++i) {
    const double* r = &n[size_t(i) * 3];
    const double len = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
    for (int k = 0; k < 3; ++k) out(i, k) = len > 0 ? float(r[k] / len) : 0.0f;
  }
  return out;
}

std::map<int, io::ExrImage> offsetMaps(const Parameters<float>& params, const DecoderCodes<float>& codes,
                                       const Mat<float>& canonical, const io::Mesh& uvMesh,
                                       const OffsetMapOptions& o) {
  if (o.gutter < 0) throw ValueError("offset maps: the gutter must be non-negative");
  if (uvMesh.faces.rows() > 0 && uvMesh.faces.maxCoeff() >= canonical.rows())
    throw ShapeError("offset maps: the UV mesh's faces index vertex " + std::to_string(uvMesh.faces.maxCoeff()) +
                     ", the canonical has " + std::to_string(canonical.rows()));
  const std::vector<TexelSample> samples = rasterizeUv(uvMesh, o.resolution);
  if (samples.empty()) throw ValueError("offset maps: no texel is covered by a UV triangle");
  const Mat<float> normals = vertexNormals(canonical, uvMesh.faces);
  const Index N = Index(samples.size());
  Mat<float> P(N, 3), nrm(N, 3);
  for (Index i = 0; i < N; ++i) {
    const TexelSample& s = samples[size_t(i)];
    P.row(i).setZero();
    nrm.row(i).setZero();
    for (int k = 0; k < 3; ++k) {
      P.row(i) += s.bary[k] * canonical.row(uvMesh.faces(s.face, k));
      nrm.row(i) += s.bary[k] * normals.row(uvMesh.faces(s.face, k));
    }
    const float len = nrm.row(i).norm();
    if (len > 0) nrm.row(i) /= len;
  }
  const Mat<float> off = decode(params, codes, P, o.chunk);
  if (!off.allFinite()) throw ValueError("offset maps: the decoder produced non-finite offsets");
  const int R = o.resolution;
  const size_t texels = size_t(R) * size_t(R);
  std::map<int, io::ExrImage> images;
  std::map<int, std::vector<float>> masks;
  for (Index i = 0; i < N; ++i) {
    const TexelSample& s = samples[size_t(i)];
    io::ExrImage& im = images[s.udim];
    if (im.channels.empty()) {
      im.width = im.height = R;
      im.channelNames = {"R", "G", "B", "disp"};
      im.channels.assign(4, std::vector<float>(texels, 0.0f));
      masks[s.udim].assign(texels, 0.0f);
    }
    const size_t t = size_t(s.y) * size_t(R) + size_t(s.x);
    for (int k = 0; k < 3; ++k) im.channels[size_t(k)][t] = off(i, k);
    im.channels[3][t] = off.row(i).dot(nrm.row(i));
    masks[s.udim][t] = 1.0f;
  }
  for (auto& [udim, im] : images) {
    io::padGutter(im, masks[udim], o.gutter);
    im.channelNames.push_back("mask");
    im.channels.push_back(masks[udim]);
  }
  return images;
}

BakeResult bakeDisplacement(const io::Mesh& base, const io::Mesh& dense, const BakeOptions& o) {
  if (dense.faces.rows() == 0 || dense.vertices.rows() == 0) throw ValueError("bake: the dense mesh has no faces");
  if (!dense.vertices.allFinite()) throw ValueError("bake: the dense mesh holds NaN or Inf");
  if (o.gutter < 0) throw ValueError("bake: the gutter must be non-negative");
  const std::vector<TexelSample> samples = rasterizeUv(base, o.resolution);
  if (samples.empty()) throw ValueError("bake: no texel is covered by a UV triangle of the base");
  const Mat<float> normals = vertexNormals(base.vertices, base.faces);
  BakeResult r;
  r.searchDistance = o.searchDistance >= 0 ? o.searchDistance
                                           : 0.05 * double((base.vertices.colwise().maxCoeff() -
                                                            base.vertices.colwise().minCoeff()).norm());
  const Index N = Index(samples.size());
  Mat<float> P(N, 3), nrm(N, 3), up(N, 3);
  for (Index i = 0; i < N; ++i) {
    const TexelSample& s = samples[size_t(i)];
    P.row(i).setZero();
    nrm.row(i).setZero();
    for (int k = 0; k < 3; ++k) {
      P.row(i) += s.bary[k] * base.vertices.row(base.faces(s.face, k));
      nrm.row(i) += s.bary[k] * normals.row(base.faces(s.face, k));
    }
    const float len = nrm.row(i).norm();
    if (len > 0) nrm.row(i) /= len;
    up.row(i) = -nrm.row(i);
  }
  io::embree::Device device;
  const io::embree::TriangleScene scene(device, dense.vertices, dense.faces);
  const float D = float(r.searchDistance);
  const std::vector<io::embree::RayHit> out = scene.intersect(P, nrm, 0.0f, D), in = scene.intersect(P, up, 0.0f, D);
  // per-face tangent frames from the UV derivatives
  auto tangentOf = [&](int32_t f) {
    Eigen::Vector2d uv[3];
    for (int c = 0; c < 3; ++c) uv[c] = cornerUv(base, f, c);
    const Eigen::Vector3d p0 = base.vertices.row(base.faces(f, 0)).cast<double>().transpose(),
                          p1 = base.vertices.row(base.faces(f, 1)).cast<double>().transpose(),
                          p2 = base.vertices.row(base.faces(f, 2)).cast<double>().transpose();
    const Eigen::Vector3d e1 = p1 - p0, e2 = p2 - p0;
    const double du1 = uv[1].x() - uv[0].x(), dv1 = uv[1].y() - uv[0].y(), du2 = uv[2].x() - uv[0].x(),
                 dv2 = uv[2].y() - uv[0].y();
    const double det = du1 * dv2 - du2 * dv1;
    return Eigen::Vector3d(det != 0 ? ((e1 * dv2 - e2 * dv1) / det).eval() : e1);  // dP/du
  };
  const int R = o.resolution;
  const size_t texels = size_t(R) * size_t(R);
  std::map<int, std::vector<float>> masks;
  bool first = true;
  for (Index i = 0; i < N; ++i) {
    const TexelSample& s = samples[size_t(i)];
    io::ExrImage& im = r.tiles[s.udim];
    if (im.channels.empty()) {
      im.width = im.height = R;
      im.channelNames = {"R", "G", "B", "disp"};
      im.channels.assign(4, std::vector<float>(texels, 0.0f));
      masks[s.udim].assign(texels, 0.0f);
    }
    const io::embree::RayHit& a = out[size_t(i)];
    const io::embree::RayHit& b = in[size_t(i)];
    const bool ha = a.face >= 0, hb = b.face >= 0;
    if (!ha && !hb) {
      ++r.misses;
      continue;
    }
    const double t = (ha && (!hb || a.t <= b.t)) ? double(a.t) : -double(b.t);
    const Eigen::Vector3d n = nrm.row(i).cast<double>().transpose(), d = t * n;
    Eigen::Vector3d v = d;
    if (o.space == BakeSpace::Tangent) {
      Eigen::Vector3d T = tangentOf(s.face);
      T -= n * n.dot(T);
      if (T.norm() < 1e-12) T = n.unitOrthogonal();
      T.normalize();
      const Eigen::Vector3d B = n.cross(T);
      v = Eigen::Vector3d(d.dot(T), d.dot(B), d.dot(n));
    }
    const size_t px = size_t(s.y) * size_t(R) + size_t(s.x);
    for (int k = 0; k < 3; ++k) im.channels[size_t(k)][px] = float(v[k]);
    im.channels[3][px] = float(t);
    masks[s.udim][px] = 1.0f;
    r.minDisp = first ? t : std::min(r.minDisp, t);
    r.maxDisp = first ? t : std::max(r.maxDisp, t);
    first = false;
  }
  r.texels = size_t(N);
  for (auto& [udim, im] : r.tiles) {
    io::padGutter(im, masks[udim], o.gutter);
    im.channelNames.push_back("mask");
    im.channels.push_back(masks[udim]);
  }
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
  const bool corners = m.faceTexcoords.rows() == m.faces.rows() && m.texcoords.rows() > 0;
  if (!corners && m.uv.rows() != m.vertices.rows()) throw ValueError("displace: the mesh has no texture coordinates");
  const Index V = m.vertices.rows();
  Mat<double> uv(V, 2);
  std::vector<char> has(size_t(V), 0);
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
    std::fill(has.begin(), has.end(), 1);
  }
  const Mat<float> n = vertexNormals(m.vertices, m.faces);
  Mat<float> out = m.vertices;
  for (Index v = 0; v < V; ++v) {
    if (!has[size_t(v)]) continue;  // a vertex in no face stays
    const int udim = io::udimOf(uv(v, 0), uv(v, 1));
    auto it = tiles.find(udim);
    if (it == tiles.end()) throw ValueError("displace: vertex " + std::to_string(v) + " is in UDIM tile " +
                                            std::to_string(udim) + ", which was not given");
    const float d = sampleMap(it->second, it->second.channel("disp", "displace"), uv(v, 0), uv(v, 1));
    out.row(v) += d * n.row(v);
  }
  return out;
}

}  // namespace st::pipeline
