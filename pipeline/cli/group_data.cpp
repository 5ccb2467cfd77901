// The command line, synth ict, synth dense-actor, prepare: data sets and the dataset store.
#include <vector>

#include "model/errors.h"
#include "pipeline/cli/flags.h"
#include "pipeline/data/prepare.h"
#include "pipeline/data/synth.h"
#include "pipeline/report.h"

namespace st::cli {

void addDataCommands(std::vector<Command>& c) {
  using SynthIct = pipeline::SynthIctOptions;
  using SynthDenseActor = pipeline::SynthDenseActorOptions;
  using Prepare = pipeline::PrepareOptions;
  c.push_back({"synth ict",
               "the ICT-bench data set: meshes + manifest with true coefficients (DATA.md)",
               "synth ict --out DIR --count N --seed S [--per-subject K] [--val-count M] [--face-model F]",
               {Flag{"--out", "DIR", "output folder (meshes in DIR/scans, DIR/manifest.json)", true, Kind::OutFolder}
                .to(&SynthIct::out),
                Flag{"--count", "N", "training meshes (default 2000)", false}.to(&SynthIct::count),
                Flag{"--seed", "S", "seed; the same seed gives the same set (default 0)", false}.to(&SynthIct::seed),
                Flag{"--per-subject", "K", "expression draws per identity (default 10)", false}
                 .to(&SynthIct::perSubject),
                Flag{"--val-count", "M", "validation meshes of fresh identities (default N/10)", false}
                 .to(&SynthIct::valCount),
                Flag{"--face-model", "F", "linear face model (default: the bundled ICT-FaceKit model)", false}
                 .to(&SynthIct::faceModel)},
               [](const auto& a) {
                 pipeline::SynthIctOptions o;
                 o.report = pipeline::stderrReport();
                 a.into(o);
                 pipeline::runSynthIct(o);
               }});
  c.back().doc = R"md(The ICT-bench distribution of DATA.md from the bundled ICT-FaceKit model
(`data/ict-face/ict-face-model.safetensors`): identity coefficients
`a ~ N(0, 1)^100` clipped to [−3, 3], one per subject; each of the 57
blendshapes active with probability 0.1 at weight U(0, 1). `N` training
meshes (default 2000) in subjects of `K` expression draws (default 10), then
`M` validation meshes (default N/10) of fresh subjects: the split is by
subject. Writes `DIR/neutral.ply` (the canonical, with faces),
`DIR/scans/sSSSS_eEE.ply` (vertices only, canonical order, mm) and
`DIR/manifest.json` (DESIGN.md's manifest; each scan also carries its true
`identity_coefficients` and its nonzero `blendweights`). The same seed gives
the same files for any thread count.
)md";
  c.push_back({"synth dense-actor",
               "24 dense (>= 500k vertices) scans of one actor with synthetic fine detail",
               "synth dense-actor --out DIR --seed S [--vertices N] [--count K] [--face-model F]",
               {Flag{"--out", "DIR", "output folder (meshes in DIR/scans, DIR/manifest.json)", true, Kind::OutFolder}
                .to(&SynthDenseActor::out),
                Flag{"--seed", "S", "seed (identity, expressions, detail); default 0", false}
                 .to(&SynthDenseActor::seed),
                Flag{"--vertices", "N", "subdivide until at least N vertices (default 500000)", false}
                 .to(&SynthDenseActor::vertices),
                Flag{"--count", "K", "number of scans (default 24)", false}.to(&SynthDenseActor::scans),
                Flag{"--face-model", "F", "linear face model (default: the bundled ICT-FaceKit model)", false}
                 .to(&SynthDenseActor::faceModel)},
               [](const auto& a) {
                 pipeline::SynthDenseActorOptions o;
                 o.report = pipeline::stderrReport();
                 a.into(o);
                 pipeline::runSynthDenseActor(o);
               }});
  c.back().params = {{"scans", "--count"}};
  c.back().doc = R"md(The stand-in for the paper's 24 dense scans of one actor (DATA.md), labelled
for what it is: synthetic detail on real geometry. One ICT identity and `K`
expression draws (default 24); the coarse meshes are subdivided linearly (edge
midpoints) until at least `N` vertices (default 500,000: 3 levels, 714,062
vertices and 1,426,432 triangles), which keeps the correspondence; then fine
detail along the dense canonical's normals, a deterministic function of
(canonical position, blend weights, seed): a pore field (value noise, 0.8 mm
base wavelength, ~0.1 mm) plus forehead lines with the brow-raise blendshapes
(9 mm apart, up to 0.8 mm) and crow's feet with eyeSquint_L/R (up to 0.5 mm).
Writes `DIR/neutral.ply` (dense canonical, with faces), `DIR/scans/dense_KK.ply`
and `DIR/manifest.json` (topology `face-dense`, all scans `train`). Memory
does not grow with the number of scans (docs/PERFORMANCE.md).
)md";
  c.push_back({"prepare",
               "validate scans, build the canonical surface, normalisation and the dataset store",
               "prepare --manifest M.json --out STORE [--canonical mean|manifest] [--seed S]",
               {Flag{"--manifest", "M.json", "the scans (DESIGN.md's manifest)", true}.to(&Prepare::manifest),
                Flag{"--out", "STORE", "store folder to write (an earlier store there is replaced)", true, Kind::OutFolder}
                 .to(&Prepare::out),
                Flag{"--canonical", "mean|manifest",
                 "canonical positions: mean of the training scans (default) or the manifest's canonical mesh", false}
                  .to(&Prepare::canonical),
                Flag{"--seed", "S", "seed of the stored vertex order (default 0)", false}.to(&Prepare::seed)},
               [](const auto& a) {
                 pipeline::PrepareOptions o;
                 o.report = pipeline::stderrReport();
                 a.into(o);
                 pipeline::runPrepare(o);
               }});
  c.back().doc = R"md(Validates the manifest and every scan (vertex counts per topology, finite
coordinates), builds each topology's canonical surface (the mean of its
training scans, or the manifest's canonical mesh with `--canonical manifest`;
faces from the canonical mesh or the topology's first scan; every topology
other than the first scan's is projected onto that main canonical surface, so
all topologies share one canonical space), the
normalisation (position centre and scale from the main canonical's bounding
box, offset scale = RMS of the training offsets) and the dataset store: each
scan's float32 offsets in one fixed random vertex order per topology, so a
random decoder batch is a contiguous read, with a checksum per scan. Scans are
streamed a few at a time (memory does not grow with the data set); the store
is built in `STORE.tmp.PID` and renamed into place, replacing an earlier store
(never another folder). Format: `io/dataset_store.h`.
)md";
}

}  // namespace st::cli
