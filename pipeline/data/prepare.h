// `prepare`: a manifest of scans -> the dataset store (io/dataset_store.h).
//
//  1. the manifest is validated (io/manifest.h), every scan read once
//     (streamed, a few at a time) to check its vertex count against its
//     topology and to sum the training scans;
//  2. the canonical surface of each topology: the mean of its training scans
//     (`--canonical mean`, the default) or the topology's canonical mesh from
//     the manifest (`--canonical manifest`); faces come from that canonical
//     mesh, or else from the topology's first scan. The main topology (the
//     first scan's) defines the canonical surface; every other topology's
//     canonical positions are projected onto it (closest points, Embree), and
//     a topology farther than 10 % of position_scale is refused;
//  3. normalisation: position_center / position_scale from the main
//     topology's canonical bounding box (centre, half the largest side),
//     offset_scale the RMS of all training offsets;
//  4. each scan's offsets to its canonical, in a fixed random vertex order
//     per topology (seeded), streamed in manifest order into offsets.f32
//     through a TBB pipeline with bounded items in flight.
// The store is built in a temporary folder and renamed into place; a failed
// prepare leaves nothing behind. The same inputs and seed give the same bytes.
// Scans of a topology without training scans need `--canonical manifest`.
#pragma once
#include <cstdint>
#include <string>

#include "pipeline/report.h"

namespace st::pipeline {

struct PrepareOptions {
  std::string manifest, out, canonical = "mean";
  uint64_t seed = 0;
  Report report;  ///< progress and the summary line
};
void runPrepare(const PrepareOptions& o);

}  // namespace st::pipeline
