#include "io/embree/scene.h"

#include <tbb/parallel_for.h>

#include <cmath>

#include "model/errors.h"

namespace st::io::embree {

Device::Device() {
  device_ = rtcNewDevice(nullptr);
  if (!device_)
    throw ValueError("embree: cannot create a device (error " + std::to_string(rtcGetDeviceError(nullptr)) + ")");
  rtcSetDeviceErrorFunction(device_, &Device::onError, this);
}

Device::~Device() {
  if (device_) rtcReleaseDevice(device_);
}

void Device::onError(void* self, RTCError code, const char* message) {
  Device* d = static_cast<Device*>(self);
  std::lock_guard<std::mutex> lock(d->mutex_);  // queries run on many threads
  if (d->error_.empty()) d->error_ = "embree error " + std::to_string(int(code)) + ": " + (message ? message : "");
}

void Device::check(const char* what) const {
  std::lock_guard<std::mutex> lock(mutex_);
  if (error_.empty()) return;
  const std::string e = error_;
  error_.clear();
  throw ValueError(std::string(what) + ": " + e);
}

namespace {

inline float dot3(const float* a, const float* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

struct QueryState {
  const float* vertices;
  const uint32_t* indices;
  ClosestPoint* best;
};

bool queryCallback(RTCPointQueryFunctionArguments* args) {
  QueryState* q = static_cast<QueryState*>(args->userPtr);
  const uint32_t* t = q->indices + 3 * args->primID;
  const float p[3] = {args->query->x, args->query->y, args->query->z};
  float c[3], bary[3];
  closestPointOnTriangle(p, q->vertices + 3 * t[0], q->vertices + 3 * t[1], q->vertices + 3 * t[2], c, bary);
  const float d[3] = {c[0] - p[0], c[1] - p[1], c[2] - p[2]};
  const float dist = std::sqrt(dot3(d, d));
  if (dist < args->query->radius && (dist < q->best->distance || q->best->face < 0 ||
                                     (dist == q->best->distance && int32_t(args->primID) < q->best->face))) {
    args->query->radius = dist;
    ClosestPoint& b = *q->best;
    b.face = int32_t(args->primID);
    b.distance = dist;
    for (int k = 0; k < 3; ++k) {
      b.point[k] = c[k];
      b.bary[k] = bary[k];
    }
    return true;  // the query radius shrank
  }
  return false;
}

}  // namespace

void closestPointOnTriangle(const float p[3], const float a[3], const float b[3], const float c[3], float out[3],
                            float bary[3]) {
  auto sub = [](const float* x, const float* y, float* r) {
    for (int k = 0; k < 3; ++k) r[k] = x[k] - y[k];
  };
  auto set = [&](float u, float v, float w) {
    bary[0] = u;
    bary[1] = v;
    bary[2] = w;
    for (int k = 0; k < 3; ++k) out[k] = u * a[k] + v * b[k] + w * c[k];
  };
  float ab[3], ac[3], ap[3], bp[3], cp[3];
  sub(b, a, ab);
  sub(c, a, ac);
  sub(p, a, ap);
  const float d1 = dot3(ab, ap), d2 = dot3(ac, ap);
  if (d1 <= 0 && d2 <= 0) return set(1, 0, 0);
  sub(p, b, bp);
  const float d3 = dot3(ab, bp), d4 = dot3(ac, bp);
  if (d3 >= 0 && d4 <= d3) return set(0, 1, 0);
  const float vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) {
    const float v = d1 / (d1 - d3);
    return set(1 - v, v, 0);
  }
  sub(p, c, cp);
  const float d5 = dot3(ab, cp), d6 = dot3(ac, cp);
  if (d6 >= 0 && d5 <= d6) return set(0, 0, 1);
  const float vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) {
    const float w = d2 / (d2 - d6);
    return set(1 - w, 0, w);
  }
  const float va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
    const float w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
    return set(0, 1 - w, w);
  }
  const float denom = va + vb + vc;
  if (!(std::abs(denom) > 0)) {  // degenerate triangle: its first corner
    return set(1, 0, 0);
  }
  const float v = vb / denom, w = vc / denom;
  set(1 - v - w, v, w);
}

TriangleScene::TriangleScene(const Device& device, const Mat<float>& V, const Faces& F) : device_(device) {
  if (V.rows() < 3 || F.rows() < 1) throw ShapeError("embree scene: the mesh has no triangles");
  if (!V.allFinite()) throw ShapeError("embree scene: non-finite vertex positions");
  for (Index i = 0; i < F.size(); ++i)
    if (F.data()[i] < 0 || F.data()[i] >= V.rows()) throw ShapeError("embree scene: face index out of range");
  vertices_.assign(V.data(), V.data() + V.size());
  vertices_.resize(vertices_.size() + 4, 0.0f);  // padding for Embree's 16-byte loads
  indices_.assign(F.data(), F.data() + F.size());
  indices_.resize(indices_.size() + 4, 0u);
  scene_ = rtcNewScene(device_.get());
  device_.check("embree scene");
  rtcSetSceneFlags(scene_, RTC_SCENE_FLAG_ROBUST);
  rtcSetSceneBuildQuality(scene_, RTC_BUILD_QUALITY_HIGH);
  RTCGeometry g = rtcNewGeometry(device_.get(), RTC_GEOMETRY_TYPE_TRIANGLE);
  rtcSetSharedGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, vertices_.data(), 0, 3 * sizeof(float),
                             size_t(V.rows()));
  rtcSetSharedGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, indices_.data(), 0, 3 * sizeof(uint32_t),
                             size_t(F.rows()));
  rtcCommitGeometry(g);
  rtcAttachGeometry(scene_, g);
  rtcReleaseGeometry(g);
  rtcCommitScene(scene_);
  device_.check("embree scene");
}

TriangleScene::~TriangleScene() {
  if (scene_) rtcReleaseScene(scene_);
}

ClosestPoint TriangleScene::closest(const float p[3], float maxDistance) const {
  ClosestPoint best;
  QueryState state{vertices_.data(), indices_.data(), &best};
  RTCPointQuery q;
  q.x = p[0];
  q.y = p[1];
  q.z = p[2];
  q.time = 0;
  q.radius = maxDistance;
  RTCPointQueryContext ctx;
  rtcInitPointQueryContext(&ctx);
  rtcPointQuery(scene_, &q, &ctx, queryCallback, &state);
  return best;
}

std::vector<ClosestPoint> TriangleScene::closest(const Mat<float>& P, float maxDistance) const {
  if (P.cols() != 3) throw ShapeError("embree closest: points must be n x 3");
  std::vector<ClosestPoint> out(size_t(P.rows()));
  tbb::parallel_for(tbb::blocked_range<Index>(0, P.rows(), 256), [&](const tbb::blocked_range<Index>& r) {
    for (Index i = r.begin(); i < r.end(); ++i) out[size_t(i)] = closest(P.row(i).data(), maxDistance);
  });
  device_.check("embree closest");
  return out;
}

std::vector<RayHit> TriangleScene::intersect(const Mat<float>& O, const Mat<float>& D, float tnear,
                                             float tfar) const {
  if (!(tnear >= 0) || !(tfar >= tnear)) throw ValueError("embree intersect: need 0 <= tnear <= tfar");
  return intersect(O, D, tnear, std::vector<float>(size_t(O.rows()), tfar));
}

std::vector<RayHit> TriangleScene::intersect(const Mat<float>& O, const Mat<float>& D, float tnear,
                                             const std::vector<float>& tfar) const {
  if (O.cols() != 3 || D.cols() != 3 || O.rows() != D.rows())
    throw ShapeError("embree intersect: origins and directions must both be n x 3");
  if (tfar.size() != size_t(O.rows())) throw ShapeError("embree intersect: one tfar per ray is needed");
  if (!(tnear >= 0)) throw ValueError("embree intersect: need 0 <= tnear <= tfar");
  for (const float t : tfar)
    if (!(t >= tnear)) throw ValueError("embree intersect: need 0 <= tnear <= tfar");
  const size_t n = size_t(O.rows());
  std::vector<RayHit> out(n);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 256), [&](const tbb::blocked_range<size_t>& r) {
    intersectSerial(O.data() + 3 * r.begin(), D.data() + 3 * r.begin(), tnear, tfar.data() + r.begin(), r.size(),
                    out.data() + r.begin());
  });
  device_.check("embree intersect");
  return out;
}

void TriangleScene::intersectSerial(const float* O, const float* D, float tnear, const float* tfar, size_t n,
                                    RayHit* out) const {
  RTCIntersectContext ctx;
  for (size_t pk = 0; pk < n; pk += 16) {
    alignas(64) RTCRayHit16 rh;
    alignas(64) int valid[16];
    for (size_t k = 0; k < 16; ++k) {
      const size_t i = pk + k;
      valid[k] = i < n ? -1 : 0;
      const size_t j = i < n ? i : n - 1;
      rh.ray.org_x[k] = O[3 * j];
      rh.ray.org_y[k] = O[3 * j + 1];
      rh.ray.org_z[k] = O[3 * j + 2];
      rh.ray.dir_x[k] = D[3 * j];
      rh.ray.dir_y[k] = D[3 * j + 1];
      rh.ray.dir_z[k] = D[3 * j + 2];
      rh.ray.tnear[k] = tnear;
      rh.ray.tfar[k] = tfar[j];
      rh.ray.time[k] = 0;
      rh.ray.mask[k] = 0xFFFFFFFFu;
      rh.ray.id[k] = unsigned(k);
      rh.ray.flags[k] = 0;
      rh.hit.geomID[k] = RTC_INVALID_GEOMETRY_ID;
      rh.hit.primID[k] = RTC_INVALID_GEOMETRY_ID;
      rh.hit.instID[0][k] = RTC_INVALID_GEOMETRY_ID;
    }
    rtcInitIntersectContext(&ctx);
    rtcIntersect16(valid, scene_, &ctx, &rh);
    for (size_t k = 0; k < 16 && pk + k < n; ++k) {
      RayHit& h = out[pk + k];
      h = RayHit{};
      if (rh.hit.geomID[k] == RTC_INVALID_GEOMETRY_ID) continue;
      h.face = int32_t(rh.hit.primID[k]);
      const float u = rh.hit.u[k], v = rh.hit.v[k];  // Embree: p = (1 - u - v) v0 + u v1 + v v2
      h.bary[0] = 1.0f - u - v;
      h.bary[1] = u;
      h.bary[2] = v;
      h.t = rh.ray.tfar[k];
    }
  }
}

}  // namespace st::io::embree
