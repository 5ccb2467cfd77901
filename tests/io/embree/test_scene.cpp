#include <gtest/gtest.h>

#include <Eigen/Geometry>

#include "io/embree/scene.h"
#include "io/ply.h"
#include "model/errors.h"
#include "model/init.h"

namespace st::io::embree {
namespace {

TEST(Embree, ClosestPointOnTriangleMatchesDenseSearch) {
  Rng rng(4);
  for (int trial = 0; trial < 200; ++trial) {
    float a[3], b[3], c[3], p[3];
    for (int k = 0; k < 3; ++k) {
      a[k] = float(rng.normal());
      b[k] = float(rng.normal());
      c[k] = float(rng.normal());
      p[k] = float(2 * rng.normal());
    }
    float q[3], bary[3];
    closestPointOnTriangle(p, a, b, c, q, bary);
    EXPECT_NEAR(bary[0] + bary[1] + bary[2], 1.0f, 1e-5f);
    for (float w : bary) EXPECT_GE(w, -1e-6f);
    const auto dist = [&](const float* x) {
      return std::sqrt((x[0] - p[0]) * (x[0] - p[0]) + (x[1] - p[1]) * (x[1] - p[1]) + (x[2] - p[2]) * (x[2] - p[2]));
    };
    // no point of a dense barycentric grid is closer
    const int n = 150;
    float best = 1e30f;
    for (int i = 0; i <= n; ++i)
      for (int j = 0; i + j <= n; ++j) {
        const float u = float(i) / n, v = float(j) / n, w = 1 - u - v,
                    x[3] = {u * a[0] + v * b[0] + w * c[0], u * a[1] + v * b[1] + w * c[1],
                            u * a[2] + v * b[2] + w * c[2]};
        best = std::min(best, dist(x));
      }
    EXPECT_LE(dist(q), best + 1e-5f) << "trial " << trial;
    EXPECT_GT(dist(q), best - 0.05f) << "trial " << trial;  // the grid is ~1/150 of the triangle apart
  }
}

TEST(Embree, SceneQueriesMatchBruteForce) {
  const Mesh face = readPly(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral.ply");
  Device device;
  const TriangleScene scene(device, face.vertices, face.faces);
  Rng rng(9);
  Mat<float> P(300, 3);
  for (Index i = 0; i < P.rows(); ++i) {
    const Index v = Index(rng.next() % uint64_t(face.vertices.rows()));
    for (int k = 0; k < 3; ++k) P(i, k) = face.vertices(v, k) + float(5 * rng.normal());
  }
  const std::vector<ClosestPoint> hits = scene.closest(P);
  for (Index i = 0; i < P.rows(); i += 7) {  // brute force on a subset
    float best = 1e30f;
    for (Index f = 0; f < face.faces.rows(); ++f) {
      float q[3], bary[3];
      closestPointOnTriangle(P.row(i).data(), face.vertices.row(face.faces(f, 0)).data(),
                             face.vertices.row(face.faces(f, 1)).data(), face.vertices.row(face.faces(f, 2)).data(), q,
                             bary);
      best = std::min(best, (Eigen::Map<const Eigen::RowVector3f>(q) - P.row(i)).norm());
    }
    EXPECT_NEAR(hits[size_t(i)].distance, best, 1e-4f) << "point " << i;
    // the reported point is the barycentric combination of the face's corners
    const auto f = face.faces.row(hits[size_t(i)].face);
    const Eigen::RowVector3f q = hits[size_t(i)].bary[0] * face.vertices.row(f[0]) +
                                 hits[size_t(i)].bary[1] * face.vertices.row(f[1]) +
                                 hits[size_t(i)].bary[2] * face.vertices.row(f[2]);
    EXPECT_LT((q - Eigen::Map<const Eigen::RowVector3f>(hits[size_t(i)].point)).norm(), 1e-3f);
  }
  // one at a time equals the parallel batch
  for (Index i = 0; i < 20; ++i) {
    const ClosestPoint one = scene.closest(P.row(i).data());
    EXPECT_EQ(one.face, hits[size_t(i)].face);
    EXPECT_EQ(one.distance, hits[size_t(i)].distance);
  }
  // nothing within a tiny search distance of a far point
  const float far[3] = {1e4f, 0, 0};
  EXPECT_EQ(scene.closest(far, 1.0f).face, -1);
}

/// Moller-Trumbore in double: the distance along d to triangle (a, b, c), or -1.
double rayTriangle(const Eigen::Vector3d& o, const Eigen::Vector3d& d, const Eigen::Vector3d& a,
                   const Eigen::Vector3d& b, const Eigen::Vector3d& c) {
  const Eigen::Vector3d e1 = b - a, e2 = c - a, pv = d.cross(e2);
  const double det = e1.dot(pv);
  if (std::abs(det) < 1e-14) return -1;
  const Eigen::Vector3d tv = o - a;
  const double u = tv.dot(pv) / det;
  if (u < 0 || u > 1) return -1;
  const Eigen::Vector3d qv = tv.cross(e1);
  const double v = d.dot(qv) / det;
  if (v < 0 || u + v > 1) return -1;
  return e2.dot(qv) / det;
}

TEST(Embree, RayPacketsMatchBruteForce) {
  const Mesh face = readPly(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral.ply");
  Device device;
  const TriangleScene scene(device, face.vertices, face.faces);
  Rng rng(11);
  const Index n = 301;  // not a multiple of the packet size
  Mat<float> O(n, 3), D(n, 3);
  for (Index i = 0; i < n; ++i) {
    // aimed at a point inside a random triangle (not at a vertex or an edge, where rounding decides)
    const Index f = Index(rng.next() % uint64_t(face.faces.rows()));
    double w[3] = {0.2 + rng.uniform(), 0.2 + rng.uniform(), 0.2 + rng.uniform()};
    const double sum = w[0] + w[1] + w[2];
    Eigen::Vector3d d(rng.normal(), rng.normal(), rng.normal());
    d.normalize();
    for (int k = 0; k < 3; ++k) {
      double target = 0;
      for (int c = 0; c < 3; ++c) target += w[c] / sum * face.vertices(face.faces(f, c), k);
      O(i, k) = float(target + 8 * d[k]);  // 8 mm off the surface, pointing back
      D(i, k) = float(-d[k]);
    }
  }
  const std::vector<RayHit> hits = scene.intersect(O, D, 0.0f, 1e6f);
  int hitCount = 0;
  for (Index i = 0; i < n; i += 3) {
    double best = -1;
    for (Index f = 0; f < face.faces.rows(); ++f) {
      const double t = rayTriangle(O.row(i).cast<double>().transpose(), D.row(i).cast<double>().transpose(),
                                   face.vertices.row(face.faces(f, 0)).cast<double>().transpose(),
                                   face.vertices.row(face.faces(f, 1)).cast<double>().transpose(),
                                   face.vertices.row(face.faces(f, 2)).cast<double>().transpose());
      if (t >= 0 && (best < 0 || t < best)) best = t;
    }
    if (best < 0) {
      EXPECT_EQ(hits[size_t(i)].face, -1) << "ray " << i;
      continue;
    }
    ++hitCount;
    ASSERT_GE(hits[size_t(i)].face, 0) << "ray " << i;
    EXPECT_NEAR(hits[size_t(i)].t, best, 1e-3) << "ray " << i;
    // the barycentric hit point lies on the ray at t
    const auto f = face.faces.row(hits[size_t(i)].face);
    const Eigen::RowVector3f q = hits[size_t(i)].bary[0] * face.vertices.row(f[0]) +
                                 hits[size_t(i)].bary[1] * face.vertices.row(f[1]) +
                                 hits[size_t(i)].bary[2] * face.vertices.row(f[2]);
    EXPECT_LT((q - (O.row(i) + hits[size_t(i)].t * D.row(i))).norm(), 1e-3f);
  }
  EXPECT_GT(hitCount, 50);
  // tfar limits the search: a ray whose first hit is beyond it reports none
  const std::vector<RayHit> near = scene.intersect(O, D, 0.0f, 1.0f);
  for (Index i = 0; i < n; ++i) {
    if (near[size_t(i)].face >= 0) {
      EXPECT_LE(near[size_t(i)].t, 1.0f);
    } else if (hits[size_t(i)].face >= 0) {
      EXPECT_GT(hits[size_t(i)].t, 1.0f);
    }
  }
  // a far limit per ray: the odd rays get the short one, the even the long one
  std::vector<float> far(static_cast<size_t>(n));
  for (Index i = 0; i < n; ++i) far[size_t(i)] = i % 2 ? 1.0f : 1e6f;
  const std::vector<RayHit> mixed = scene.intersect(O, D, 0.0f, far);
  std::vector<RayHit> serial(static_cast<size_t>(n));
  scene.intersectSerial(O.data(), D.data(), 0.0f, far.data(), size_t(n), serial.data());
  for (Index i = 0; i < n; ++i) {
    const RayHit& want = i % 2 ? near[size_t(i)] : hits[size_t(i)];
    EXPECT_EQ(mixed[size_t(i)].face, want.face) << "ray " << i;
    if (want.face >= 0) {
      EXPECT_EQ(mixed[size_t(i)].t, want.t) << "ray " << i;
    }
    EXPECT_EQ(serial[size_t(i)].face, mixed[size_t(i)].face) << "ray " << i;
    EXPECT_EQ(serial[size_t(i)].t, mixed[size_t(i)].t) << "ray " << i;
  }
  EXPECT_THROW(scene.intersect(O, D.topRows(3), 0.0f, 1.0f), ShapeError);
  EXPECT_THROW(scene.intersect(O, D, 2.0f, 1.0f), ValueError);
  EXPECT_THROW(scene.intersect(O, D, 0.0f, std::vector<float>(3, 1.0f)), ShapeError);
  far[7] = -1.0f;
  EXPECT_THROW(scene.intersect(O, D, 0.0f, far), ValueError);
}

TEST(Embree, RejectsEmptyAndBadMeshes) {
  Device device;
  Mat<float> V = Mat<float>::Zero(3, 3);
  Faces none(0, 3), bad(1, 3);
  bad << 0, 1, 5;
  EXPECT_THROW(TriangleScene(device, V, none), ShapeError);
  EXPECT_THROW(TriangleScene(device, V, bad), ShapeError);
}

}  // namespace
}  // namespace st::io::embree
