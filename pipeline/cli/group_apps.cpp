// The command line, fit, interpolate, sample, retarget, mix, decode-batch, code-distribution, expression-support:
// codes, and what is decoded from them.
#include <vector>

#include "model/errors.h"
#include "pipeline/cli/commands.h"
#include "pipeline/cli/flags.h"

namespace st::cli {

void addAppCommands(std::vector<Command>& c) {
  using Output = pipeline::BatchOutput;
  using Fit = pipeline::FitCommandOptions;
  using FitO = pipeline::FitSettings;  // the fit's own settings, o.fit
  using Interpolate = pipeline::InterpolateOptions;
  using Sample = pipeline::SampleOptions;
  using Retarget = pipeline::RetargetOptions;
  using Mix = pipeline::MixOptions;
  using DecodeBatch = pipeline::DecodeBatchOptions;
  using CodeDistribution = pipeline::CodeDistributionOptions;
  using ExpressionSupport = pipeline::ExpressionSupportOptions;
  c.push_back({"fit",
               "optimise a code (global, per region or per vertex) against a target mesh, through the decoder",
               "fit --model M --target MESH[,MESH...] --out CODE.json [--decoded OUT.ply] [--iterations N] "
               "[--per-vertex | --regions R.json] [--init encoder|zero|CODE.json] [--blendweights W.json] [--topology MESH]",
               {Flag{"--model", "M", "model file", true}.to(&Fit::model),
                Flag{"--target", "MESH", "the target, in the canonical topology (or --topology's); A1,A2,...: scans of "
                                     "one subject, one identity (with as many --blendweights)", true}.to(&Fit::target),
                Flag{"--out", "CODE.json", "the fitted code(s)", true, Kind::OutFile}.to(&Fit::out),
                Flag{"--decoded", "OUT.ply", "the decoded fit", false, Kind::OutFile}.to(&Fit::decoded),
                Flag{"--topology", "MESH", "the target's topology mapped onto the canonical (map-topology)", false}
                 .to(&Fit::topology),
                Flag{"--init", "FROM", "start from the encoder's code (default), zero, or a code file", false}
                 .to(&Fit::init),
                Flag{"--iterations", "N", "Adam iterations per stage (default 300)", false}.to(&FitO::iterations),
                Flag{"--time-limit", "SECONDS", "stop after this long (default: none)", false}.to(&FitO::timeLimit),
                Flag{"--tolerance", "T", "stop when 20 iterations improve the loss by less than T (default 1e-4)", false}
                 .to(&FitO::tolerance),
                Flag{"--lr", "RATE", "Adam step on the global code (default 0.03)", false}.to(&FitO::learningRate),
                Flag{"--local-lr", "RATE", "Adam step on per-region / per-vertex codes (default 0.1)", false}
                 .to(&FitO::localLearningRate),
                Flag{"--local-prior", "W", "pull per-region / per-vertex codes toward the global fit: W x mean "
                                       "|code - global|^2 is added to the loss (default 0)", false}
                                        .to(&FitO::localPrior),
                Flag{"--regions", "R.json", "then one code per region ({\"regions\": {name: [vertex ids]}})", false}
                 .to(&Fit::regions),
                Flag{"--per-vertex", "", "then one code per vertex", false}.to(&Fit::perVertex),
                Flag{"--blendweights", "W.json", "disentangled models: the target's expression; fit the identity only "
                                             "(W1,W2,...: one per --target scan)",
                 false}.to(&Fit::blendweights),
                Flag{"--points", "N", "fit the global code on a random subset of N vertices, its own context "
                                  "(default 4096; 0: all)", false}.to(&FitO::points),
                Flag{"--points-seed", "S", "seed of that subset (default 0)", false}.to(&FitO::pointsSeed),
                Flag{"--log-json", "FILE", "one JSON line per iteration: stage, iteration, mean_error", false, Kind::OutFile}
                 .to(&Fit::logJson),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Fit::chunk)},
               [](const auto& a) {
                 pipeline::FitCommandOptions o;
                 a.into(o);
                 a.into(o.fit);
                 pipeline::runFit(o);
               }});
  c.back().doc = R"md(Optimises codes by Adam through the decoder so that the decode matches a
target with known correspondence (the canonical topology, or `--topology`'s
vertices), with the whole target as the decoding context. The loss is the
mean per-vertex distance, the error `evaluate` reports (a squared loss lets
a few far vertices pull every code, and per-vertex codes then raise the mean
error while lowering the RMS). Stages:

1. a global code, from the encoder's code (default), zero, or a code file;
2. with `--regions R.json` (`{"regions": {"name": [vertex ids], ...}}`;
   unlisted vertices form a region `"rest"`): one code per region, each
   starting from the global fit; with `--per-vertex`: one code per vertex.

Each stage runs `--iterations` (default 300) Adam steps, of `--lr` (default
0.03) for the global code and `--local-lr` (default 0.1) for region and
vertex codes (each sees only its own vertices' gradient), and stops early at `--time-limit` or when 20 iterations improve the
loss by less than the fraction `--tolerance` (default 1e-4; 0 never stops
early). `--local-prior W` (default 0, with `--regions` or `--per-vertex`)
adds `W` times the mean over the codes of `|code - global fit|^2` to the
second stage's loss, pulling every region or vertex code toward the global
code it started from: the codes then spread less (they keep more of what one
code decodes well, such as an expression change) at some cost in fit. The
pull on each code balances its own vertices' share of the mean distance, so
`W` does not depend on the vertex count. The reported error stays the
distance alone. The best codes seen (lowest loss) are kept. Progress shows the mean error per
iteration; `--log-json` writes one line per iteration (`stage`, `iteration`,
`mean_error` in model units). The summary line gives the mean error of the
starting code and of the fit. Global fits write `{"code": [...]}` (for a
disentangled model with `"identity"` and `"expression"` beside it, as
`encode`), the others `{"codes": {region or vertex: [...]}}` (decode them
with `decode --regions` / `--per-vertex`).

`--points N` (default 4096; 0: every vertex) fits the global code on a
fixed random subset of N vertices (`--points-seed`, default 0), which is
then also the decoding context: an iteration costs about N / vertices of a
full one, and the fitted code is judged (the summary line, `--decoded`) on
every vertex. The decoder's attention is normalised over its set, so a
uniform subset of a few thousand vertices sees nearly the same attention as
the whole mesh: on 8 ICT-bench validation faces and two models, 200
iterations on 4,096 of the 11,248 vertices ended 0.2 % above the fit on all
of them (at most 0.95 % on one face), 2,048 vertices 0.4-0.6 %, in a third
and a sixth of the time (docs/PERFORMANCE.md, "Fitting"). Meshes with
fewer vertices than N are fitted whole. Region and vertex stages use every
vertex.

`--blendweights W.json` (disentangled models): the target's expression is
known (a tracked frame, a neutral scan with all weights 0), so every code's
expression part is the expression MLP's output for W and stays fixed; only
the identity part is fitted (per region or per vertex too). This is how to
solve an actor's identity from a capture whose blend weights are known,
before retargeting other expressions onto it.

Several scans of one actor fit one identity: `--target A1.ply,A2.ply,...`
with `--blendweights W1.json,W2.json,...` (one file per scan, in the same
order). Every scan is decoded with the shared identity part and its own
expression part, the loss is the mean over the scans of their mean
distance, and the encoder's start is the mean of the scans' codes. The
code written (and `--decoded`) carries the first scan's expression; the
errors reported are the means over the scans, and each scan's own error,
before and after, follows on stderr (a scan the shared identity fits
badly shows there). One scan listed twice gives
its single fit exactly. Extra scans pin down what one expression leaves
open: the identity must decode each scan at its own weights, so the
decoded change between expressions is constrained as well.
)md";
  c.back().excludes = {{"--per-vertex", "--regions"}};
  c.push_back({"interpolate",
               "K meshes between two codes (first = A, last = B)",
               "interpolate --model M --from A.json --to B.json --steps K --topology MESH --out-dir DIR [--format ply|obj]",
               {Flag{"--model", "M", "model file", true}.to(&Interpolate::model),
                Flag{"--from", "A.json", "first code", true}.to(&Interpolate::from),
                Flag{"--to", "B.json", "last code", true}.to(&Interpolate::to),
                Flag{"--steps", "K", "meshes, both ends included (>= 2)", true}.to(&Interpolate::steps),
                Flag{"--topology", "MESH", "canonical positions to decode; faces kept", true}
                 .to(&Interpolate::topology),
                Flag{"--out-dir", "DIR", "DIR/interp_000.ply ... and DIR/codes.json", true, Kind::OutFolder}
                 .to(&Output::outDir),
                Flag{"--part", "P", "all (default), identity or expression: only that part moves (disentangled models)",
                 false}.to(&Interpolate::part),
                Flag{"--mask", "IDS.txt", "only these vertices change; the others keep --from (local codes)", false}
                 .to(&Interpolate::mask),
                Flag{"--format", "EXT", "ply (default) or obj", false}.to(&Output::format),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Output::chunk)},
               [](const auto& a) {
                 pipeline::InterpolateOptions o;
                 a.into(o);
                 a.into(o.output);
                 pipeline::runInterpolate(o);
               }});
  c.back().section = "interpolate, sample, mix, retarget";
  c.back().doc = R"md(- `interpolate`: K meshes on the straight line between two codes, both
  ends included (`interp_000` is A's decode, the last B's), and
  `DIR/codes.json` with their codes. For disentangled models `--part
  identity` moves only the identity part (the last mesh is B's identity with
  A's expression) and `--part expression` only the expression part.
  `--mask IDS.txt` interpolates on a vertex subset: the listed vertices take
  the interpolated code, the others keep A's (local codes, decoded together,
  so the transition is smooth).
- `sample`: K draws from the Gaussian of the training codes, `mean + T L n`
  with `L L^T` the covariance and `n ~ N(0, I)`; `--scale T` (default 1)
  narrows or widens it. `train` stores the Gaussian in the model
  (`statistics.code_mean`, `statistics.code_covariance`, from up to 1,024
  training scans); `code-distribution --model M --manifest F [--split
  train] [--out M2]` adds it to a model trained before, from a manifest's
  scans. Writes `sample_000.ply` … and `DIR/codes.json`. For disentangled
  models, `--blendweights W.json` (as for `decode`) or `--expression-of
  CODE.json` (an encoded scan's expression part) gives every sample that
  one expression: new identities making the same face.
- `mix`: style mixing, one code per decoder block (block 0 first; the count
  must equal `decoder_blocks`). The same code in every block is `decode`.
- `retarget` (disentangled models): a performance onto other identities.
  The frames are blend weights (`--frames F.json`: `{"frames": {"name":
  {"jawOpen": 0.3, …}, …}}`) or a source actor's encoded frames
  (`--source-codes C.json`, `{"codes": {name: [...]}}`: their expression
  parts); the targets are codes from `encode` or `fit --blendweights` (their
  identity parts; a fitted identity follows the actor's scan closer, and
  `encode --mesh A1.ply,A2.ply,...` pools an actor's scans). A target may
  also be per-vertex codes (`fit --per-vertex --blendweights`, one code
  per vertex of `--topology`, named `"0"`, `"1"`, ...): every vertex keeps
  its identity code and takes the frame's expression, as `decode
  --per-vertex --blendweights` does, which decodes a new person's face far
  closer than one identity code can (docs/RESULTS.md); `DIR/codes.json`
  is then not written. Every
  target x frame is decoded through the batch graph to
  `DIR/<target file stem>_<frame>.ply`, with `DIR/codes.json`.
  `--scans` (one per target, in the same order, each with `--topology`'s
  vertex count and order) transfers the performance onto the targets'
  scans instead: each output is the target's scan plus the decoded change
  from the target code's own expression to the frame's, `scan +
  decode(identity, frame) - decode(target code)`. The decoder's error on
  the target's face then cancels, and the target's own expression gives
  back its scan exactly; only the error of the decoded change remains
  (docs/RESULTS.md compares it with the plain decode). Give codes whose expression part matches the scan:
  `fit --blendweights` with the scan's known weights (a neutral scan: all
  weights 0) makes it exact; an encoded scan's expression part is the
  encoder's estimate, and its error adds to the result.
  `--hold-static` scales each change from the target's own expression by
  the expression support, as for `decode`: with `--scans`, what no
  training expression moved keeps the scan's positions exactly; without,
  the target's own decode.

`interpolate` and `sample` write through the `decode-batch` graph;
`--format obj` writes OBJ instead of PLY.
)md";
  c.push_back({"sample",
               "new shapes from the Gaussian of the training codes (stored in the model by train)",
               "sample --model M --count K --seed S --topology MESH --out-dir DIR [--scale T] [--format ply|obj]",
               {Flag{"--model", "M", "model file (with a code distribution)", true}.to(&Sample::model),
                Flag{"--count", "K", "shapes to draw", true}.to(&Sample::count),
                Flag{"--seed", "S", "seed (default 0)", false}.to(&Sample::seed),
                Flag{"--scale", "T", "scale of the deviation from the mean code (default 1)", false}.to(&Sample::scale),
                Flag{"--topology", "MESH", "canonical positions to decode; faces kept", true}.to(&Sample::topology),
                Flag{"--out-dir", "DIR", "DIR/sample_000.ply ... and DIR/codes.json", true, Kind::OutFolder}
                 .to(&Output::outDir),
                Flag{"--blendweights", "W.json", "disentangled models: new identities, all with this expression", false}
                 .to(&Sample::blendweights),
                Flag{"--expression-of", "CODE.json", "disentangled models: ... or with this code's expression part", false}
                 .to(&Sample::expressionOf),
                Flag{"--format", "EXT", "ply (default) or obj", false}.to(&Output::format),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Output::chunk)},
               [](const auto& a) {
                 pipeline::SampleOptions o;
                 a.into(o);
                 a.into(o.output);
                 pipeline::runSample(o);
               }});
  c.back().section = "interpolate, sample, mix, retarget";
  c.back().excludes = {{"--blendweights", "--expression-of"}};
  c.push_back({"retarget",
               "a performance onto other identities (disentangled models): every target x frame decoded",
               "retarget --model M (--frames F.json | --source-codes C.json) --targets A.json,B.json --topology MESH "
               "--out-dir DIR [--scans A.ply,B.ply] [--hold-static [--static-threshold T]]",
               {Flag{"--model", "M", "a disentangled model (train --disentangle)", true}.to(&Retarget::model),
                Flag{"--frames", "F.json", "{\"frames\": {\"name\": {\"blendshape\": weight, ...}, ...}}", false}
                 .to(&Retarget::frames),
                Flag{"--source-codes", "C.json", "... or the source actor's encoded frames ({\"codes\": {name: [...]}})",
                 false}.to(&Retarget::sourceCodes),
                Flag{"--targets", "A.json,...", "the target identities: codes from encode (their identity parts)", true}
                 .to(&Retarget::targets),
                Flag{"--topology", "MESH", "canonical positions to decode; faces kept", true}.to(&Retarget::topology),
                Flag{"--out-dir", "DIR", "DIR/<target>_<frame>.ply ... and DIR/codes.json", true, Kind::OutFolder}
                 .to(&Output::outDir),
                Flag{"--scans", "A.ply,...",
                 "the targets' scans (one per target, the topology's vertex order): write each scan plus the decoded "
                 "change from the target code's expression to the frame's",
                 false}.to(&Retarget::scans),
                {"--hold-static", "",
                 "scale the change from each target's own expression by the model's expression support, so what no "
                 "training expression moved stays where it was",
                 false},
                {"--static-threshold", "T",
                 "--hold-static: support (model units) from which a point moves freely (default 1e-3 position_scale)",
                 false},
                Flag{"--format", "EXT", "ply (default) or obj", false}.to(&Output::format),
                Flag{"--in-flight", "N", "meshes decoded at once (default: the thread count)", false}
                 .to(&Output::inFlight),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Output::chunk)},
               [](const auto& a) {
                 pipeline::RetargetOptions o;
                 holdStaticOptions(a, o.holdStatic, o.staticThreshold);
                 a.into(o);
                 a.into(o.output);
                 pipeline::runRetarget(o);
               }});
  c.back().section = "interpolate, sample, mix, retarget";
  c.push_back({"mix",
               "style mixing: one code per decoder block",
               "mix --model M --block-codes A.json,B.json,... --topology MESH --out OUT.ply",
               {Flag{"--model", "M", "model file", true}.to(&Mix::model),
                Flag{"--block-codes", "LIST", "comma-separated code files, one per decoder block (first = block 0)", true}
                 .to(&Mix::blockCodes),
                Flag{"--topology", "MESH", "canonical positions to decode; faces kept", true}.to(&Mix::topology),
                Flag{"--out", "OUT.ply", "decoded mesh", true, Kind::OutFile}.to(&Mix::out),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Mix::chunk)},
               [](const auto& a) {
                 pipeline::MixOptions o;
                 a.into(o);
                 pipeline::runMix(o);
               }});
  c.back().section = "interpolate, sample, mix, retarget";
  c.push_back({"decode-batch",
               "many codes x one topology -> one mesh per code (a TBB flow graph, ordered output)",
               "decode-batch --model M --codes CODES.json --topology MESH --out-dir DIR [--format ply|obj] [--in-flight N]",
               {Flag{"--model", "M", "model file", true}.to(&DecodeBatch::model),
                Flag{"--codes", "CODES.json", "{\"codes\": {name: [...], ...}} -> DIR/name.ply", true}
                 .to(&DecodeBatch::codes),
                Flag{"--topology", "MESH", "canonical positions to decode; faces kept", true}
                 .to(&DecodeBatch::topology),
                Flag{"--out-dir", "DIR", "output folder (created)", true, Kind::OutFolder}.to(&Output::outDir),
                Flag{"--format", "EXT", "ply (default) or obj", false}.to(&Output::format),
                Flag{"--in-flight", "N", "meshes in flight, bounds memory (default 2 x threads)", false}
                 .to(&Output::inFlight),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Output::chunk)},
               [](const auto& a) {
                 pipeline::DecodeBatchOptions o;
                 a.into(o);
                 a.into(o.output);
                 pipeline::runDecodeBatch(o);
               }});
  c.back().doc = R"md(`{"codes": {name: [...], ...}}` → `DIR/name.ply`, e.g. the codes of a
10,000-frame performance onto one topology. A TBB flow graph: a source of
code indices → a limiter (`--in-flight` meshes, default 2 × threads, bounds
memory) → as many concurrent decodes as threads (each also parallel inside,
each with its own workspace) → a sequencer → one writer, so files are
written in the codes' order, each atomically. Every code and name is checked
before anything is written (a name that is not a plain file name is an
error); progress shows meshes/s and the ETA. The meshes equal one-by-one
`decode` bit for bit.

Under `mpirun -np N` (also `sample` and `interpolate`) rank r decodes and
writes the consecutive codes `[r K / N, (r + 1) K / N)`; the files are those
of one process, byte for byte (docs/CLUSTER.md).
)md";
  c.push_back({"code-distribution",
               "store the Gaussian of a manifest's codes in a model (for sample; train does this itself)",
               "code-distribution --model M --manifest F [--split NAME] [--limit N] [--out M2]",
               {Flag{"--model", "M", "model file", true}.to(&CodeDistribution::model),
                Flag{"--manifest", "F", "the scans to encode (canonical topology)", true}
                 .to(&CodeDistribution::manifest),
                Flag{"--split", "NAME", "train (default), val, test or all", false}.to(&CodeDistribution::split),
                Flag{"--limit", "N", "at most N scans, evenly spread (default 1024)", false}
                 .to(&CodeDistribution::limit),
                Flag{"--out", "M2", "write the model here (default: replace M)", false, Kind::OutFile}
                 .to(&CodeDistribution::out)},
               [](const auto& a) {
                 pipeline::CodeDistributionOptions o;
                 a.into(o);
                 pipeline::runCodeDistribution(o);
               }});
  c.push_back({"expression-support",
               "store where a manifest's subjects' expressions move the surface in a disentangled model (for "
               "--hold-static; train --disentangle does this itself)",
               "expression-support --model M --manifest F [--split NAME] [--out M2] [--map PREFIX]",
               {Flag{"--model", "M", "a disentangled model file", true}.to(&ExpressionSupport::model),
                Flag{"--manifest", "F", "scans with subjects, in the canonical topology (two or more per subject)", true}
                 .to(&ExpressionSupport::manifest),
                Flag{"--split", "NAME", "train (default), val, test or all", false}.to(&ExpressionSupport::split),
                Flag{"--out", "M2", "write the model here (default: replace M)", false, Kind::OutFile}
                 .to(&ExpressionSupport::out),
                Flag{"--map", "PREFIX",
                 "also write --hold-static's weight per vertex as PREFIX.ply (coloured canonical), PREFIX.png (front) and "
                 "PREFIX.back.png",
                 false}.to(&ExpressionSupport::map)},
               [](const auto& a) {
                 pipeline::ExpressionSupportOptions o;
                 a.into(o);
                 pipeline::runExpressionSupport(o);
               }});
  c.back().doc = R"md(Computes a disentangled model's expression support from a manifest's
scans (canonical topology; default the `train` split): the scans are
grouped by `subject`, and each vertex gets the largest diagonal of the box
that one subject's scans span there (subjects with one scan add nothing).
`train --disentangle` does the same from its store's training subjects, so
only models trained before need this. A scan without a subject, of another
vertex count, or with NaN is an error, and so is a split in which no
subject has two scans; the model is written atomically (default: over
`M`).
)md";
}

}  // namespace st::cli
