// The command line, init, encode, decode, map-topology, mask: a model, and single meshes in and out of it.
#include <vector>

#include "model/errors.h"
#include "pipeline/cli/commands.h"
#include "pipeline/cli/flags.h"

namespace st::cli {

void addModelCommands(std::vector<Command>& c) {
  using Init = pipeline::InitOptions;
  using Encode = pipeline::EncodeOptions;
  using Decode = pipeline::DecodeOptions;
  using MapTopology = pipeline::MapTopologyOptions;
  using Mask = pipeline::MaskOptions;
  c.push_back({"init",
               "a freshly initialised model for a canonical surface",
               "init --canonical MESH --out M.safetensors [--config C.json] [--seed S]",
               {Flag{"--canonical", "MESH", "canonical surface (triangulated PLY; its faces are kept)", true}
                .to(&Init::canonical),
                Flag{"--out", "M.safetensors", "model file to write", true, Kind::OutFile}.to(&Init::out),
                Flag{"--config", "C.json", "architecture/normalisation overrides (MODEL-SPEC.md keys)", false}
                 .to(&Init::config),
                Flag{"--seed", "S", "initialisation seed (default 0)", false}.to(&Init::seed)},
               [](const auto& a) {
                 pipeline::InitOptions o;
                 a.into(o);
                 pipeline::runInit(o);
               }});
  c.back().doc = R"md(A freshly initialised model (MODEL-SPEC defaults: w 64, 4 heads, 4 + 4 blocks,
MLP ratio 4, 64-d code) for a canonical surface. `MESH` is a PLY or OBJ surface
(polygons are fan-triangulated); its vertices and faces are stored in the
model. `C.json` holds any of MODEL-SPEC's config keys (`width`, `heads`,
`encoder_blocks`, `decoder_blocks`, `mlp_ratio`, `code_size`,
`layer_norm_eps`, `position_center`, `position_scale`, `offset_scale`,
`units`); unknown keys are errors. Normalisation defaults: see docs/ENGINE.md.
)md";
  c.push_back({"encode",
               "mesh (complete, partial, sparse, or another topology) -> shape code",
               "encode --model M --mesh MESH --out CODE.json [--mask IDS.txt] [--landmarks IDS.txt | --markers N] "
               "[--points N] [--topology MAPPED.ply]",
               {Flag{"--model", "M", "model file", true}.to(&Encode::model),
                Flag{"--mesh", "MESH", "mesh in the canonical topology (or in --topology's); disentangled models: "
                                   "A.ply,B.ply,... of one subject pool the identity (their mean; the expression "
                                   "part is the first's)", true}.to(&Encode::mesh),
                Flag{"--out", "CODE.json", "code file to write", true, Kind::OutFile}.to(&Encode::out),
                Flag{"--mask", "IDS.txt", "partial input: only these vertex indices (one per line) are seen", false}
                 .to(&Encode::mask),
                Flag{"--landmarks", "IDS.txt", "sparse input: exactly these vertices, e.g. data/ict-face/landmarks68.txt",
                 false}.to(&Encode::landmarks),
                Flag{"--markers", "N", "sparse input: N dart-thrown markers on the canonical surface (inside --mask)", false}
                 .to(&Encode::markers),
                Flag{"--marker-seed", "S", "seed of the marker layout (default 0)", false}.to(&Encode::markerSeed),
                Flag{"--points", "N", "a random subset of N of the selected points", false}.to(&Encode::points),
                Flag{"--points-seed", "S", "seed of that subset (default 0)", false}.to(&Encode::pointsSeed),
                Flag{"--topology", "MAPPED.ply",
                 "the mesh is in this topology, mapped onto the canonical surface by map-topology", false}
                  .to(&Encode::topology),
                Flag{"--chunk", "N", "tokens per tile (default 256); the result does not depend on it", false}
                 .to(&Encode::chunk)},
               [](const auto& a) {
                 pipeline::EncodeOptions o;
                 a.into(o);
                 pipeline::runEncode(o);
               }});
  c.back().doc = R"md(What the encoder sees, in this order:

- **complete** (default): the model's fixed encoder samples, each offset
  interpolated barycentrically on its canonical triangle (a model without
  samples uses every vertex: `p` = canonical vertex, `o` = mesh − canonical);
- **partial**, `--mask IDS.txt`: only the samples whose triangle has all
  three corners in the list (a crop, the visible side of a scan);
- **sparse landmarks**, `--landmarks IDS.txt`: exactly these vertices as
  tokens; `data/ict-face/landmarks68.txt` holds ICT-FaceKit's 68 facial
  landmarks;
- **markers**, `--markers N`: N points dart-thrown on the canonical surface
  (inside `--mask` when given), a fixed layout per `--marker-seed`, e.g. 160
  mocap-style markers;
- `--points N`: then a random subset of N of those points (`--points-seed`);
- **another topology**, `--topology MAPPED.ply`: `MESH` is in that topology,
  whose rest shape `map-topology` moved onto the canonical surface; every
  (masked) vertex is a token, `p` = its mapped position, `o` = MESH − p.

`IDS.txt` lists vertex indices, one per line (`#` comments allowed;
duplicates and out-of-range indices are errors; `mask` below writes them).
Writes `{"code": [C numbers]}` (disentangled models add `identity` and
`expression`, the code's two parts). For a disentangled model `--mesh` may
list several scans of one subject, `--mesh A1.ply,A2.ply,...`: each is
encoded with the same options and the identity part is their mean, the
pooling that training applies to a subject's scans; the expression part is
the first mesh's, so the file decodes to the first scan with the pooled
identity and serves as a `retarget --targets` identity. All meshes are read
and checked before anything is written. The encoder was trained on complete input:
how far partial and sparse codes are from complete ones is measured in
docs/RESULTS.md.
)md";
  c.push_back({"decode",
               "shape code -> mesh on any topology",
               "decode --model M --code CODE.json --topology MESH --out OUT.ply [--mask IDS.txt] [--context-size N | "
               "--context-mesh MESH] "
               "[--local-code B.json --local-mask IDS.txt | --regions R.json | --per-vertex] [--blendweights W.json "
               "[--hold-static]] [--reference MESH]",
               {Flag{"--model", "M", "model file", true}.to(&Decode::model),
                Flag{"--code", "CODE.json", "code file ({\"code\": [...]}; per region / vertex: {\"codes\": {...}})", true}
                 .to(&Decode::code),
                Flag{"--topology", "MESH", "its vertices are the canonical positions to decode; its faces are kept", true}
                 .to(&Decode::topology),
                Flag{"--out", "OUT.ply", "decoded mesh to write", true, Kind::OutFile}.to(&Decode::out),
                Flag{"--mask", "IDS.txt", "decode only these vertices (the context is then this subset)", false}
                 .to(&Decode::mask),
                Flag{"--context-size", "N",
                 "decode in random groups of N points, each its own context (the paper's chunked decoding; default: "
                 "the whole set, exact)",
                 false}.to(&Decode::contextSize),
                Flag{"--context-seed", "S", "seed of those groups (default 0)", false}.to(&Decode::contextSeed),
                Flag{"--context-mesh", "MESH",
                 "decode against this mesh's vertices instead (e.g. the full topology for a --mask crop): every "
                 "point gets the offset it has in that set (global codes only)",
                 false}.to(&Decode::contextMesh),
                Flag{"--local-code", "B.json", "a second code for the vertices of --local-mask", false}
                 .to(&Decode::localCode),
                Flag{"--local-mask", "IDS.txt", "the vertices that use --local-code", false}.to(&Decode::localMask),
                Flag{"--regions", "R.json", "per-region codes ({\"regions\": {name: [ids]}}, as fit --regions wrote them)",
                 false}.to(&Decode::regions),
                Flag{"--per-vertex", "", "CODE.json holds one code per vertex (as fit --per-vertex wrote it)", false}
                 .to(&Decode::perVertex),
                Flag{"--chunk", "N", "tokens per tile (default 256); the exact full-context result for any N", false}
                 .to(&Decode::chunk),
                Flag{"--memory-budget", "MIB",
                 "keep block inputs in memory up to this size, else recompute them (default 512)", false}
                  .to(&Decode::memoryBudgetMiB),
                Flag{"--blendweights", "W.json", "expression blend weights (disentangled models only)", false}
                 .to(&Decode::blendweights),
                {"--hold-static", "",
                 "with --blendweights: scale the change from the code's own expression by the model's expression "
                 "support, so what no training expression moved stays where it was",
                 false},
                {"--static-threshold", "T",
                 "--hold-static: support (model units) from which a point moves freely (default 1e-3 position_scale)",
                 false},
                Flag{"--reference", "MESH", "print the per-vertex error against this mesh (same vertex count)", false}
                 .to(&Decode::reference)},
               [](const auto& a) {
                 pipeline::DecodeOptions o;
                 holdStaticOptions(a, o.holdStatic, o.staticThreshold);
                 a.into(o);
                 pipeline::runDecode(o);
               }});
  c.back().doc = R"md(The vertices of `MESH` are the canonical positions to decode (any topology,
any density, on the canonical surface); the output keeps its faces (and UVs).

**The decoding context.** The decoder's tokens meet in XCA's sums over the
decoded set, so a point's offset depends (slightly, for a trained model) on
which other points are decoded with it. Three modes:

- default: the whole set is the context, and the result is the exact
  full-context decode for every `--chunk` (tiles only split the arithmetic);
- `--context-size N`: the paper's chunked decoding: the points are split
  into random groups of about N (seeded by `--context-seed`), each decoded
  with only its own group as context. Memory and time per group are fixed;
  the result depends on N and the seed (docs/RESULTS.md measures how much);
- `--context-mesh MESH`: every point is decoded against the vertices of
  `MESH` (MODEL-SPEC "Decoding against a context"): it gets the offset it
  has when `MESH` is decoded, whatever else is decoded with it. A crop
  (`--mask`) decoded against the full topology keeps the full decode's
  offsets, and so does `export-offsets`' map. One global code (or style
  mixing) only.

`--mask IDS.txt` decodes only those vertices (the faces among them are kept,
reindexed); the subset is then the context, unless `--context-mesh` names
the whole topology. `--memory-budget` (MiB, default
512) is how much may be used to keep block inputs (N × w floats); above it
they are recomputed per tile (about twice the time, a few MiB).

Several codes in one decode: `--local-code B.json --local-mask IDS.txt` gives
the listed vertices code B (local codes); `--regions R.json` with a
`{"codes": {name: [...]}}` file decodes per-region codes as `fit --regions`
wrote them; `--per-vertex` reads one code per vertex (named `"0"`, `"1"`, …,
as `fit --per-vertex` writes them). `--reference` prints the mean and max
per-vertex distance to a mesh with the same vertex count.

`--blendweights W.json` (disentangled models, `train --disentangle`) keeps
each code's identity part and replaces its expression part with
`decoder.expression(W)`: `W.json` is `{"blendweights": {"jawOpen": 0.3, …}}`
(a manifest row's form) or a bare `{"jawOpen": 0.3, …}`; names the model
does not know are an error, names not given are 0. Encoding a scan of actor
A and decoding with the blend weights of a frame of actor B's performance
retargets that frame onto A.

**Holding what no expression moves** (`--hold-static`, with
`--blendweights`). The decoder is a learned function: changing only the
expression part also moves, a little, the parts of the face that no
expression moves (at the back of the head, most of it one common
translation; docs/RESULTS.md). A disentangled model trained by
this version carries its **expression support** (`statistics.expression_support`,
one value per canonical vertex: the largest extent that any training
subject's own scans span there, i.e. how far that subject's expressions
moved the vertex; `expression-support` adds it to an older model). With
`--hold-static` each point's change from the code's own expression is
scaled by `w = min(1, support / T)`:

```
out = decode(code) + w * (decode(code with W's expression) - decode(code))
```

so a point that no training expression moved (`w = 0`) stays exactly where
the code's own decode puts it, a point that expressions move by `T` or more
moves as without the flag, and the few in between move part of the way.
`T` (`--static-threshold`, model units) defaults to 1e-3 of the model's
`position_scale` (0.17 mm for the ICT face); raise it for noisy real
scans, whose registration jitter gives every vertex some support. Points of
the canonical topology (the topology's faces equal the canonical's) take
their vertex's support; points of any other topology that of their
closest canonical-surface point. It costs a second decode.
)md";
  c.push_back({"map-topology",
               "project a mesh of another topology onto the model's canonical surface",
               "map-topology --model M --mesh MESH --out MAPPED.ply [--max-distance D]",
               {Flag{"--model", "M", "model file (its canonical surface)", true}.to(&MapTopology::model),
                Flag{"--mesh", "MESH", "a mesh aligned with the canonical, in any topology", true}
                 .to(&MapTopology::mesh),
                Flag{"--out", "MAPPED.ply", "the mesh with its vertices moved to their closest canonical points", true, Kind::OutFile}
                 .to(&MapTopology::out),
                Flag{"--max-distance", "D", "refuse vertices farther than D (default: 10% of position_scale)", false}
                 .to(&MapTopology::maxDistance)},
               [](const auto& a) {
                 pipeline::MapTopologyOptions o;
                 a.into(o);
                 pipeline::runMapTopology(o);
               }});
  c.back().doc = R"md(Projects every vertex of a mesh of another topology (aligned with the
canonical, in model units) onto its closest point on the model's canonical
surface (Embree point queries, `io/embree/`), keeps its faces and writes it
(PLY or OBJ by extension). Prints the mean and max distance; refuses, naming
the worst vertex, when the max exceeds `D` (default 10 % of the model's
`position_scale`). The result's vertices are canonical positions: the
`--topology` of `decode`, or a new topology for training.
)md";
  c.push_back({"mask",
               "vertex indices of a mesh inside a box of half-spaces (for --mask, --local-mask, crops)",
               "mask --mesh MESH --keep \"x>0,y<20\" --out IDS.txt",
               {Flag{"--mesh", "MESH", "the mesh (e.g. the canonical)", true}.to(&Mask::mesh),
                Flag{"--keep", "CONDS", "comma-separated AXIS OP VALUE conditions, all must hold (x>0, z<=-12.5)", true}
                 .to(&Mask::keep),
                Flag{"--out", "IDS.txt", "one vertex index per line", true, Kind::OutFile}.to(&Mask::out)},
               [](const auto& a) {
                 pipeline::MaskOptions o;
                 a.into(o);
                 pipeline::runMask(o);
               }});
  c.back().doc = R"md(The vertices of `MESH` where every comma-separated condition `AXIS OP VALUE`
holds (`OP` one of `<`, `>`, `<=`, `>=`; model units), one index per line:
crops for `encode --mask`, subsets for `decode --mask` and `--local-mask`.
)md";
}

}  // namespace st::cli
