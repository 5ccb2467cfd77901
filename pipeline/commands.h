// The commands behind the `shape-transformer` executable: one function per
// subcommand, each taking parsed options. main.cpp only parses and dispatches.
// Errors are thrown as st::Error (the CLI prints one line and exits with 2).
#pragma once
#include <cstdint>
#include <optional>
#include <string>

namespace st::pipeline {

struct InitOptions {
  std::string canonical, out, config;
  uint64_t seed = 0;
};
void runInit(const InitOptions& o);

struct EncodeOptions {
  std::string model, mesh, mask, out;
  long chunk = 256;
};
void runEncode(const EncodeOptions& o);

struct DecodeOptions {
  std::string model, code, topology, out, blendweights, reference;
  long chunk = 256;
  double memoryBudgetMiB = 512;
};
void runDecode(const DecodeOptions& o);

struct MapTopologyOptions {
  std::string model, mesh, out;
  double maxDistance = -1;  ///< < 0: 10 % of the model's position_scale
};
void runMapTopology(const MapTopologyOptions& o);

const char* version();

}  // namespace st::pipeline
