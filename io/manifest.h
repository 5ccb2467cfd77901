// The scan manifest (DESIGN.md, "Manifest"):
//
//   {
//     "units": "mm",                                   optional, default "mm"
//     "topologies": {"face": {"canonical": "face_rest.ply"}},   optional
//     "generator": {...},                              optional, free-form (synth)
//     "scans": [                                       required, non-empty
//       {"path": "scans/0001.ply",                     required; relative to the
//                                                      manifest's folder, or absolute
//        "subject": "s017", "expression": "smile",     optional strings
//        "topology": "face",                           optional; a key of "topologies"
//        "split": "train",                             train | val | test (default train)
//        "blendweights": {"jawOpen": 0.3},             optional, finite numbers
//        "identity_coefficients": [0.1, ...]}          optional, finite numbers (synth)
//     ]
//   }
//
// A missing `topology` means the scan shares the first scan's vertex order
// (the topology named ""). The reader rejects, naming the entry: JSON errors,
// unknown keys, wrong types, unknown splits or topologies, non-finite numbers,
// the same file listed twice, and (when asked) files that do not exist.
// Vertex counts and coordinates are checked when the meshes are read (prepare).
#pragma once
#include <string>
#include <utility>
#include <vector>

namespace st::io {

struct ManifestScan {
  std::string path;      ///< as written in the manifest
  std::string resolved;  ///< absolute, or relative to the working directory
  std::string subject, expression, topology, split = "train";
  std::vector<std::pair<std::string, double>> blendweights;
  std::vector<double> identityCoefficients;
};

struct ManifestTopology {
  std::string name;
  std::string canonical;  ///< resolved path, or empty
};

struct Manifest {
  std::string file, units = "mm";
  std::vector<ManifestTopology> topologies;
  std::vector<ManifestScan> scans;
  /// -1 if unknown.
  int topologyIndex(const std::string& name) const;
};

Manifest parseManifest(const std::string& json, const std::string& path, bool checkFiles);
Manifest readManifest(const std::string& path, bool checkFiles = true);

}  // namespace st::io
