// shape-transformer: the command-line tool. Parses options, calls one
// function per command (commands.h), turns errors into one line + exit 2.
#include <tbb/global_control.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "model/errors.h"
#include "pipeline/commands.h"
#include "pipeline/prepare.h"
#include "pipeline/synth.h"

namespace {

using namespace st;

struct Flag {
  std::string name, metavar, help;
  bool required = false;
};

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
               "mesh (complete, or masked) -> shape code",
               "encode --model M --mesh MESH [--mask IDS.txt] --out CODE.json [--chunk N]",
               {{"--model", "M", "model file", true},
                {"--mesh", "MESH", "mesh in the canonical topology (same vertex count and order)", true},
                {"--mask", "IDS.txt", "encode only these vertex indices (one per line)", false},
                {"--out", "CODE.json", "code file to write", true},
                {"--chunk", "N", "tokens per tile (default 256); the result does not depend on it", false}},
               [](const auto& a) {
                 pipeline::EncodeOptions o;
                 o.model = get(a, "--model");
                 o.mesh = get(a, "--mesh");
                 o.mask = get(a, "--mask");
                 o.out = get(a, "--out");
                 o.chunk = toLong(a, "--chunk", 256);
                 pipeline::runEncode(o);
               }});
  c.push_back({"decode",
               "shape code -> mesh on any topology",
               "decode --model M --code CODE.json --topology MESH --out OUT.ply [--chunk N] [--memory-budget MIB] "
               "[--reference MESH]",
               {{"--model", "M", "model file", true},
                {"--code", "CODE.json", "code file ({\"code\": [...]})", true},
                {"--topology", "MESH", "its vertices are the canonical positions to decode; its faces are kept", true},
                {"--out", "OUT.ply", "decoded mesh to write", true},
                {"--chunk", "N", "tokens per tile (default 256); the exact full-context result for any N", false},
                {"--memory-budget", "MIB",
                 "keep block inputs in memory up to this size, else recompute them (default 512)", false},
                {"--blendweights", "W.json", "expression blend weights (disentangled models only)", false},
                {"--reference", "MESH", "print the per-vertex error against this mesh (same vertex count)", false}},
               [](const auto& a) {
                 pipeline::DecodeOptions o;
                 o.model = get(a, "--model");
                 o.code = get(a, "--code");
                 o.topology = get(a, "--topology");
                 o.out = get(a, "--out");
                 o.blendweights = get(a, "--blendweights");
                 o.reference = get(a, "--reference");
                 o.chunk = toLong(a, "--chunk", 256);
                 o.memoryBudgetMiB = toDouble(a, "--memory-budget", 512);
                 pipeline::runDecode(o);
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

void printHelp(const Command& c) {
  std::printf("usage: shape-transformer %s\n\n%s\n\noptions:\n", c.usage.c_str(), c.summary.c_str());
  auto show = [](const Flag& f) {
    std::string left = f.name + " " + f.metavar;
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
  for (const Command& c : cs) std::printf("  %-12s %s\n", c.name.c_str(), c.summary.c_str());
  std::printf("\nErrors print one line naming the file or option and exit with status 2.\n");
}

}  // namespace

int main(int argc, char** argv) {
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
  if (name == "synth" && argc >= 3 && argv[2][0] != '-') {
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
  try {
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
      if (eq == std::string::npos) {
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
    cmd->run(args);
    return 0;
  } catch (const st::Error& e) {
    std::fprintf(stderr, "shape-transformer %s: error: %s\n", name.c_str(), e.what());
    return 2;
  } catch (const std::bad_alloc&) {
    std::fprintf(stderr, "shape-transformer %s: error: out of memory\n", name.c_str());
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "shape-transformer %s: internal error: %s\n", name.c_str(), e.what());
    return 1;
  }
}
