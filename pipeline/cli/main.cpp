// shape-transformer: the command-line tool. Parses options, calls one
// function per command (commands.h), turns errors into one line + exit 2.
#include <tbb/global_control.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <csignal>
#include <cstdio>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <functional>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <vector>

#include "model/errors.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/cli/commands.h"
#include "pipeline/data/prepare.h"
#include "pipeline/data/synth.h"
#include "pipeline/eval/evaluate.h"
#include "pipeline/train/distributed.h"
#include "pipeline/train/train.h"
#include "pipeline/version.h"

namespace {

using namespace st;

/// A flag with an empty metavar is a switch: it takes no value.
struct Flag {
  std::string name, metavar, help;
  bool required = false;
};

/// Ctrl-C during training: the first one stops after the step in progress
/// (and checkpoints), the second one kills.
std::atomic<bool> gStop{false};
extern "C" void onInterrupt(int) {
  gStop.store(true);
  std::signal(SIGINT, SIG_DFL);
}

struct Interrupted {};

struct Command {
  std::string name, summary, usage;
  std::vector<Flag> flags;
  std::function<void(const std::map<std::string, std::string>&)> run;
};

struct UsageError : Error {
  using Error::Error;
};

const std::vector<Flag> kCommonFlags = {
    {"--threads", "N", "worker threads (default: all cores)", false},
};

long toLong(const std::map<std::string, std::string>& a, const std::string& k, long def) {
  auto it = a.find(k);
  if (it == a.end()) return def;
  errno = 0;
  char* end = nullptr;
  const long v = std::strtol(it->second.c_str(), &end, 10);
  if (errno || end == it->second.c_str() || *end) throw UsageError(k + ": not an integer: '" + it->second + "'");
  return v;
}

double toDouble(const std::map<std::string, std::string>& a, const std::string& k, double def) {
  auto it = a.find(k);
  if (it == a.end()) return def;
  errno = 0;
  char* end = nullptr;
  const double v = std::strtod(it->second.c_str(), &end);
  if (errno || end == it->second.c_str() || *end) throw UsageError(k + ": not a number: '" + it->second + "'");
  return v;
}

std::string get(const std::map<std::string, std::string>& a, const std::string& k) {
  auto it = a.find(k);
  return it == a.end() ? std::string() : it->second;
}

/// --hold-static and --static-threshold (decode, retarget): a threshold is positive and needs the flag.
void holdStaticOptions(const std::map<std::string, std::string>& a, bool& hold, double& threshold) {
  hold = a.count("--hold-static") > 0;
  threshold = 0;
  if (!a.count("--static-threshold")) return;
  if (!hold) throw UsageError("--static-threshold is for --hold-static");
  threshold = toDouble(a, "--static-threshold", 0);
  if (!(threshold > 0) || !std::isfinite(threshold))
    throw UsageError("--static-threshold: must be positive, not '" + get(a, "--static-threshold") + "'");
}

std::vector<Command> commands() {
  std::vector<Command> c;
  c.push_back({"init",
               "a freshly initialised model for a canonical surface",
               "init --canonical MESH --out M.safetensors [--config C.json] [--seed S]",
               {{"--canonical", "MESH", "canonical surface (triangulated PLY; its faces are kept)", true},
                {"--out", "M.safetensors", "model file to write", true},
                {"--config", "C.json", "architecture/normalisation overrides (MODEL-SPEC.md keys)", false},
                {"--seed", "S", "initialisation seed (default 0)", false}},
               [](const auto& a) {
                 pipeline::InitOptions o;
                 o.canonical = get(a, "--canonical");
                 o.out = get(a, "--out");
                 o.config = get(a, "--config");
                 const long s = toLong(a, "--seed", 0);
                 if (s < 0) throw UsageError("--seed must be non-negative");
                 o.seed = uint64_t(s);
                 pipeline::runInit(o);
               }});
  c.push_back({"encode",
               "mesh (complete, partial, sparse, or another topology) -> shape code",
               "encode --model M --mesh MESH --out CODE.json [--mask IDS.txt] [--landmarks IDS.txt | --markers N] "
               "[--points N] [--topology MAPPED.ply]",
               {{"--model", "M", "model file", true},
                {"--mesh", "MESH", "mesh in the canonical topology (or in --topology's); disentangled models: "
                                   "A.ply,B.ply,... of one subject pool the identity (their mean; the expression "
                                   "part is the first's)", true},
                {"--out", "CODE.json", "code file to write", true},
                {"--mask", "IDS.txt", "partial input: only these vertex indices (one per line) are seen", false},
                {"--landmarks", "IDS.txt", "sparse input: exactly these vertices, e.g. data/ict-face/landmarks68.txt",
                 false},
                {"--markers", "N", "sparse input: N dart-thrown markers on the canonical surface (inside --mask)", false},
                {"--marker-seed", "S", "seed of the marker layout (default 0)", false},
                {"--points", "N", "a random subset of N of the selected points", false},
                {"--points-seed", "S", "seed of that subset (default 0)", false},
                {"--topology", "MAPPED.ply",
                 "the mesh is in this topology, mapped onto the canonical surface by map-topology", false},
                {"--chunk", "N", "tokens per tile (default 256); the result does not depend on it", false}},
               [](const auto& a) {
                 pipeline::EncodeOptions o;
                 o.model = get(a, "--model");
                 o.mesh = get(a, "--mesh");
                 o.mask = get(a, "--mask");
                 o.out = get(a, "--out");
                 o.landmarks = get(a, "--landmarks");
                 o.topology = get(a, "--topology");
                 o.markers = toLong(a, "--markers", 0);
                 o.markerSeed = toLong(a, "--marker-seed", 0);
                 o.points = toLong(a, "--points", 0);
                 o.pointsSeed = toLong(a, "--points-seed", 0);
                 o.chunk = toLong(a, "--chunk", 256);
                 pipeline::runEncode(o);
               }});
  c.push_back({"decode",
               "shape code -> mesh on any topology",
               "decode --model M --code CODE.json --topology MESH --out OUT.ply [--mask IDS.txt] [--context-size N | "
               "--context-mesh MESH] "
               "[--local-code B.json --local-mask IDS.txt | --regions R.json | --per-vertex] [--blendweights W.json "
               "[--hold-static]] [--reference MESH]",
               {{"--model", "M", "model file", true},
                {"--code", "CODE.json", "code file ({\"code\": [...]}; per region / vertex: {\"codes\": {...}})", true},
                {"--topology", "MESH", "its vertices are the canonical positions to decode; its faces are kept", true},
                {"--out", "OUT.ply", "decoded mesh to write", true},
                {"--mask", "IDS.txt", "decode only these vertices (the context is then this subset)", false},
                {"--context-size", "N",
                 "decode in random groups of N points, each its own context (the paper's chunked decoding; default: "
                 "the whole set, exact)",
                 false},
                {"--context-seed", "S", "seed of those groups (default 0)", false},
                {"--context-mesh", "MESH",
                 "decode against this mesh's vertices instead (e.g. the full topology for a --mask crop): every "
                 "point gets the offset it has in that set (global codes only)",
                 false},
                {"--local-code", "B.json", "a second code for the vertices of --local-mask", false},
                {"--local-mask", "IDS.txt", "the vertices that use --local-code", false},
                {"--regions", "R.json", "per-region codes ({\"regions\": {name: [ids]}}, as fit --regions wrote them)",
                 false},
                {"--per-vertex", "", "CODE.json holds one code per vertex (as fit --per-vertex wrote it)", false},
                {"--chunk", "N", "tokens per tile (default 256); the exact full-context result for any N", false},
                {"--memory-budget", "MIB",
                 "keep block inputs in memory up to this size, else recompute them (default 512)", false},
                {"--blendweights", "W.json", "expression blend weights (disentangled models only)", false},
                {"--hold-static", "",
                 "with --blendweights: scale the change from the code's own expression by the model's expression "
                 "support, so what no training expression moved stays where it was",
                 false},
                {"--static-threshold", "T",
                 "--hold-static: support (model units) from which a point moves freely (default 1e-3 position_scale)",
                 false},
                {"--reference", "MESH", "print the per-vertex error against this mesh (same vertex count)", false}},
               [](const auto& a) {
                 pipeline::DecodeOptions o;
                 holdStaticOptions(a, o.holdStatic, o.staticThreshold);
                 o.model = get(a, "--model");
                 o.code = get(a, "--code");
                 o.topology = get(a, "--topology");
                 o.out = get(a, "--out");
                 o.blendweights = get(a, "--blendweights");
                 o.reference = get(a, "--reference");
                 o.mask = get(a, "--mask");
                 o.localCode = get(a, "--local-code");
                 o.localMask = get(a, "--local-mask");
                 o.regions = get(a, "--regions");
                 o.perVertex = a.count("--per-vertex") > 0;
                 o.contextSize = toLong(a, "--context-size", 0);
                 o.contextSeed = toLong(a, "--context-seed", 0);
                 o.contextMesh = get(a, "--context-mesh");
                 o.chunk = toLong(a, "--chunk", 256);
                 o.memoryBudgetMiB = toDouble(a, "--memory-budget", 512);
                 pipeline::runDecode(o);
               }});
  c.push_back({"fit",
               "optimise a code (global, per region or per vertex) against a target mesh, through the decoder",
               "fit --model M --target MESH[,MESH...] --out CODE.json [--decoded OUT.ply] [--iterations N] "
               "[--per-vertex | --regions R.json] [--init encoder|zero|CODE.json] [--blendweights W.json] [--topology MESH]",
               {{"--model", "M", "model file", true},
                {"--target", "MESH", "the target, in the canonical topology (or --topology's); A1,A2,...: scans of "
                                     "one subject, one identity (with as many --blendweights)", true},
                {"--out", "CODE.json", "the fitted code(s)", true},
                {"--decoded", "OUT.ply", "the decoded fit", false},
                {"--topology", "MESH", "the target's topology mapped onto the canonical (map-topology)", false},
                {"--init", "FROM", "start from the encoder's code (default), zero, or a code file", false},
                {"--iterations", "N", "Adam iterations per stage (default 300)", false},
                {"--time-limit", "SECONDS", "stop after this long (default: none)", false},
                {"--tolerance", "T", "stop when 20 iterations improve the loss by less than T (default 1e-4)", false},
                {"--lr", "RATE", "Adam step on the global code (default 0.03)", false},
                {"--local-lr", "RATE", "Adam step on per-region / per-vertex codes (default 0.1)", false},
                {"--local-prior", "W", "pull per-region / per-vertex codes toward the global fit: W x mean "
                                       "|code - global|^2 is added to the loss (default 0)", false},
                {"--regions", "R.json", "then one code per region ({\"regions\": {name: [vertex ids]}})", false},
                {"--per-vertex", "", "then one code per vertex", false},
                {"--blendweights", "W.json", "disentangled models: the target's expression; fit the identity only "
                                             "(W1,W2,...: one per --target scan)",
                 false},
                {"--points", "N", "fit the global code on a random subset of N vertices, its own context "
                                  "(default 4096; 0: all)", false},
                {"--points-seed", "S", "seed of that subset (default 0)", false},
                {"--log-json", "FILE", "one JSON line per iteration: stage, iteration, mean_error", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::FitCommandOptions o;
                 o.model = get(a, "--model");
                 o.target = get(a, "--target");
                 o.out = get(a, "--out");
                 o.decoded = get(a, "--decoded");
                 o.topology = get(a, "--topology");
                 if (a.count("--init")) o.init = get(a, "--init");
                 o.iterations = toLong(a, "--iterations", 300);
                 o.timeLimit = toDouble(a, "--time-limit", 0);
                 o.tolerance = toDouble(a, "--tolerance", 1e-4);
                 o.learningRate = toDouble(a, "--lr", 0.03);
                 o.localLearningRate = toDouble(a, "--local-lr", 0.1);
                 o.localPrior = toDouble(a, "--local-prior", 0);
                 o.regions = get(a, "--regions");
                 o.perVertex = a.count("--per-vertex") > 0;
                 o.blendweights = get(a, "--blendweights");
                 o.logJson = get(a, "--log-json");
                 o.points = toLong(a, "--points", 4096);
                 o.pointsSeed = toLong(a, "--points-seed", 0);
                 o.chunk = toLong(a, "--chunk", 256);
                 pipeline::runFit(o);
               }});
  c.push_back({"interpolate",
               "K meshes between two codes (first = A, last = B)",
               "interpolate --model M --from A.json --to B.json --steps K --topology MESH --out-dir DIR [--format ply|obj]",
               {{"--model", "M", "model file", true},
                {"--from", "A.json", "first code", true},
                {"--to", "B.json", "last code", true},
                {"--steps", "K", "meshes, both ends included (>= 2)", true},
                {"--topology", "MESH", "canonical positions to decode; faces kept", true},
                {"--out-dir", "DIR", "DIR/interp_000.ply ... and DIR/codes.json", true},
                {"--part", "P", "all (default), identity or expression: only that part moves (disentangled models)",
                 false},
                {"--mask", "IDS.txt", "only these vertices change; the others keep --from (local codes)", false},
                {"--format", "EXT", "ply (default) or obj", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::InterpolateOptions o;
                 if (a.count("--part")) o.part = get(a, "--part");
                 o.mask = get(a, "--mask");
                 o.model = get(a, "--model");
                 o.from = get(a, "--from");
                 o.to = get(a, "--to");
                 o.steps = toLong(a, "--steps", 5);
                 o.topology = get(a, "--topology");
                 o.output.outDir = get(a, "--out-dir");
                 if (a.count("--format")) o.output.format = get(a, "--format");
                 o.output.chunk = toLong(a, "--chunk", 256);
                 pipeline::runInterpolate(o);
               }});
  c.push_back({"sample",
               "new shapes from the Gaussian of the training codes (stored in the model by train)",
               "sample --model M --count K --seed S --topology MESH --out-dir DIR [--scale T] [--format ply|obj]",
               {{"--model", "M", "model file (with a code distribution)", true},
                {"--count", "K", "shapes to draw", true},
                {"--seed", "S", "seed (default 0)", false},
                {"--scale", "T", "scale of the deviation from the mean code (default 1)", false},
                {"--topology", "MESH", "canonical positions to decode; faces kept", true},
                {"--out-dir", "DIR", "DIR/sample_000.ply ... and DIR/codes.json", true},
                {"--blendweights", "W.json", "disentangled models: new identities, all with this expression", false},
                {"--expression-of", "CODE.json", "disentangled models: ... or with this code's expression part", false},
                {"--format", "EXT", "ply (default) or obj", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::SampleOptions o;
                 o.blendweights = get(a, "--blendweights");
                 o.expressionOf = get(a, "--expression-of");
                 o.model = get(a, "--model");
                 o.count = toLong(a, "--count", 10);
                 o.seed = toLong(a, "--seed", 0);
                 o.scale = toDouble(a, "--scale", 1);
                 o.topology = get(a, "--topology");
                 o.output.outDir = get(a, "--out-dir");
                 if (a.count("--format")) o.output.format = get(a, "--format");
                 o.output.chunk = toLong(a, "--chunk", 256);
                 pipeline::runSample(o);
               }});
  c.push_back({"retarget",
               "a performance onto other identities (disentangled models): every target x frame decoded",
               "retarget --model M (--frames F.json | --source-codes C.json) --targets A.json,B.json --topology MESH "
               "--out-dir DIR [--scans A.ply,B.ply] [--hold-static [--static-threshold T]]",
               {{"--model", "M", "a disentangled model (train --disentangle)", true},
                {"--frames", "F.json", "{\"frames\": {\"name\": {\"blendshape\": weight, ...}, ...}}", false},
                {"--source-codes", "C.json", "... or the source actor's encoded frames ({\"codes\": {name: [...]}})",
                 false},
                {"--targets", "A.json,...", "the target identities: codes from encode (their identity parts)", true},
                {"--topology", "MESH", "canonical positions to decode; faces kept", true},
                {"--out-dir", "DIR", "DIR/<target>_<frame>.ply ... and DIR/codes.json", true},
                {"--scans", "A.ply,...",
                 "the targets' scans (one per target, the topology's vertex order): write each scan plus the decoded "
                 "change from the target code's expression to the frame's",
                 false},
                {"--hold-static", "",
                 "scale the change from each target's own expression by the model's expression support, so what no "
                 "training expression moved stays where it was",
                 false},
                {"--static-threshold", "T",
                 "--hold-static: support (model units) from which a point moves freely (default 1e-3 position_scale)",
                 false},
                {"--format", "EXT", "ply (default) or obj", false},
                {"--in-flight", "N", "meshes decoded at once (default: the thread count)", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::RetargetOptions o;
                 holdStaticOptions(a, o.holdStatic, o.staticThreshold);
                 o.model = get(a, "--model");
                 o.frames = get(a, "--frames");
                 o.sourceCodes = get(a, "--source-codes");
                 o.targets = get(a, "--targets");
                 o.scans = get(a, "--scans");
                 o.topology = get(a, "--topology");
                 o.output.outDir = get(a, "--out-dir");
                 if (a.count("--format")) o.output.format = get(a, "--format");
                 o.output.inFlight = toLong(a, "--in-flight", 0);
                 o.output.chunk = toLong(a, "--chunk", 256);
                 pipeline::runRetarget(o);
               }});
  c.push_back({"mix",
               "style mixing: one code per decoder block",
               "mix --model M --block-codes A.json,B.json,... --topology MESH --out OUT.ply",
               {{"--model", "M", "model file", true},
                {"--block-codes", "LIST", "comma-separated code files, one per decoder block (first = block 0)", true},
                {"--topology", "MESH", "canonical positions to decode; faces kept", true},
                {"--out", "OUT.ply", "decoded mesh", true},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::MixOptions o;
                 o.model = get(a, "--model");
                 o.blockCodes = get(a, "--block-codes");
                 o.topology = get(a, "--topology");
                 o.out = get(a, "--out");
                 o.chunk = toLong(a, "--chunk", 256);
                 pipeline::runMix(o);
               }});
  c.push_back({"decode-batch",
               "many codes x one topology -> one mesh per code (a TBB flow graph, ordered output)",
               "decode-batch --model M --codes CODES.json --topology MESH --out-dir DIR [--format ply|obj] [--in-flight N]",
               {{"--model", "M", "model file", true},
                {"--codes", "CODES.json", "{\"codes\": {name: [...], ...}} -> DIR/name.ply", true},
                {"--topology", "MESH", "canonical positions to decode; faces kept", true},
                {"--out-dir", "DIR", "output folder (created)", true},
                {"--format", "EXT", "ply (default) or obj", false},
                {"--in-flight", "N", "meshes in flight, bounds memory (default 2 x threads)", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::DecodeBatchOptions o;
                 o.model = get(a, "--model");
                 o.codes = get(a, "--codes");
                 o.topology = get(a, "--topology");
                 o.output.outDir = get(a, "--out-dir");
                 if (a.count("--format")) o.output.format = get(a, "--format");
                 o.output.inFlight = toLong(a, "--in-flight", 0);
                 o.output.chunk = toLong(a, "--chunk", 256);
                 pipeline::runDecodeBatch(o);
               }});
  c.push_back({"code-distribution",
               "store the Gaussian of a manifest's codes in a model (for sample; train does this itself)",
               "code-distribution --model M --manifest F [--split NAME] [--limit N] [--out M2]",
               {{"--model", "M", "model file", true},
                {"--manifest", "F", "the scans to encode (canonical topology)", true},
                {"--split", "NAME", "train (default), val, test or all", false},
                {"--limit", "N", "at most N scans, evenly spread (default 1024)", false},
                {"--out", "M2", "write the model here (default: replace M)", false}},
               [](const auto& a) {
                 pipeline::CodeDistributionOptions o;
                 o.model = get(a, "--model");
                 o.manifest = get(a, "--manifest");
                 if (a.count("--split")) o.split = get(a, "--split");
                 o.limit = toLong(a, "--limit", 1024);
                 o.out = get(a, "--out");
                 pipeline::runCodeDistribution(o);
               }});
  c.push_back({"expression-support",
               "store where a manifest's subjects' expressions move the surface in a disentangled model (for "
               "--hold-static; train --disentangle does this itself)",
               "expression-support --model M --manifest F [--split NAME] [--out M2] [--map PREFIX]",
               {{"--model", "M", "a disentangled model file", true},
                {"--manifest", "F", "scans with subjects, in the canonical topology (two or more per subject)", true},
                {"--split", "NAME", "train (default), val, test or all", false},
                {"--out", "M2", "write the model here (default: replace M)", false},
                {"--map", "PREFIX",
                 "also write --hold-static's weight per vertex as PREFIX.ply (coloured canonical), PREFIX.png (front) and "
                 "PREFIX.back.png",
                 false}},
               [](const auto& a) {
                 pipeline::ExpressionSupportOptions o;
                 o.model = get(a, "--model");
                 o.manifest = get(a, "--manifest");
                 if (a.count("--split")) o.split = get(a, "--split");
                 o.out = get(a, "--out");
                 o.map = get(a, "--map");
                 pipeline::runExpressionSupport(o);
               }});
  c.push_back({"export-offsets",
               "decoded offsets rasterised over a UV layout as displacement EXRs (PREFIX.<udim>.exr, no rays)",
               "export-offsets --model M --code CODE.json [--uv-mesh MESH] --out PREFIX [--resolution R] [--gutter G] "
               "[--midlevel M] [--context-mesh MESH | --texel-context] [--compression zip|piz] [--tiled]",
               {{"--model", "M", "model file", true},
                {"--code", "CODE.json", "the shape code to decode", true},
                {"--uv-mesh", "MESH",
                 "the canonical topology with UVs (e.g. data/ict-face/neutral_uv.obj; default: the model's own UVs)",
                 false},
                {"--out", "PREFIX",
                 "writes PREFIX.<udim>.exr (R, G, B: the offset), PREFIX.disp.<udim>.exr (Y: along the normal) and "
                 "PREFIX.mask.<udim>.exr (Y: coverage) for every UDIM tile the layout touches, and PREFIX.base.obj "
                 "(the surface they displace)",
                 true},
                {"--midlevel", "M", "added to every stored value, for hosts that clamp negatives (default 0)", false},
                {"--context-mesh", "MESH",
                 "decode the texels against these canonical points (default: the canonical's vertices)", false},
                {"--texel-context", "", "decode the texels as their own set (no context)", false},
                {"--resolution", "R", "texels per tile side (default 1024)", false},
                {"--gutter", "G", "rings of gutter padding (default 4)", false},
                {"--compression", "zip|piz", "lossless EXR compression (default zip)", false},
                {"--tiled", "", "tiled instead of scanline EXR", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::ExportOffsetsOptions o;
                 o.model = get(a, "--model");
                 o.code = get(a, "--code");
                 o.uvMesh = get(a, "--uv-mesh");
                 o.out = get(a, "--out");
                 o.resolution = toLong(a, "--resolution", 1024);
                 o.gutter = toLong(a, "--gutter", 4);
                 if (a.count("--compression")) o.compression = get(a, "--compression");
                 o.tiled = a.count("--tiled") > 0;
                 o.chunk = toLong(a, "--chunk", 256);
                 o.midlevel = toDouble(a, "--midlevel", 0.0);
                 if (a.count("--context-mesh")) o.contextMesh = get(a, "--context-mesh");
                 o.texelContext = a.count("--texel-context") > 0;
                 pipeline::runExportOffsets(o);
               }});
  c.push_back({"bake",
               "displacement EXRs of a dense surface on a base mesh's UVs, by Embree ray casting (PREFIX.<udim>.exr)",
               "bake --base LOW.obj --dense HIGH.ply --out PREFIX [--resolution R] [--search-distance D] "
               "[--space tangent|object [--tangent-order tbn|tnb]] [--midlevel M] [--model M --code CODE.json]",
               {{"--base", "LOW.obj", "the base mesh with UVs (per corner or per vertex)", true},
                {"--dense", "HIGH.ply", "the dense surface (any topology); with --model: the topology to decode", true},
                {"--dense-faces", "MESH", "faces for a vertices-only --dense (same vertex count)", false},
                {"--out", "PREFIX", "writes PREFIX.<udim>.exr for every UDIM tile of the base's layout", true},
                {"--resolution", "R", "texels per tile side (default 1024)", false},
                {"--search-distance", "D", "ray length each way (default 5 % of the base's bounding-box diagonal)",
                 false},
                {"--space", "SPACE", "vector displacement in tangent (default) or object space", false},
                {"--tangent-order", "tbn|tnb",
                 "tangent space's channel order: R, G, B = T, B, N (default) or T, N, B (Blender's Vector "
                 "Displacement node)",
                 false},
                {"--midlevel", "M", "added to every stored R, G, B and disp value, for hosts that clamp negatives "
                                    "(default 0)", false},
                {"--gutter", "G", "rings of gutter padding (default 4)", false},
                {"--compression", "zip|piz", "lossless EXR compression (default zip)", false},
                {"--tiled", "", "tiled instead of scanline EXR", false},
                {"--model", "M", "decode the dense surface from this model ...", false},
                {"--code", "CODE.json", "... and this code, at --dense's vertices", false},
                {"--units", "U", "units attribute for a mesh --dense (default mm)", false},
                {"--chunk", "N", "tokens per tile when decoding (default 256)", false}},
               [](const auto& a) {
                 pipeline::BakeCommandOptions o;
                 o.base = get(a, "--base");
                 o.dense = get(a, "--dense");
                 o.denseFaces = get(a, "--dense-faces");
                 o.out = get(a, "--out");
                 o.resolution = toLong(a, "--resolution", 1024);
                 o.searchDistance = toDouble(a, "--search-distance", -1);
                 o.midlevel = toDouble(a, "--midlevel", 0.0);
                 if (a.count("--space")) o.space = get(a, "--space");
                 if (a.count("--tangent-order")) o.tangentOrder = get(a, "--tangent-order");
                 o.gutter = toLong(a, "--gutter", 4);
                 if (a.count("--compression")) o.compression = get(a, "--compression");
                 o.tiled = a.count("--tiled") > 0;
                 o.model = get(a, "--model");
                 o.code = get(a, "--code");
                 if (a.count("--units")) o.units = get(a, "--units");
                 o.chunk = toLong(a, "--chunk", 256);
                 pipeline::runBake(o);
               }});
  c.push_back({"evaluate-surface",
               "ray-tested distances between a mesh and a reference of any topology, both ways; error map PLY/PNG",
               "evaluate-surface --mesh DECODED.ply --reference SCAN.ply [--search-distance D] [--out-ply ERR.ply] "
               "[--png ERR.png] [--json OUT] [--max-error E]",
               {{"--mesh", "MESH", "the mesh to test (e.g. a decode)", true},
                {"--reference", "SCAN", "the reference surface, any topology", true},
                {"--reference-faces", "MESH", "faces for a vertices-only reference (same vertex count)", false},
                {"--search-distance", "D", "ray length each way (default 5 % of the mesh's bounding-box diagonal)",
                 false},
                {"--out-ply", "ERR.ply", "the mesh with per-vertex error colours", false},
                {"--png", "ERR.png", "a rendered front view of the error map with a colour bar", false},
                {"--size", "W", "PNG width in pixels (default 1024; height 3/4 of it)", false},
                {"--max-error", "E", "the top of the colour scale (default: the p95 error)", false},
                {"--json", "OUT", "the statistics as JSON", false},
                {"--units", "U", "units to print (default mm)", false}},
               [](const auto& a) {
                 pipeline::EvaluateSurfaceOptions o;
                 o.mesh = get(a, "--mesh");
                 o.reference = get(a, "--reference");
                 o.referenceFaces = get(a, "--reference-faces");
                 o.searchDistance = toDouble(a, "--search-distance", -1);
                 o.outPly = get(a, "--out-ply");
                 o.png = get(a, "--png");
                 o.size = toLong(a, "--size", 1024);
                 o.maxError = toDouble(a, "--max-error", -1);
                 o.json = get(a, "--json");
                 if (a.count("--units")) o.units = get(a, "--units");
                 pipeline::runEvaluateSurface(o);
               }});
  c.push_back({"displace",
               "a mesh with UVs moved by displacement maps: along its normals by the scalar map, or by the "
               "object-space vector (checks a bake or an export)",
               "displace --mesh MESH --maps PREFIX --out OUT.ply [--subdivide N | --vector]",
               {{"--mesh", "MESH", "the base mesh with UVs (the one the maps were baked on)", true},
                {"--maps", "PREFIX", "reads PREFIX.<udim>.exr (bake's or export-offsets' output)", true},
                {"--out", "OUT.ply", "the displaced mesh", true},
                {"--subdivide", "N", "first split every triangle into 4, N times, along the base's interpolated "
                                     "normals (as bake casts its rays; default 0)", false},
                {"--vector", "",
                 "move each vertex by R, G, B (object space: export-offsets' map, bake --space object) instead of "
                 "along its normal",
                 false}},
               [](const auto& a) {
                 pipeline::DisplaceOptions o;
                 o.mesh = get(a, "--mesh");
                 o.maps = get(a, "--maps");
                 o.out = get(a, "--out");
                 o.subdivide = toLong(a, "--subdivide", 0);
                 o.vector = a.count("--vector") > 0;
                 pipeline::runDisplace(o);
               }});
  c.push_back({"mask",
               "vertex indices of a mesh inside a box of half-spaces (for --mask, --local-mask, crops)",
               "mask --mesh MESH --keep \"x>0,y<20\" --out IDS.txt",
               {{"--mesh", "MESH", "the mesh (e.g. the canonical)", true},
                {"--keep", "CONDS", "comma-separated AXIS OP VALUE conditions, all must hold (x>0, z<=-12.5)", true},
                {"--out", "IDS.txt", "one vertex index per line", true}},
               [](const auto& a) {
                 pipeline::MaskOptions o;
                 o.mesh = get(a, "--mesh");
                 o.keep = get(a, "--keep");
                 o.out = get(a, "--out");
                 pipeline::runMask(o);
               }});
  c.push_back({"map-topology",
               "project a mesh of another topology onto the model's canonical surface",
               "map-topology --model M --mesh MESH --out MAPPED.ply [--max-distance D]",
               {{"--model", "M", "model file (its canonical surface)", true},
                {"--mesh", "MESH", "a mesh aligned with the canonical, in any topology", true},
                {"--out", "MAPPED.ply", "the mesh with its vertices moved to their closest canonical points", true},
                {"--max-distance", "D", "refuse vertices farther than D (default: 10% of position_scale)", false}},
               [](const auto& a) {
                 pipeline::MapTopologyOptions o;
                 o.model = get(a, "--model");
                 o.mesh = get(a, "--mesh");
                 o.out = get(a, "--out");
                 o.maxDistance = toDouble(a, "--max-distance", -1);
                 pipeline::runMapTopology(o);
               }});
  c.push_back({"train",
               "train a model on a dataset store (the TBB training graph)",
               "train --data STORE --out M.safetensors [--config C.json] [--steps N] [--time-limit SECONDS] [--seed S] "
               "[--checkpoint-dir D] [--resume] [--log-json FILE] ...",
               {{"--data", "STORE", "the dataset store written by prepare", true},
                {"--out", "M.safetensors", "the trained model (and M.curves.svg beside it)", true},
                {"--config", "C.json", "model architecture (MODEL-SPEC keys; default w 64, 4 + 4 blocks, code 64)", false},
                {"--init", "M.safetensors", "start from this model's weights (fine-tuning; same canonical surface)",
                 false},
                {"--steps", "N", "training steps (default 2000)", false},
                {"--time-limit", "SECONDS", "stop after this long (then validate and write the model)", false},
                {"--seed", "S", "seed of the weights, samples and batches (default 0)", false},
                {"--batch", "K", "scans per step (default 8)", false},
                {"--encoder-samples", "N", "dart-thrown encoder samples on the canonical surface (default 20000)", false},
                {"--decoder-points", "N", "decoder points per scan per step (default 20000; all when fewer)", false},
                {"--lr", "RATE", "AdamW learning rate (default 3e-4; 1e-3 stalls the default model)", false},
                {"--warmup", "N", "linear warm-up steps (default 100)", false},
                {"--lr-half-life", "N", "the rate halves every N steps after warm-up (default 3000)", false},
                {"--weight-decay", "W", "AdamW decoupled weight decay on matrices (default 0)", false},
                {"--loss", "squared|distance", "mean squared offset error, or mean per-point distance (default squared)",
                 false},
                {"--val-every", "N", "validate every N steps (default 100; also at the first and last)", false},
                {"--val-scans", "N", "validation scans used during training (default 32; the last step uses all; 0: all)",
                 false},
                {"--patience", "N", "early stop after N validations without improvement, best weights kept (default off)",
                 false},
                {"--checkpoint-dir", "D", "write checkpoints there (atomically)", false},
                {"--checkpoint-every", "N", "steps between checkpoints (default 100)", false},
                {"--keep", "K", "checkpoints kept (default 3)", false},
                {"--resume", "", "continue from the newest checkpoint in --checkpoint-dir", false},
                {"--log-json", "FILE", "one JSON object per step: step, loss, lr, val_mm when validated", false},
                {"--uv-mesh", "MESH",
                 "the canonical topology with UVs: stored in the model (export-offsets then needs no --uv-mesh)",
                 false},
                {"--memory-limit", "MIB", "bound the resident memory (sets the batches in flight; per rank under "
                                          "mpirun)",
                 false},
                {"--gradient-groups", "G", "sum each step's gradient over G fixed groups of its scans: the same "
                                           "weights for any thread or MPI rank count up to G (default: one "
                                           "batched step; 8 under mpirun)",
                 false},
                {"--chunk", "N", "tokens per tile of the engine (default 256)", false},
                {"--disentangle", "", "identity/expression variant: one identity per subject, the expression "
                                      "from the scans' blend weights (identity_code_size: default half the code)",
                 false},
                {"--vary-sampling", "", "per scan and step: the encoder on the samples or a vertex window, the "
                                        "decoder on a vertex window or area-uniform points (other topologies)",
                 false},
                {"--code-table", "", "a learned code per training scan (the identity per subject with "
                                     "--disentangle) for the decoder, the encoder trained to estimate it",
                 false},
                {"--code-lr", "RATE", "Adam rate of the --code-table codes (default 3e-2)", false},
                {"--augment-blend", "P", "replace each training scan with probability P by its variance-preserving "
                                         "blend with another (new shapes; default 0)",
                 false},
                {"--expression-delta", "W", "with --disentangle: weight W of matching the decoded change between a "
                                            "subject's two scans to their change (default 0)",
                 false},
                {"--linear", "L", "a residual over a linear basis (format 2): the code's first L entries are the "
                                  "coefficients of the training scans' principal modes, the network learns what they "
                                  "leave (default 0: none)",
                 false},
                {"--linear-similarity", "", "with --linear: the basis' first 6 modes are the similarity directions "
                                            "(baseline pca --similarity)",
                 false},
                {"--linear-regions", "R", "with --linear: a local basis of R regions (baseline pca --regions)", false},
                {"--linear-mirror", "", "with --linear: the scans' mirror images join them (baseline pca --mirror)",
                 false},
                {"--linear-region-seed", "S", "with --linear-regions: the regions' k-means seed (default: --seed)",
                 false},
                {"--linear-softness", "S", "with --linear-regions: the regions' blend width (baseline pca "
                                           "--region-softness; default 0.2)",
                 false}},
               [](const auto& a) {
                 pipeline::TrainOptions o;
                 // no recipe flag at all: train chooses one from the store (and prints it)
                 static const char* recipeFlags[] = {
                     "--config", "--init", "--steps", "--batch", "--encoder-samples", "--decoder-points", "--lr",
                     "--warmup", "--lr-half-life", "--weight-decay", "--loss", "--disentangle", "--vary-sampling",
                     "--code-table", "--code-lr", "--augment-blend", "--expression-delta", "--linear",
                     "--linear-similarity", "--linear-regions", "--linear-softness", "--linear-mirror", "--linear-region-seed", "--resume"};
                 o.autoRecipe = std::none_of(std::begin(recipeFlags), std::end(recipeFlags),
                                             [&](const char* f) { return a.count(f) > 0; });
                 o.linear = toLong(a, "--linear", o.linear);
                 o.linearSimilarity = a.count("--linear-similarity") > 0;
                 o.linearMirror = a.count("--linear-mirror") > 0;
                 o.linearRegionSeed = toLong(a, "--linear-region-seed", -1);
                 if (a.count("--linear-region-seed") && o.linearRegionSeed < 0)
                   throw UsageError("--linear-region-seed must be non-negative");
                 o.linearRegions = toLong(a, "--linear-regions", o.linearRegions);
                 o.linearSoftness = toDouble(a, "--linear-softness", o.linearSoftness);
                 o.data = get(a, "--data");
                 o.out = get(a, "--out");
                 o.config = get(a, "--config");
                 o.init = get(a, "--init");
                 o.checkpointDir = get(a, "--checkpoint-dir");
                 o.uvMesh = get(a, "--uv-mesh");
                 o.logJson = get(a, "--log-json");
                 o.steps = toLong(a, "--steps", o.steps);
                 o.timeLimit = toDouble(a, "--time-limit", 0);
                 const long s = toLong(a, "--seed", 0);
                 if (s < 0) throw UsageError("--seed must be non-negative");
                 o.seed = uint64_t(s);
                 o.resume = a.count("--resume") > 0;
                 o.batch = toLong(a, "--batch", o.batch);
                 o.encoderSamples = toLong(a, "--encoder-samples", o.encoderSamples);
                 o.decoderPoints = toLong(a, "--decoder-points", o.decoderPoints);
                 o.learningRate = toDouble(a, "--lr", o.learningRate);
                 o.warmup = toLong(a, "--warmup", o.warmup);
                 o.lrHalfLife = toDouble(a, "--lr-half-life", o.lrHalfLife);
                 o.weightDecay = toDouble(a, "--weight-decay", o.weightDecay);
                 const std::string loss = a.count("--loss") ? get(a, "--loss") : "squared";
                 if (loss != "squared" && loss != "distance")
                   throw UsageError("--loss must be squared or distance, not '" + loss + "'");
                 o.distanceLoss = loss == "distance";
                 o.valEvery = toLong(a, "--val-every", o.valEvery);
                 o.valScans = toLong(a, "--val-scans", o.valScans);
                 o.patience = toLong(a, "--patience", o.patience);
                 o.checkpointEvery = toLong(a, "--checkpoint-every", o.checkpointEvery);
                 o.keep = toLong(a, "--keep", o.keep);
                 o.memoryLimitMiB = toDouble(a, "--memory-limit", 0);
                 o.gradientGroups = toLong(a, "--gradient-groups", 0);
                 if (a.count("--gradient-groups") && o.gradientGroups < 1)
                   throw UsageError("--gradient-groups must be at least 1");
                 o.chunk = toLong(a, "--chunk", o.chunk);
                 o.disentangle = a.count("--disentangle") > 0;
                 o.varySampling = a.count("--vary-sampling") > 0;
                 o.codeTable = a.count("--code-table") > 0;
                 o.codeLr = toDouble(a, "--code-lr", o.codeLr);
                 o.augmentBlend = toDouble(a, "--augment-blend", o.augmentBlend);
                 o.expressionDelta = toDouble(a, "--expression-delta", o.expressionDelta);
                 o.stop = &gStop;
                 // Ctrl-C, and the signals a batch system sends before it ends a job (SIGTERM;
                 // SIGUSR1, which mpirun forwards to every rank): stop after the step, checkpoint
                 for (const int sig : {SIGINT, SIGTERM, SIGUSR1}) std::signal(sig, onInterrupt);
                 const pipeline::TrainResult r = pipeline::runTrain(o);
                 for (const int sig : {SIGINT, SIGTERM, SIGUSR1}) std::signal(sig, SIG_DFL);
                 if (r.interrupted) throw Interrupted{};
               }});
  c.push_back({"evaluate",
               "per-vertex reconstruction error of a model on a manifest's scans, in mm",
               "evaluate --model M --manifest F [--split train|val|test|all] [--json OUT] [--limit N] "
               "[--mask IDS.txt] [--landmarks IDS.txt | --markers N] [--points N] [--fit N] [--context-size N] "
               "[--encoder-set T]",
               {{"--model", "M", "model file", true},
                {"--manifest", "F", "scans in the model's canonical topology", true},
                {"--split", "NAME", "train, val, test or all (default all)", false},
                {"--json", "OUT", "statistics and per-scan rows as JSON", false},
                {"--limit", "N", "at most N scans, evenly spread (default: all)", false},
                {"--mask", "IDS.txt", "partial input: encode only these vertices; errors split visible / completed",
                 false},
                {"--landmarks", "IDS.txt", "sparse input: these vertices only (e.g. data/ict-face/landmarks68.txt)",
                 false},
                {"--markers", "N", "sparse input: N dart-thrown markers (inside --mask)", false},
                {"--marker-seed", "S", "seed of the marker layout (default 0)", false},
                {"--points", "N", "a random subset of N encoder points", false},
                {"--points-seed", "S", "seed of that subset (default 0)", false},
                {"--fit", "N", "refine every code by N iterations of fit (reports the time per scan); implicit models: the "
                                "code fit's iterations (default 200); --swap-expressions: A's identity, at its "
                                "own blend weights", false},
                {"--context-size", "N", "decode in random groups of N points (the paper's chunked decoding)", false},
                {"--context-radius", "R", "spatial context experiment: each probe decoded with the points within R",
                 false},
                {"--probes", "N", "probe vertices per scan for --context-radius (default 200)", false},
                {"--perturb", "KIND=X", "perturbed canonical: scale=S, rotate=DEG (about y) or noise=A (smooth)",
                 false},
                {"--resample", "KIND", "topology transfer: scans resampled by subdivide or poisson=N, then encoded "
                                       "and decoded at the new points", false},
                {"--encoder-set", "T", "baselines: fitted at transformer T's encoder samples (within --mask) "
                                       "instead of the vertices, the transformer's input", false},
                {"--error-map", "PREFIX", "PREFIX.mean.ply/.png and PREFIX.worst.ply/.png: per-vertex error maps",
                 false},
                {"--max-error", "E", "top of the error maps' colour scale in mm (default: p95 of the mean map)",
                 false},
                {"--swap-expressions", "", "disentangled models, synth data: identity of each scan + blend weights "
                                           "of another subject's vs the generator's mesh", false},
                {"--pool-identity", "", "--swap-expressions: A's identity pooled (averaged) over all its subject's "
                                        "scans in the split, as training pools them", false},
                {"--fit-per-vertex", "",
                 "--swap-expressions --fit N: then N iterations of per-vertex identity codes; the swap gives each "
                 "vertex's code B's expression",
                 false},
                {"--fit-subject", "", "--swap-expressions --fit N: fit A's identity jointly to all its subject's "
                                      "scans in the split, each at its own blend weights", false},
                {"--local-prior", "W", "--fit-per-vertex: pull the per-vertex codes toward the global fit "
                                       "(as fit --local-prior; default 0)", false},
                {"--static-threshold", "T",
                 "--swap-expressions: the threshold of the held scores (as decode --hold-static's; default 1e-3 "
                 "position_scale)",
                 false},
                {"--face-model", "F", "the generator for --swap-expressions (default: the bundled ICT model)", false},
                {"--chunk", "N", "tokens per tile (default 256)", false}},
               [](const auto& a) {
                 pipeline::EvaluateOptions o;
                 o.model = get(a, "--model");
                 o.manifest = get(a, "--manifest");
                 if (a.count("--split")) o.split = get(a, "--split");
                 o.json = get(a, "--json");
                 o.chunk = toLong(a, "--chunk", 256);
                 o.limit = toLong(a, "--limit", 0);
                 o.mask = get(a, "--mask");
                 o.landmarks = get(a, "--landmarks");
                 o.markers = toLong(a, "--markers", 0);
                 o.markerSeed = toLong(a, "--marker-seed", 0);
                 o.points = toLong(a, "--points", 0);
                 o.pointsSeed = toLong(a, "--points-seed", 0);
                 o.fitIterations = toLong(a, "--fit", 0);
                 o.contextSize = toLong(a, "--context-size", 0);
                 o.swapExpressions = a.count("--swap-expressions") > 0;
                 o.poolIdentity = a.count("--pool-identity") > 0;
                 o.errorMap = get(a, "--error-map");
                 o.contextRadius = toDouble(a, "--context-radius", 0);
                 o.probes = toLong(a, "--probes", 200);
                 o.perturb = get(a, "--perturb");
                 o.resample = get(a, "--resample");
                 o.encoderSet = get(a, "--encoder-set");
                 o.maxError = toDouble(a, "--max-error", -1);
                 o.faceModel = get(a, "--face-model");
                 if (o.poolIdentity && !o.swapExpressions)
                   throw ValueError("--pool-identity goes with --swap-expressions");
                 o.fitPerVertex = a.count("--fit-per-vertex") > 0;
                 if (o.fitPerVertex && (!o.swapExpressions || o.fitIterations <= 0))
                   throw ValueError("--fit-per-vertex goes with --swap-expressions and --fit N");
                 o.fitSubject = a.count("--fit-subject") > 0;
                 if (o.fitSubject && (!o.swapExpressions || o.fitIterations <= 0))
                   throw ValueError("--fit-subject goes with --swap-expressions and --fit N");
                 if (a.count("--local-prior")) {
                   if (!o.fitPerVertex) throw ValueError("--local-prior goes with --fit-per-vertex");
                   o.localPrior = toDouble(a, "--local-prior", 0);
                   if (!(o.localPrior >= 0) || !std::isfinite(o.localPrior))
                     throw UsageError("--local-prior: must be non-negative, not '" + get(a, "--local-prior") + "'");
                 }
                 if (a.count("--static-threshold")) {
                   if (!o.swapExpressions) throw ValueError("--static-threshold goes with --swap-expressions");
                   o.staticThreshold = toDouble(a, "--static-threshold", 0);
                   if (!(o.staticThreshold > 0) || !std::isfinite(o.staticThreshold))
                     throw UsageError("--static-threshold: must be positive, not '" + get(a, "--static-threshold") +
                                      "'");
                 }
                 if (o.swapExpressions)
                   pipeline::runExpressionSwap(o);
                 else
                   pipeline::runEvaluate(o);
               }});
  c.push_back({"prepare",
               "validate scans, build the canonical surface, normalisation and the dataset store",
               "prepare --manifest M.json --out STORE [--canonical mean|manifest] [--seed S]",
               {{"--manifest", "M.json", "the scans (DESIGN.md's manifest)", true},
                {"--out", "STORE", "store folder to write (an earlier store there is replaced)", true},
                {"--canonical", "mean|manifest",
                 "canonical positions: mean of the training scans (default) or the manifest's canonical mesh", false},
                {"--seed", "S", "seed of the stored vertex order (default 0)", false}},
               [](const auto& a) {
                 pipeline::PrepareOptions o;
                 o.manifest = get(a, "--manifest");
                 o.out = get(a, "--out");
                 if (a.count("--canonical")) o.canonical = get(a, "--canonical");
                 const long s = toLong(a, "--seed", 0);
                 if (s < 0) throw UsageError("--seed must be non-negative");
                 o.seed = uint64_t(s);
                 pipeline::runPrepare(o);
               }});
  c.push_back({"baseline pca",
               "the PCA baseline (a linear 3DMM) of a store's training scans, by randomized SVD; evaluate reads it",
               "baseline pca --data STORE --out PCA.safetensors [--components K]",
               {{"--data", "STORE", "the dataset store (prepare); its training scans of the first topology", true},
                {"--out", "PCA.safetensors", "a linear shape model: the mean and K modes scaled to N(0, 1) coefficients",
                 true},
                {"--components", "K", "modes (default 64, the transformer's code size)", false},
                {"--oversampling", "P", "extra random directions of the range finder (default 10)", false},
                {"--power-iterations", "Q", "power iterations of the range finder (default 3)", false},
                {"--seed", "S", "seed of the random directions (default 0)", false},
                {"--similarity", "", "the first 6 modes: a translation along and a scaling of each axis (posed "
                                     "bodies of several heights)",
                 false},
                {"--regions", "R", "a local basis: R regions of the canonical (k-means), each with its share of the "
                                   "modes (default 1)",
                 false},
                {"--region-softness", "S", "width of the regions' Gaussian blend, x position_scale (default 0.2; "
                                           "0: hard regions)",
                 false},
                {"--mirror", "", "the scans' mirror images join them (the canonical must be mirror-symmetric): "
                                 "an expression seen on one side is learnt on both",
                 false}},
               [](const auto& a) {
                 pipeline::PcaOptions o;
                 o.similarity = a.count("--similarity") > 0;
                 o.mirror = a.count("--mirror") > 0;
                 o.regions = toLong(a, "--regions", o.regions);
                 o.regionSoftness = toDouble(a, "--region-softness", o.regionSoftness);
                 o.data = get(a, "--data");
                 o.out = get(a, "--out");
                 o.components = toLong(a, "--components", 64);
                 o.oversampling = toLong(a, "--oversampling", 10);
                 o.powerIterations = toLong(a, "--power-iterations", 3);
                 o.seed = toLong(a, "--seed", 0);
                 pipeline::runBaselinePca(o);
               }});
  c.push_back({"baseline implicit",
               "the implicit per-point MLP baseline (DeepSDF-style auto-decoder, no attention); evaluate fits its codes",
               "baseline implicit --data STORE --out IMPLICIT.safetensors [--steps N] [--time-limit SECONDS]",
               {{"--data", "STORE", "the dataset store (prepare); its training scans, every topology", true},
                {"--out", "IMPLICIT.safetensors", "the network, the training codes and the canonical surface", true},
                {"--code-size", "C", "code size (default 64, the transformer's)", false},
                {"--width", "W", "hidden width (default 256)", false},
                {"--layers", "L", "Linear layers (default 8)", false},
                {"--skip", "K", "the layer that takes the input again (default 4; 0: none)", false},
                {"--steps", "N", "training steps (default 20000)", false},
                {"--time-limit", "SECONDS", "stop after this long (then write the model)", false},
                {"--batch", "K", "scans per step (default 8)", false},
                {"--points", "N", "points per scan per step (default 1000)", false},
                {"--lr", "RATE", "Adam rate of the network (default 5e-4)", false},
                {"--code-lr", "RATE", "Adam rate of the training codes (default 1e-3)", false},
                {"--warmup", "N", "linear warm-up steps (default 100)", false},
                {"--lr-half-life", "N", "both rates halve every N steps after warm-up (default 20000)", false},
                {"--code-regularisation", "L", "the code prior lambda |z|^2 per scan (default 1e-4)", false},
                {"--seed", "S", "seed of the weights, codes and batches (default 0)", false},
                {"--log-json", "FILE", "one JSON line per step: step, loss, elapsed_s", false}},
               [](const auto& a) {
                 pipeline::ImplicitOptions o;
                 o.data = get(a, "--data");
                 o.out = get(a, "--out");
                 o.codeSize = toLong(a, "--code-size", o.codeSize);
                 o.width = toLong(a, "--width", o.width);
                 o.layers = toLong(a, "--layers", o.layers);
                 o.skip = toLong(a, "--skip", o.skip);
                 o.steps = toLong(a, "--steps", o.steps);
                 o.timeLimit = toDouble(a, "--time-limit", 0);
                 o.batch = toLong(a, "--batch", o.batch);
                 o.points = toLong(a, "--points", o.points);
                 o.lr = toDouble(a, "--lr", o.lr);
                 o.codeLr = toDouble(a, "--code-lr", o.codeLr);
                 o.warmup = toLong(a, "--warmup", o.warmup);
                 o.halfLife = toLong(a, "--lr-half-life", o.halfLife);
                 o.codeRegularisation = toDouble(a, "--code-regularisation", o.codeRegularisation);
                 o.seed = toLong(a, "--seed", 0);
                 if (o.seed < 0) throw UsageError("--seed must be non-negative");
                 o.logJson = get(a, "--log-json");
                 o.stop = &gStop;
                 std::signal(SIGINT, onInterrupt);
                 const pipeline::ImplicitTrainResult r = pipeline::runBaselineImplicit(o);
                 std::signal(SIGINT, SIG_DFL);
                 if (r.interrupted) throw Interrupted{};
               }});
  c.push_back({"synth ict",
               "the ICT-bench data set: meshes + manifest with true coefficients (DATA.md)",
               "synth ict --out DIR --count N --seed S [--per-subject K] [--val-count M] [--face-model F]",
               {{"--out", "DIR", "output folder (meshes in DIR/scans, DIR/manifest.json)", true},
                {"--count", "N", "training meshes (default 2000)", false},
                {"--seed", "S", "seed; the same seed gives the same set (default 0)", false},
                {"--per-subject", "K", "expression draws per identity (default 10)", false},
                {"--val-count", "M", "validation meshes of fresh identities (default N/10)", false},
                {"--face-model", "F", "linear face model (default: the bundled ICT-FaceKit model)", false}},
               [](const auto& a) {
                 pipeline::SynthIctOptions o;
                 o.out = get(a, "--out");
                 o.count = toLong(a, "--count", 2000);
                 const long s = toLong(a, "--seed", 0);
                 if (s < 0) throw UsageError("--seed must be non-negative");
                 o.seed = uint64_t(s);
                 o.perSubject = toLong(a, "--per-subject", 10);
                 o.valCount = toLong(a, "--val-count", -1);
                 o.faceModel = get(a, "--face-model");
                 pipeline::runSynthIct(o);
               }});
  c.push_back({"synth dense-actor",
               "24 dense (>= 500k vertices) scans of one actor with synthetic fine detail",
               "synth dense-actor --out DIR --seed S [--vertices N] [--count K] [--face-model F]",
               {{"--out", "DIR", "output folder (meshes in DIR/scans, DIR/manifest.json)", true},
                {"--seed", "S", "seed (identity, expressions, detail); default 0", false},
                {"--vertices", "N", "subdivide until at least N vertices (default 500000)", false},
                {"--count", "K", "number of scans (default 24)", false},
                {"--face-model", "F", "linear face model (default: the bundled ICT-FaceKit model)", false}},
               [](const auto& a) {
                 pipeline::SynthDenseActorOptions o;
                 o.out = get(a, "--out");
                 const long s = toLong(a, "--seed", 0);
                 if (s < 0) throw UsageError("--seed must be non-negative");
                 o.seed = uint64_t(s);
                 o.vertices = toLong(a, "--vertices", 500000);
                 o.scans = toLong(a, "--count", 24);
                 o.faceModel = get(a, "--face-model");
                 pipeline::runSynthDenseActor(o);
               }});
  return c;
}

/// Output files are checked before any work is done: a missing or read-only
/// folder would otherwise show only when the result is written, which for
/// train, fit or evaluate comes after minutes or hours. Folder outputs (DIR,
/// STORE) are created by their commands and are not checked here.
void checkOutputFolders(const Command& c, const std::map<std::string, std::string>& args) {
  namespace fs = std::filesystem;
  static const std::set<std::string> kFileOutputs = {"--out", "--out-ply", "--decoded", "--json", "--log-json"};
  for (const Flag& f : c.flags) {
    if (!kFileOutputs.count(f.name) || f.metavar == "DIR" || f.metavar == "STORE") continue;
    const auto it = args.find(f.name);
    if (it == args.end() || it->second.empty()) continue;
    const fs::path path(it->second);
    const fs::path folder = path.parent_path().empty() ? fs::path(".") : path.parent_path();
    std::error_code ec;
    if (!fs::is_directory(folder, ec))
      throw IoError(it->second + ": cannot create file (no folder '" + folder.string() + "')");
    if (::access(folder.c_str(), W_OK) != 0)
      throw IoError(it->second + ": cannot create file (folder '" + folder.string() + "' is not writable)");
    if (f.metavar != "PREFIX" && fs::is_directory(path, ec)) throw IoError(it->second + ": cannot create file (it is a folder)");
  }
}

void printHelp(const Command& c) {
  std::printf("usage: shape-transformer %s\n\n%s\n\noptions:\n", c.usage.c_str(), c.summary.c_str());
  auto show = [](const Flag& f) {
    std::string left = f.metavar.empty() ? f.name : f.name + " " + f.metavar;
    std::printf("  %-26s %s%s\n", left.c_str(), f.help.c_str(), f.required ? " (required)" : "");
  };
  for (const Flag& f : c.flags) show(f);
  for (const Flag& f : kCommonFlags) show(f);
  std::printf("  %-26s %s\n", "--help", "this text");
}

void printMainHelp(const std::vector<Command>& cs) {
  std::printf(
      "shape-transformer %s: topology-independent 3D shape models with transformers\n\n"
      "usage: shape-transformer COMMAND [options]   (shape-transformer COMMAND --help for its options)\n\n"
      "commands:\n",
      pipeline::version());
  for (const Command& c : cs) std::printf("  %-17s %s\n", c.name.c_str(), c.summary.c_str());
  std::printf("\nErrors print one line naming the file or option and exit with status 2.\n");
}

}  // namespace

int runMain(int argc, char** argv);
/// Set when the error is one every rank meets alike (the command line): the ranks then
/// end together, rank 0 printing it, instead of aborting the job.
bool gSameOnEveryRank = false;

// Under an MPI launcher (docs/CLUSTER.md): MPI is started before the command and
// finished after it. An error on any rank ends every rank of the job (MPI_Abort):
// the others would otherwise wait for it in the next collective.
int main(int argc, char** argv) {
  try {
    pipeline::dist::init(&argc, &argv);
  } catch (const st::Error& e) {
    std::fprintf(stderr, "shape-transformer: error: %s\n", e.what());
    return 2;
  }
  const int code = runMain(argc, argv);
  if (code != 0 && code != 130 && !gSameOnEveryRank && pipeline::dist::size() > 1) pipeline::dist::abort(code);
  pipeline::dist::finalize();
  return code;
}

int runMain(int argc, char** argv) {
  const std::vector<Command> cs = commands();
  if (argc < 2 || std::string(argv[1]) == "--help" || std::string(argv[1]) == "-h" || std::string(argv[1]) == "help") {
    printMainHelp(cs);
    return argc < 2 ? 2 : 0;
  }
  if (std::string(argv[1]) == "--version") {
    std::printf("shape-transformer %s\n", pipeline::version());
    return 0;
  }
  std::string name = argv[1];
  int first = 2;  // the first option's index
  if ((name == "synth" || name == "baseline") && argc >= 3 && argv[2][0] != '-') {
    name += std::string(" ") + argv[2];
    first = 3;
  }
  const Command* cmd = nullptr;
  for (const Command& c : cs)
    if (c.name == name) cmd = &c;
  if (!cmd) {
    std::fprintf(stderr, "shape-transformer: error: unknown command '%s' (see shape-transformer --help)\n",
                 name.c_str());
    return 2;
  }
  const std::string who = "shape-transformer " + pipeline::dist::rankPrefix() + name;
  try {
    if (pipeline::dist::size() > 1 && name != "train" && name != "decode-batch" && name != "sample" &&
        name != "interpolate")
      throw UsageError("runs in one process: under mpirun only train, decode-batch, sample and interpolate "
                       "share their work between ranks");
    std::map<std::string, std::string> args;
    for (int i = first; i < argc; ++i) {
      std::string a = argv[i];
      if (a == "--help" || a == "-h") {
        printHelp(*cmd);
        return 0;
      }
      std::string value;
      const auto eq = a.find('=');
      if (eq != std::string::npos) {
        value = a.substr(eq + 1);
        a = a.substr(0, eq);
      }
      const Flag* flag = nullptr;
      for (const auto* list : {&cmd->flags, &kCommonFlags})
        for (const Flag& f : *list)
          if (f.name == a) flag = &f;
      if (!flag) throw UsageError("unknown option '" + a + "' (see shape-transformer " + name + " --help)");
      if (flag->metavar.empty()) {
        if (eq != std::string::npos) throw UsageError(a + " takes no value");
        value.assign(1, '1');
      } else if (eq == std::string::npos) {
        if (i + 1 >= argc) throw UsageError(a + " needs a value (" + flag->metavar + ")");
        value = argv[++i];
      }
      if (args.count(a)) throw UsageError(a + " given twice");
      args[a] = value;
    }
    for (const Flag& f : cmd->flags)
      if (f.required && !args.count(f.name)) throw UsageError("missing required option " + f.name + " " + f.metavar);
    std::unique_ptr<tbb::global_control> threads;
    if (args.count("--threads")) {
      const long n = toLong(args, "--threads", 0);
      if (n < 1 || n > 4096) throw UsageError("--threads must be in 1..4096");
      threads = std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism, size_t(n));
    }
    // under mpirun, train's outputs are rank 0's (the other ranks' nodes need not have the folders)
    if (pipeline::dist::rank() == 0 || name != "train") checkOutputFolders(*cmd, args);
    cmd->run(args);
    return 0;
  } catch (const Interrupted&) {
    return 130;
  } catch (const UsageError& e) {
    gSameOnEveryRank = true;
    if (pipeline::dist::rank() == 0)
      std::fprintf(stderr, "shape-transformer %s: error: %s\n", name.c_str(), e.what());
    return 2;
  } catch (const st::Error& e) {
    std::fprintf(stderr, "%s: error: %s\n", who.c_str(), e.what());
    return 2;
  } catch (const std::bad_alloc&) {
    std::fprintf(stderr, "%s: error: out of memory\n", who.c_str());
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: internal error: %s\n", who.c_str(), e.what());
    return 1;
  }
}
