// Small data sets for the pipeline tests: an ICT-bench sample and a second,
// subdivided topology on top of it.
#pragma once
#include <nlohmann/json.hpp>
#include <string>

#include "geometry/subdivision.h"
#include "io/atomic_file.h"
#include "io/manifest.h"
#include "io/ply.h"
#include "pipeline/data/prepare.h"
#include "pipeline/data/synth.h"

namespace st::pipeline::test {

/// synth ict into dir (meshes, DIR/manifest.json).
inline void synthIct(const std::string& dir, long count, long perSubject, long valCount, uint64_t seed) {
  SynthIctOptions s;
  s.out = dir;
  s.count = count;
  s.perSubject = perSubject;
  s.valCount = valCount;
  s.seed = seed;
  runSynthIct(s);
}

/// synth ict into DIR/ict, then prepare it into DIR/store (the train, baseline and applications fixtures).
inline void synthIctStore(const std::string& dir, long count, long perSubject, long valCount, uint64_t seed) {
  synthIct(dir + "/ict", count, perSubject, valCount, seed);
  PrepareOptions p;
  p.manifest = dir + "/ict/manifest.json";
  p.out = dir + "/store";
  runPrepare(p);
}

/// Adds topology "fine" to a synth ict folder: its first `scans` scans (the
/// training scans, so that the fine mean is the subdivided coarse mean and
/// lies on the main canonical surface) subdivided once by edge midpoints.
/// Returns the fine canonical.
inline io::Mesh addSubdividedTopology(const std::string& data, size_t scans) {
  const io::Manifest man = io::readManifest(data + "/manifest.json");
  const io::Mesh rest = io::readPly(data + "/neutral.ply");
  io::Mesh restFine;
  restFine.vertices = geometry::subdivideLinear(rest.vertices, rest.faces, rest.vertices.rows() + 1, &restFine.faces);
  io::writePly(data + "/neutral-fine.ply", restFine);
  nlohmann::json j = nlohmann::json::parse(io::readWholeFile(data + "/manifest.json"));
  j["topologies"]["fine"] = {{"canonical", "neutral-fine.ply"}};
  for (size_t i = 0; i < scans; ++i) {
    io::Mesh m;
    m.vertices =
        geometry::subdivideLinear(io::readPly(man.scans[i].resolved).vertices, rest.faces, rest.vertices.rows() + 1, nullptr);
    const std::string p = "scans/fine_" + std::to_string(i) + ".ply";
    io::writePly(data + "/" + p, m);
    nlohmann::json s = j["scans"][i];
    s["path"] = p;
    s["topology"] = "fine";
    j["scans"].push_back(s);
  }
  io::AtomicFile f(data + "/manifest.json");
  f.write(j.dump());
  f.commit();
  return restFine;
}

}  // namespace st::pipeline::test
