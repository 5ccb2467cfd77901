// The project's one OpenVDB translation unit (its headers are slow to compile).
#include "geometry/surface_samples.h"

#include <openvdb/math/Transform.h>
#include <openvdb/tools/PointIndexGrid.h>

#include <algorithm>
#include <cmath>
#include <queue>
#include <string>

#include "model/errors.h"
#include "model/init.h"

namespace st::geometry {
namespace {

struct PointList {
  using PosType = openvdb::Vec3R;
  using value_type = openvdb::Vec3R;
  const std::vector<openvdb::Vec3R>* p;
  size_t size() const { return p->size(); }
  void getPos(size_t n, openvdb::Vec3R& xyz) const { xyz = (*p)[n]; }
};

class CandidateIndex {
 public:
  CandidateIndex(const std::vector<openvdb::Vec3R>& points, double voxel)
      : points_{&points}, voxel_(voxel), transform_(openvdb::math::Transform::createLinearTransform(voxel)) {
    grid_ = openvdb::tools::createPointIndexGrid<openvdb::tools::PointIndexGrid>(points_, *transform_);
  }
  /// Calls f(j) for every candidate j within radius of candidate i (i itself included).
  template <class F>
  void near(size_t i, double radius, F&& f) const {
    openvdb::tools::PointIndexGrid::ConstAccessor acc = grid_->getConstAccessor();
    openvdb::tools::PointIndexIterator<> it;
    // the radial query takes index-space centre and radius, and checks each point exactly
    it.searchAndUpdate(transform_->worldToIndex((*points_.p)[i]), radius / voxel_, acc, points_, *transform_, true);
    for (; it; ++it) f(size_t(*it));
  }

 private:
  PointList points_;
  double voxel_;
  openvdb::math::Transform::Ptr transform_;
  openvdb::tools::PointIndexGrid::Ptr grid_;
};

/// Dart throwing over the candidates in order: accepted[i] = 1 for the kept ones.
size_t dartThrow(const CandidateIndex& index, size_t candidates, double radius, std::vector<char>& accepted) {
  accepted.assign(candidates, 0);
  size_t n = 0;
  for (size_t i = 0; i < candidates; ++i) {
    bool free = true;
    index.near(i, radius, [&](size_t j) { free = free && !(j != i && accepted[j]); });
    if (free) {
      accepted[i] = 1;
      ++n;
    }
  }
  return n;
}

}  // namespace

AreaSampler::AreaSampler(const Mat<float>& vertices, const io::Faces& faces, const std::string& what) {
  const Index F = faces.rows();
  if (F == 0) throw ValueError(what + ": the surface has no triangles");
  cdf_.resize(static_cast<size_t>(F));
  double area = 0;
  for (Index f = 0; f < F; ++f) {
    double e1[3], e2[3];  // plain doubles (GCC 12 warns on AVX-512 loads of 3-vectors)
    for (int k = 0; k < 3; ++k) {
      e1[k] = double(vertices(faces(f, 1), k)) - double(vertices(faces(f, 0), k));
      e2[k] = double(vertices(faces(f, 2), k)) - double(vertices(faces(f, 0), k));
    }
    const double cx = e1[1] * e2[2] - e1[2] * e2[1], cy = e1[2] * e2[0] - e1[0] * e2[2],
                 cz = e1[0] * e2[1] - e1[1] * e2[0];
    area += 0.5 * std::sqrt(cx * cx + cy * cy + cz * cz);
    cdf_[size_t(f)] = area;
  }
  if (!(area > 0) || !std::isfinite(area)) throw ValueError(what + ": the surface has no area");
}

void AreaSampler::sample(Rng& rng, int32_t& face, double w[3]) const {
  const double u = rng.uniform() * area();
  face = int32_t(std::min(size_t(std::upper_bound(cdf_.begin(), cdf_.end(), u) - cdf_.begin()), cdf_.size() - 1));
  // uniform in the triangle: (1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)
  const double s = std::sqrt(rng.uniform()), r2 = rng.uniform();
  w[0] = 1 - s;
  w[1] = s * (1 - r2);
  w[2] = s * r2;
}

SurfaceSamples poissonDiskSamples(const Mat<float>& vertices, const io::Faces& faces, Index count, uint64_t seed,
                                  int oversample) {
  if (count < 1) throw ValueError("poisson disk sampling: the sample count must be at least 1");
  if (oversample < 2) throw ValueError("poisson disk sampling: oversample must be at least 2");
  // 1. area-weighted candidates
  const AreaSampler sampler(vertices, faces, "poisson disk sampling");
  const double area = sampler.area();
  const size_t M = size_t(count) * size_t(oversample);
  std::vector<openvdb::Vec3R> pos(M);
  std::vector<int32_t> candFace(M);
  Mat<float> candBary(Index(M), 3);
  Rng rng(seed ^ 0x5eed5a3b1e5ull);
  for (size_t i = 0; i < M; ++i) {
    int32_t f = 0;
    double w[3];
    sampler.sample(rng, f, w);
    candFace[i] = f;
    candBary.row(Index(i)) << float(w[0]), float(w[1]), float(1.0 - double(float(w[0])) - double(float(w[1])));
    openvdb::Vec3R p(0, 0, 0);
    for (int k = 0; k < 3; ++k) {
      const auto v = vertices.row(faces(f, k));
      p += w[k] * openvdb::Vec3R(v[0], v[1], v[2]);
    }
    pos[i] = p;
  }
  // 2./3. dart throwing, bisection on the radius. A dart-thrown set fills about
  // 70 % of a hexagonal packing, whose points take sqrt(3)/2 r^2 each.
  const double r0 = std::sqrt(0.7 * area / (0.8660254 * double(count)));
  const CandidateIndex index(pos, r0);
  std::vector<char> accepted;
  double lo = 0, hi = 0;  // accepts >= count at lo; < count at hi
  double r = r0;
  for (int tries = 0; tries < 40; ++tries) {
    const size_t n = dartThrow(index, M, r, accepted);
    if (n >= size_t(count)) {
      lo = r;
      if (hi > 0) break;
      r *= 1.25;
    } else {
      hi = r;
      if (lo > 0) break;
      r *= 0.8;
    }
  }
  if (!(lo > 0))
    throw ValueError("poisson disk sampling: " + std::to_string(M) + " candidates do not give " +
                     std::to_string(count) + " samples (a degenerate surface?)");
  if (hi > 0)
    for (int it = 0; it < 14; ++it) {
      const double mid = 0.5 * (lo + hi);
      if (dartThrow(index, M, mid, accepted) >= size_t(count))
        lo = mid;
      else
        hi = mid;
    }
  const size_t got = dartThrow(index, M, lo, accepted);
  // 4. elimination: repeatedly drop the sample whose nearest accepted neighbour
  // is closest (lazy heap; ties by index, so the result is deterministic).
  size_t excess = got - size_t(count);
  if (excess) {
    const double reach = 2 * lo;
    auto nearest = [&](size_t i) {
      double best = reach;
      index.near(i, reach, [&](size_t j) {
        if (j != i && accepted[j]) best = std::min(best, (pos[i] - pos[j]).length());
      });
      return best;
    };
    using Item = std::pair<double, size_t>;  // (nearest distance, candidate): smallest first
    std::priority_queue<Item, std::vector<Item>, std::greater<Item>> heap;
    std::vector<double> current(M, 0);
    for (size_t i = 0; i < M; ++i)
      if (accepted[i]) heap.push({current[i] = nearest(i), i});
    while (excess && !heap.empty()) {
      const auto [d, i] = heap.top();
      heap.pop();
      if (!accepted[i] || d != current[i]) continue;  // stale
      accepted[i] = 0;
      --excess;
      index.near(i, reach, [&](size_t j) {
        if (accepted[j]) {
          const double nd = nearest(j);
          if (nd != current[j]) heap.push({current[j] = nd, j});
        }
      });
    }
  }
  SurfaceSamples out;
  out.radius = lo;
  out.area = area;
  out.barycentric.resize(count, 3);
  for (size_t i = 0; i < M; ++i)
    if (accepted[i]) {
      out.barycentric.row(Index(out.face.size())) = candBary.row(Index(i));
      out.face.push_back(candFace[i]);
    }
  return out;
}

Mat<float> samplePositions(const Mat<float>& vertices, const io::Faces& faces, const SurfaceSamples& s) {
  Mat<float> p(Index(s.face.size()), 3);
  for (Index i = 0; i < p.rows(); ++i) {
    const auto f = faces.row(s.face[size_t(i)]);
    for (int c = 0; c < 3; ++c)
      p(i, c) = s.barycentric(i, 0) * vertices(f[0], c) + s.barycentric(i, 1) * vertices(f[1], c) +
                s.barycentric(i, 2) * vertices(f[2], c);
  }
  return p;
}

}  // namespace st::geometry
