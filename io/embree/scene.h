// Embree wrappers: an RAII device (Embree's error callback becomes an
// exception at the call that caused it) and a triangle scene answering
// closest-point queries (rtcPointQuery) and ray queries (rtcIntersect16
// packets of 16 rays), one or many across TBB threads.
//
//   V  #V x 3 float positions      F  #F x 3 int32 triangles
//
// The scene copies V and F into padded buffers (Embree reads vertices with
// 16-byte loads) and is built with RTC_SCENE_FLAG_ROBUST.
#pragma once
#include <embree3/rtcore.h>

#include <limits>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "io/mesh.h"

namespace st::io::embree {

/// An Embree device; throws ValueError when it cannot be created (errors: see check()).
class Device {
 public:
  Device();
  ~Device();
  Device(const Device&) = delete;
  Device& operator=(const Device&) = delete;
  RTCDevice get() const { return device_; }
  /// Throws st::Error with Embree's message if a call since the last check failed.
  void check(const char* what) const;

 private:
  RTCDevice device_ = nullptr;
  mutable std::mutex mutex_;
  mutable std::string error_;
  static void onError(void* self, RTCError code, const char* message);
};

struct ClosestPoint {
  int32_t face = -1;          ///< -1: nothing within the search distance
  float bary[3] = {0, 0, 0};  ///< weights of the face's corners
  float distance = std::numeric_limits<float>::infinity();
  float point[3] = {0, 0, 0};
};

struct RayHit {
  int32_t face = -1;          ///< -1: no hit in [tnear, tfar]
  float bary[3] = {0, 0, 0};  ///< weights of the face's corners at the hit
  float t = std::numeric_limits<float>::infinity();  ///< distance along the (unit) direction
};

class TriangleScene {
 public:
  /// Throws ShapeError for an empty mesh or out-of-range indices.
  TriangleScene(const Device& device, const Mat<float>& V, const Faces& F);
  ~TriangleScene();
  TriangleScene(const TriangleScene&) = delete;
  TriangleScene& operator=(const TriangleScene&) = delete;

  /// The closest surface point to p within maxDistance.
  ClosestPoint closest(const float p[3], float maxDistance = std::numeric_limits<float>::infinity()) const;
  /// For every row of P (n x 3), in parallel.
  std::vector<ClosestPoint> closest(const Mat<float>& P,
                                    float maxDistance = std::numeric_limits<float>::infinity()) const;
  /// The first hit of every ray origin[i] + t dir[i], t in [tnear, tfar] (rows of
  /// n x 3 matrices; directions need not be unit, t is then in their units), in
  /// packets of 16 across threads. Both faces of a triangle are hit.
  std::vector<RayHit> intersect(const Mat<float>& origins, const Mat<float>& dirs, float tnear, float tfar) const;
  /// The same with a far limit per ray (tfar[i] >= tnear; a ray with tfar[i] == tnear can only
  /// hit at tnear): a second search bounded by a first one's hits costs little.
  std::vector<RayHit> intersect(const Mat<float>& origins, const Mat<float>& dirs, float tnear,
                                const std::vector<float>& tfar) const;
  /// n rays on the calling thread (row-major n x 3 origins and directions, n far
  /// limits), for callers that already run in parallel; errors surface at the
  /// device's next check().
  void intersectSerial(const float* origins, const float* dirs, float tnear, const float* tfar, size_t n,
                       RayHit* out) const;
  const Device& device() const { return device_; }

 private:
  const Device& device_;
  RTCScene scene_ = nullptr;
  std::vector<float> vertices_;    // padded
  std::vector<uint32_t> indices_;  // padded
};

/// Closest point to p on triangle (a, b, c), with barycentric weights (Ericson, RTCD 5.1.5).
void closestPointOnTriangle(const float p[3], const float a[3], const float b[3], const float c[3], float out[3],
                            float bary[3]);

}  // namespace st::io::embree
