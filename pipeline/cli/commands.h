// The commands behind the `shape-transformer` executable: one function per
// subcommand, each taking parsed options. main.cpp only parses and dispatches.
// Errors are thrown as st::Error (the CLI prints one line and exits with 2).
// Only strings and numbers here, so that the flag tables (group_*.cpp) that
// fill these structs compile without the engine's headers; command_values.h
// has what the run* functions share.
#pragma once
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "pipeline/apps/fit_settings.h"

namespace st::pipeline {

struct InitOptions {
  std::string canonical, out, config;
  uint64_t seed = 0;
};
void runInit(const InitOptions& o);

struct EncodeOptions {
  std::string model, mesh, mask, out;
  std::string landmarks;  ///< sparse input: these vertices (IDS.txt)
  std::string topology;   ///< the mesh is in this topology (mapped onto the canonical by map-topology)
  long markers = 0, markerSeed = 0, points = 0, pointsSeed = 0;
  long chunk = 256;
};
void runEncode(const EncodeOptions& o);

struct DecodeOptions {
  std::string model, code, topology, out, blendweights, reference;
  std::string mask;                  ///< decode only these vertices (the faces among them are kept)
  bool holdStatic = false;           ///< --blendweights: the change held to the model's expression support
  double staticThreshold = 0;        ///< support at which a point moves freely (<= 0: the model's default)
  std::string localCode, localMask;  ///< a second code for the vertices of localMask
  std::string regions;               ///< per-region codes: CODE.json holds one code per region name
  bool perVertex = false;            ///< CODE.json holds one code per vertex ("0", "1", ...)
  long contextSize = 0;              ///< > 0: the paper's decoding in random groups of this size
  long contextSeed = 0;
  std::string contextMesh;           ///< decode against this mesh's vertices (one global code)
  long chunk = 256;
  double memoryBudgetMiB = 512;
};
void runDecode(const DecodeOptions& o);

struct MapTopologyOptions {
  std::string model, mesh, out;
  double maxDistance = -1;  ///< < 0: 10 % of the model's position_scale
};
void runMapTopology(const MapTopologyOptions& o);

struct FitCommandOptions {
  std::string model, target, topology, out, decoded, init = "encoder", regions, logJson;
  /// Disentangled models: the target's expression, held fixed; only the identity is fitted.
  std::string blendweights;
  bool perVertex = false;
  /// The fit's own settings (iterations, rates, prior, --points), bound to their flags.
  FitSettings fit;
  long chunk = 256;
};
void runFit(const FitCommandOptions& o);

/// Where batch commands write: DIR/<name>.<format>, each file atomically.
struct BatchOutput {
  std::string outDir, format = "ply";
  long inFlight = 0;
  long chunk = 256;
};

struct InterpolateOptions {
  std::string model, from, to, topology;
  long steps = 5;
  std::string part = "all";  ///< all, identity or expression (disentangled models)
  std::string mask;          ///< only these vertices change; the others keep --from
  BatchOutput output;
};
void runInterpolate(const InterpolateOptions& o);

struct SampleOptions {
  std::string model, topology;
  long count = 10, seed = 0;
  double scale = 1;
  std::string blendweights, expressionOf;  ///< disentangled: new identities with this expression
  BatchOutput output;
};
void runSample(const SampleOptions& o);

/// A performance (blend weights per frame, or a source actor's encoded frames)
/// onto target identities: every (target, frame) decoded.
struct RetargetOptions {
  std::string model, frames, sourceCodes, targets, topology;
  /// The targets' scans (comma-separated, one per target, in the topology's vertex order): each output is the
  /// scan plus the decoded change from the target code's own expression to the frame's.
  std::string scans;
  bool holdStatic = false;     ///< the change from each target's own expression held to the expression support
  double staticThreshold = 0;  ///< <= 0: the model's default
  BatchOutput output;
};
void runRetarget(const RetargetOptions& o);

struct MixOptions {
  std::string model, blockCodes, topology, out;
  long chunk = 256;
};
void runMix(const MixOptions& o);

struct DecodeBatchOptions {
  std::string model, codes, topology;
  BatchOutput output;
};
void runDecodeBatch(const DecodeBatchOptions& o);

struct CodeDistributionOptions {
  std::string model, manifest, split = "train", out;
  long limit = 1024;
};
void runCodeDistribution(const CodeDistributionOptions& o);

struct ExpressionSupportOptions {
  std::string model, manifest, split = "train", out;
  std::string map;  ///< PREFIX.ply / PREFIX.png: --hold-static's weight on the canonical, as a picture
};
/// Stores where a manifest's subjects' expressions move the canonical topology in a disentangled
/// model (io::Model::expressionSupport; train --disentangle does this itself from its store).
void runExpressionSupport(const ExpressionSupportOptions& o);

struct ExportOffsetsOptions {
  std::string model, code, uvMesh, out, compression = "zip", contextMesh;
  long resolution = 1024, gutter = 4, chunk = 256;
  double midlevel = 0;
  bool tiled = false, texelContext = false;
};
/// Decoded offsets rasterised over a UV layout (pipeline/export/displacement.h), decoded
/// against the canonical's vertices (or --context-mesh's, or the texels alone), in
/// the layout DCC tools read: PREFIX.<udim>.exr (R, G, B: the object-space offset),
/// PREFIX.disp.<udim>.exr (Y: the offset along the normal), both + midlevel,
/// PREFIX.mask.<udim>.exr (Y: coverage), and PREFIX.base.obj (the canonical surface with the UV mesh's UVs:
/// what the offsets are relative to). All files appear together or none.
void runExportOffsets(const ExportOffsetsOptions& o);

struct BakeCommandOptions {
  std::string base, dense, denseFaces, out, space = "tangent", compression = "zip", model, code, units = "mm";
  std::string tangentOrder = "tbn";  ///< tbn or tnb (Blender's Vector Displacement node)
  long resolution = 1024, gutter = 4, chunk = 256;
  double searchDistance = -1, midlevel = 0;
  bool tiled = false;
};
/// Displacement EXRs of a dense surface (a mesh, or decoded from a model) on a base mesh's UVs, by ray casting.
void runBake(const BakeCommandOptions& o);

struct EvaluateSurfaceOptions {
  std::string mesh, reference, referenceFaces, outPly, png, json, units = "mm";
  double searchDistance = -1, maxError = -1;
  long size = 1024;
};
/// Ray-tested distances between a (decoded) mesh and a reference of any topology, both ways.
void runEvaluateSurface(const EvaluateSurfaceOptions& o);

struct DisplaceOptions {
  std::string mesh, maps, out;
  long subdivide = 0;
  bool vector = false;
};
/// A mesh with UVs moved along its normals by the scalar map (bake's `disp` channel,
/// or export-offsets' PREFIX.disp.<udim>.exr), or with `vector` by the object-space
/// R, G, B of PREFIX.<udim>.exr; the header's midlevel is taken off first.
void runDisplace(const DisplaceOptions& o);

struct MaskOptions {
  std::string mesh, out, keep;  ///< keep: "x>0", "y<-20", "z>=5"... (model units)
};
void runMask(const MaskOptions& o);

}  // namespace st::pipeline
