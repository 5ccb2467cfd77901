// The dataset store written by `prepare` and read by training: per-scan
// offsets to the canonical surface, on disk, read by positioned reads (pread)
// of just the rows asked for, never loaded or mapped whole: resident memory
// stays bounded whatever the store's size.
//
// Layout of STORE/ (a folder):
//   store.json            the header (below)
//   canonical.<t>.ply     topology t's canonical surface, original vertex order, with faces
//   permutation.<t>.i32   V_t int32 little-endian: row r of the store holds vertex perm[r]
//   offsets.f32           all scans' offsets, float32 little-endian: scan s occupies
//                         V_t x 3 floats from byte `offset` on, rows in permuted order,
//                         so a random decoder batch is one contiguous read
//
// store.json:
//   {"format": "shape-transformer-store/1", "units": "mm", "seed": S,
//    "normalisation": {"position_center": [x, y, z], "position_scale": s, "offset_scale": o},
//    "topologies": [{"name": t, "vertices": V, "faces": F, "canonical_checksum": "hex"}],
//    "scans": [{"path": ..., "subject": ..., "expression": ..., "split": "train",
//               "topology": index, "offset": byte offset, "checksum": "fnv1a64 hex",
//               "blendweights": {...}, "identity_coefficients": [...]}],
//    "offsets_bytes": total}
//
// The reader checks the header's fields and types, every scan's range against
// the size of offsets.f32, the permutations (each a permutation of 0..V-1) and
// the canonical meshes' vertex counts; verify() recomputes every checksum.
#pragma once
#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "io/atomic_file.h"
#include "io/mesh.h"

namespace st::io {

inline constexpr const char* kStoreFormat = "shape-transformer-store/1";

struct StoreTopology {
  std::string name;
  Index vertices = 0;
  Mesh canonical;                    ///< original vertex order, with faces
  std::vector<int32_t> permutation;  ///< store row -> vertex
  std::vector<int32_t> rowOf{};      ///< vertex -> store row (its inverse; set by DatasetStore)
};

struct StoreScan {
  std::string path, subject, expression, split = "train";
  int topology = 0;
  uint64_t offset = 0;    ///< byte offset in offsets.f32
  uint64_t checksum = 0;  ///< FNV-1a 64 of the scan's bytes
  std::vector<std::pair<std::string, double>> blendweights;
  std::vector<double> identityCoefficients;
};

struct StoreNormalisation {
  double positionCenter[3] = {0, 0, 0};
  double positionScale = 1, offsetScale = 1;
};

/// STORE/canonical.<t>.ply and STORE/permutation.<t>.i32.
std::string storeCanonicalFile(const std::string& dir, size_t topology);
std::string storePermutationFile(const std::string& dir, size_t topology);

/// FNV-1a, 64 bit.
uint64_t fnv1a64(const void* data, size_t bytes, uint64_t h = 0xcbf29ce484222325ull);

/// Writes STORE/store.json (atomically) for the given topologies and scans.
void writeStoreHeader(const std::string& dir, const std::string& units, uint64_t seed, const StoreNormalisation& norm,
                      const std::vector<StoreTopology>& topologies, const std::vector<StoreScan>& scans,
                      uint64_t offsetsBytes);

class DatasetStore {
 public:
  /// Opens and validates STORE/ (not the checksums: see verify()).
  explicit DatasetStore(const std::string& dir);

  const std::string& dir() const { return dir_; }
  const std::string& units() const { return units_; }
  uint64_t seed() const { return seed_; }
  const StoreNormalisation& normalisation() const { return norm_; }
  const std::vector<StoreTopology>& topologies() const { return topologies_; }
  const std::vector<StoreScan>& scans() const { return scans_; }
  /// FNV-1a 64 of store.json in hex: which store a checkpoint was trained on.
  const std::string& fingerprint() const { return fingerprint_; }

  /// Rows [begin, begin + count) of scan s (permuted order) as count x 3 offsets.
  Mat<float> offsets(size_t scan, Index begin, Index count) const;
  /// The same into dst (count * 3 floats). Thread-safe: positioned reads.
  void readRows(size_t scan, Index begin, Index count, float* dst) const;
  /// Offset bytes readRows (and offsets) returned since the store was opened, from every
  /// thread; verify()'s reads are not counted.
  uint64_t bytesRead() const { return bytesRead_.load(std::memory_order_relaxed); }
  /// The canonical positions of topology t in store (permuted) row order.
  Mat<float> canonicalRows(int topology) const;
  /// Recomputes every scan's checksum; throws FormatError naming the first bad scan.
  void verify() const;

 private:
  std::string dir_, units_, fingerprint_;
  uint64_t seed_ = 0;
  StoreNormalisation norm_;
  std::vector<StoreTopology> topologies_;
  std::vector<StoreScan> scans_;
  std::unique_ptr<PositionalFile> data_;
  mutable std::atomic<uint64_t> bytesRead_{0};
};

}  // namespace st::io
