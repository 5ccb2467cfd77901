// The command line, evaluate, baseline pca, baseline implicit: held-out fidelity and the baselines.
#include <cmath>
#include <csignal>
#include <vector>

#include "model/errors.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/cli/flags.h"
#include "pipeline/eval/evaluate.h"
#include "pipeline/report.h"

namespace st::cli {

void addEvalCommands(std::vector<Command>& c) {
  using Evaluate = pipeline::EvaluateOptions;
  using Pca = pipeline::PcaOptions;
  using Implicit = pipeline::ImplicitOptions;
  c.push_back({"evaluate",
               "per-vertex reconstruction error of a model on a manifest's scans, in mm",
               "evaluate --model M --manifest F [--split train|val|test|all] [--json OUT] [--limit N] "
               "[--mask IDS.txt] [--landmarks IDS.txt | --markers N] [--points N] [--fit N] [--context-size N] "
               "[--encoder-set T]",
               {Flag{"--model", "M", "model file", true}.to(&Evaluate::model),
                Flag{"--manifest", "F", "scans in the model's canonical topology", true}.to(&Evaluate::manifest),
                Flag{"--split", "NAME", "train, val, test or all (default all)", false}.to(&Evaluate::split),
                Flag{"--json", "OUT", "statistics and per-scan rows as JSON", false, Kind::OutFile}.to(&Evaluate::json),
                Flag{"--limit", "N", "at most N scans, evenly spread (default: all)", false}.to(&Evaluate::limit),
                Flag{"--mask", "IDS.txt", "partial input: encode only these vertices; errors split visible / completed",
                 false}.to(&Evaluate::mask),
                Flag{"--landmarks", "IDS.txt", "sparse input: these vertices only (e.g. data/ict-face/landmarks68.txt)",
                 false}.to(&Evaluate::landmarks),
                Flag{"--markers", "N", "sparse input: N dart-thrown markers (inside --mask)", false}
                 .to(&Evaluate::markers),
                Flag{"--marker-seed", "S", "seed of the marker layout (default 0)", false}.to(&Evaluate::markerSeed),
                Flag{"--points", "N", "a random subset of N encoder points", false}.to(&Evaluate::points),
                Flag{"--points-seed", "S", "seed of that subset (default 0)", false}.to(&Evaluate::pointsSeed),
                Flag{"--fit", "N", "refine every code by N iterations of fit (reports the time per scan); implicit models: the "
                                "code fit's iterations (200 without --fit); --swap-expressions: A's identity, at its "
                                "own blend weights", false}.to(&Evaluate::fitIterations),
                Flag{"--context-size", "N", "decode in random groups of N points (the paper's chunked decoding)", false}
                 .to(&Evaluate::contextSize),
                Flag{"--context-radius", "R", "spatial context experiment: each probe decoded with the points within R",
                 false}.to(&Evaluate::contextRadius),
                Flag{"--probes", "N", "probe vertices per scan for --context-radius (default 200)", false}
                 .to(&Evaluate::probes),
                Flag{"--perturb", "KIND=X", "perturbed canonical: scale=S, rotate=DEG (about y) or noise=A (smooth)",
                 false}.to(&Evaluate::perturb),
                Flag{"--resample", "KIND", "topology transfer: scans resampled by subdivide or poisson=N, then encoded "
                                       "and decoded at the new points", false}.to(&Evaluate::resample),
                Flag{"--encoder-set", "T", "baselines: fitted at transformer T's encoder samples (within --mask) "
                                       "instead of the vertices, the transformer's input", false}
                                        .to(&Evaluate::encoderSet),
                Flag{"--error-map", "PREFIX", "PREFIX.mean.ply/.png and PREFIX.worst.ply/.png: per-vertex error maps",
                 false, Kind::OutPrefix}.to(&Evaluate::errorMap),
                Flag{"--max-error", "E", "top of the error maps' colour scale in mm (default: p95 of the mean map)",
                 false}.to(&Evaluate::maxError),
                Flag{"--swap-expressions", "", "disentangled models, synth data: identity of each scan + blend weights "
                                           "of another subject's vs the generator's mesh", false}
                                            .to(&Evaluate::swapExpressions),
                Flag{"--pool-identity", "", "--swap-expressions: A's identity pooled (averaged) over all its subject's "
                                        "scans in the split, as training pools them", false}
                                         .to(&Evaluate::poolIdentity),
                Flag{"--fit-per-vertex", "",
                 "--swap-expressions --fit N: then N iterations of per-vertex identity codes; the swap gives each "
                 "vertex's code B's expression",
                 false}.to(&Evaluate::fitPerVertex),
                Flag{"--fit-subject", "", "--swap-expressions --fit N: fit A's identity jointly to all its subject's "
                                      "scans in the split, each at its own blend weights", false}
                                       .to(&Evaluate::fitSubject),
                Flag{"--local-prior", "W", "--fit-per-vertex: pull the per-vertex codes toward the global fit "
                                       "(as fit --local-prior; default 0)", false}.to(&Evaluate::localPrior).atLeast(0),
                Flag{"--static-threshold", "T",
                 "--swap-expressions: the threshold of the held scores (as decode --hold-static's; default 1e-3 "
                 "position_scale)",
                 false}.to(&Evaluate::staticThreshold).above(0),
                Flag{"--face-model", "F", "the generator for --swap-expressions (default: the bundled ICT model)", false}
                 .to(&Evaluate::faceModel),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&Evaluate::chunk)},
               [](const auto& a) {
                 pipeline::EvaluateOptions o;
                 o.report = pipeline::stderrReport();
                 o.summary = pipeline::stdoutReport();
                 a.into(o);
                 if (o.fitPerVertex && (!o.swapExpressions || o.fitIterations <= 0))
                   throw ValueError("--fit-per-vertex goes with --swap-expressions and --fit N");
                 if (o.fitSubject && (!o.swapExpressions || o.fitIterations <= 0))
                   throw ValueError("--fit-subject goes with --swap-expressions and --fit N");
                 if (o.swapExpressions)
                   pipeline::runExpressionSwap(o);
                 else
                   pipeline::runEvaluate(o);
               }});
  c.back().doc = R"md(Encodes every scan of the split (default all) with the model's encoder set,
decodes it at every canonical vertex and measures the per-vertex Euclidean
error in mm (the manifest's and the model's units are converted). Prints the
mean, median, std, 95th percentile and max over all vertices of all scans;
`--json OUT` holds them (`mean_mm`, `median_mm`, `std_mm`, `p95_mm`,
`max_mm`, `scans`, `vertices`) and `per_scan` rows (`path`, `subject`,
`expression`, `split`, `mean_mm`, `median_mm`, `p95_mm`, `std_mm`, `rms_mm`,
`max_mm`). `--error-map PREFIX` writes the per-vertex error averaged over
the scans (`PREFIX.mean.ply`, the canonical with vertex colours, and
`PREFIX.mean.png`, a front render with a labelled colour bar) and the same
for the scan with the largest mean error (`PREFIX.worst.*`); the scale runs
from 0 to `--max-error` mm (default: the 95th percentile of the mean map). Scans must be in the
model's canonical topology (map others with `map-topology` first). On a
store's val split it reproduces `train`'s final validation error.

The same options as `encode` choose what the encoder sees (`--mask`,
`--landmarks`, `--markers`, `--points` and their seeds), so one command
measures completion from partial input, sparse landmarks or markers, and
the error against the number of encoded points. With `--mask` the error is
also given over the masked-in (visible) and the other (completed) vertices
(`visible_mean_mm`, `hidden_mean_mm`). `--fit N` refines each code with N
iterations of `fit` (global) and reports the fit time per scan;
`--context-size N` decodes in the paper's random groups of N points.
`--limit N` evaluates N scans spread evenly over the split. The JSON adds
`encoder_points` (tokens per encode) and the keys of the options used.

Two of the paper's experiments are options: `--context-radius R` (Fig. 10,
spatial context) decodes each of `--probes N` (default 200, the same
vertices in every scan) with only the canonical points within R (model
units) of it as the decoder's context, and measures the error at the probes
(the JSON adds `context_radius`, `probes`, `context_points`: the mean
context size). `--perturb KIND=X` (Fig. 16) gives the encoder and the
decoder perturbed canonical positions while the targets stay the scans:
`scale=S` about `position_center`, `rotate=DEG` about the vertical axis
through it, `noise=A` a smooth non-rigid field of amplitude A (three
sinusoids with wavelengths of about the model's size). `--resample KIND`
(topology transfer) gives every scan another topology first: `subdivide`
(each triangle split in four at its edge midpoints) or `poisson=N` (N
Poisson-disk samples of the canonical surface, a remeshing); the encoder
sees all the new points, the decoder decodes them, and the error is
measured there. The baselines (`baseline pca`, `baseline implicit`) take none of these.

A baseline fits its coefficients (PCA) or code (implicit MLP) to the
vertices it is given, all of them by default, while a transformer trained
with `--encoder-samples N` encodes from its N fixed surface samples only.
`--encoder-set T` (baselines only) gives the baseline what transformer `T`'s
encoder sees instead: T's samples, with the model and the scan interpolated
barycentrically there (with `--mask`, the samples whose triangle lies inside
it, as for T). T must have the baseline's topology; the error is still
measured at every vertex, `encoder_points` counts the samples and the JSON
adds `encoder_set`. Not with `--landmarks`, `--markers` or `--points`, which
are already every model's input.

`--swap-expressions` (disentangled models, data with known coefficients such
as `synth ict`): for each scan A of the split and the scan B half-way round
the list from it (in synth's order, another subject), decodes
A's encoded identity with B's blend weights and compares it with the
generator's mesh for (A's identity coefficients, B's blend weights), built
from `--face-model` (default the bundled ICT-FaceKit model; each scan is
first checked to be reproduced by its own coefficients). Prints the mean,
median and p95 error, how far the swap moved the vertices that no
blendshape of the face model moves (expected ~0) and how much of that is
one common translation of them (the norm of their mean displacement,
averaged over the pairs), and the mean error of A
decoded with its own blend weights against its scan. It also scores the
transfer onto A's scan (what `retarget --scans` writes): A's scan plus the
decoded change from A's blend weights to B's, against the same generator
mesh, which measures the decoded change of expression alone, and how far the
generator moves A on average (the size of the change; also the error of
leaving A as it is). The transfer is scored twice: with A's own decode from
its blend weights (they are known, as for a neutral scan), and from the
encoder's expression part (they are not). `--fit N` first refines
A's identity by N iterations of `fit --blendweights` (A's weights, all
vertices) and reports the fit time per scan; with `--fit-per-vertex`
the global fit is followed by N iterations of per-vertex identity codes
(`fit --per-vertex --blendweights`), and the swap gives every vertex's
code B's expression part; `--local-prior W` pulls those codes toward the
global fit (as `fit --local-prior`); `--fit-subject` fits A's identity to
every scan of A's subject in the split at once, each at its own blend weights
(as `fit --target A1,A2 --blendweights W1,W2`; A's own decode is still
scored at A's scan, `fit_subject_scans` says over how many scans on
average). `--pool-identity` gives A the
mean identity part over all scans of A's subject in the split (not only
those `--limit` keeps), as `encode --mesh A1.ply,A2.ply,...` does; the
output says over how many scans on average. `--json` keeps
`swap_mean_mm`, `swap_median_mm`, `swap_p95_mm`, `static_vertices`,
`static_move_mm`, `static_shift_mm`, `own_mean_mm`, `transfer_mean_mm`,
`transfer_median_mm`, `transfer_p95_mm`, `transfer_encoded_mean_mm`,
`change_mean_mm`, `pooled_scans` (1 without `--pool-identity`),
`fit_iterations`, `fit_per_vertex`, `local_prior`, `fit_subject_scans` (and `fit_seconds_per_scan`). When the model has an
expression support, the swap and the transfer are also scored held to it
(`decode --hold-static` at the default threshold: A's own decode plus `w`
times the change; `--static-threshold T` sets the threshold), with
`held_swap_mean_mm`, `held_swap_median_mm`,
`held_swap_p95_mm`, `held_transfer_mean_mm`, `held_static_move_mm` and
`static_threshold` in the JSON.
)md";
  c.back().needs = {{"--pool-identity", "--swap-expressions"},
                    {"--fit-per-vertex", "--swap-expressions"},
                    {"--fit-subject", "--swap-expressions"},
                    {"--local-prior", "--fit-per-vertex"},
                    {"--static-threshold", "--swap-expressions"}};
  c.push_back({"baseline pca",
               "the PCA baseline (a linear 3DMM) of a store's training scans, by randomized SVD (exact for few scans); "
               "evaluate reads it",
               "baseline pca --data STORE --out PCA.safetensors [--components K]",
               {Flag{"--data", "STORE", "the dataset store (prepare); its training scans of the first topology", true}
                .to(&Pca::data),
                Flag{"--out", "PCA.safetensors", "a linear shape model: the mean and K modes scaled to N(0, 1) coefficients",
                 true, Kind::OutFile}.to(&Pca::out),
                Flag{"--components", "K", "modes (default 64, the transformer's code size)", false}
                 .to(&Pca::components),
                Flag{"--oversampling", "P", "extra random directions of the range finder (default 10)", false}
                 .to(&Pca::oversampling),
                Flag{"--power-iterations", "Q", "power iterations of the range finder (default 3)", false}
                 .to(&Pca::powerIterations),
                {"--seed", "S", "seed of the random directions (default 0)", false},
                Flag{"--similarity", "", "the first 6 modes: a translation along and a scaling of each axis (posed "
                                     "bodies of several heights)",
                 false}.to(&Pca::similarity),
                Flag{"--regions", "R", "a local basis: R regions of the canonical (k-means), each with its share of the "
                                   "modes (default 1)",
                 false}.to(&Pca::regions),
                Flag{"--region-softness", "S", "width of the regions' Gaussian blend, x position_scale (default 0.2; "
                                           "0: hard regions)",
                 false}.to(&Pca::regionSoftness),
                Flag{"--mirror", "", "the scans' mirror images join them (the canonical must be mirror-symmetric): "
                                 "an expression seen on one side is learnt on both",
                 false}.to(&Pca::mirror)},
               [](const auto& a) {
                 pipeline::PcaOptions o;
                 o.report = pipeline::stderrReport();
                 a.into(o);
                 o.seed = long(toSeed(a));
                 pipeline::runBaselinePca(o);
               }});
  c.back().doc = R"md(`--similarity`: the first 6 modes are a translation along and a scaling of
each axis about the canonical's centre (orthonormalised), scaled by the
scans' spread along them, and the principal directions of what they leave
fill the rest: posed bodies of different heights and placements need no
modes of their own for that. `--regions R`: a local basis; the canonical
surface is split into R regions (k-means of its positions, seeded), blended
by Gaussian weights of width S x `position_scale` (default 0.2; 0: hard
regions), the components shared out evenly, each region's the principal
directions of the scans multiplied by its weights, so that where the scans
are few each region combines its modes on its own. `--mirror`: every
training scan's mirror image joins the data (its offsets from the mean,
reflected across the canonical's plane of symmetry: at each vertex, the
offsets at its mirror image on the surface, the component across the plane
negated), so that an expression the scans show on one side is in the basis
on both; the scans and their images span twice the modes. The canonical
must be mirror-symmetric (the plane through its bounding box's centre,
normal to one axis, that maps its vertices onto its surface best: within
0.1 % of its size on average and 2 % at most), which a store's default
canonical, the scans' mean, is only for a symmetric subject:
`prepare --canonical manifest` with a symmetric template. The mean stays the
scans' own. These are the bases `train --linear` puts under the network.

The PCA baseline (a linear 3DMM) of a store's training scans of its first
topology: the mean shape and the top K (default 64, the transformer's code
size) principal directions, by a randomized SVD (Gaussian range finder with
P = 10 extra directions and Q = 3 power iterations, Halko, Martinsson & Tropp
2011) that streams the scans from the store in passes, so memory is
O(K x 3V) whatever the scan count. Where the scans number at most
2 (K + P) (a per-actor set of a few dozen scans; with `--mirror`, the scans
and their images; with `--regions`, K is each region's share), it is exact
instead, and several times faster: the scans in memory (in float, no more
than the range finder's K + P columns in double), the eigenvectors of their
scan-by-scan Gram matrix, and the modes from those, in 2 products where the
range finder takes 8; `--oversampling`, `--power-iterations` and `--seed`'s
random directions then do not matter (`--seed` still places the regions).
The summary line says which it used. The file is a linear shape model
(`neutral` = the mean, `identity` = the modes scaled by their standard
deviations, no expression modes: the format of the bundled face model).
`evaluate --model PCA.safetensors` reads it: each scan's coefficients are
fitted by least squares (a 1e-6 ridge) on what a transformer's encoder
would see (all vertices, `--mask`, `--landmarks`), and the reconstruction is
measured at every vertex, with the same statistics, JSON and error maps.
Tested against an exact SVD; docs/RESULTS.md holds its figures beside the
learned models'.
)md";
  c.push_back({"baseline implicit",
               "the implicit per-point MLP baseline (DeepSDF-style auto-decoder, no attention); evaluate fits its codes",
               "baseline implicit --data STORE --out IMPLICIT.safetensors [--steps N] [--time-limit SECONDS]",
               {Flag{"--data", "STORE", "the dataset store (prepare); its training scans, every topology", true}
                .to(&Implicit::data),
                Flag{"--out", "IMPLICIT.safetensors", "the network, the training codes and the canonical surface", true, Kind::OutFile}
                 .to(&Implicit::out),
                Flag{"--code-size", "C", "code size (default 64, the transformer's)", false}.to(&Implicit::codeSize),
                Flag{"--width", "W", "hidden width (default 256)", false}.to(&Implicit::width),
                Flag{"--layers", "L", "Linear layers (default 8)", false}.to(&Implicit::layers),
                Flag{"--skip", "K", "the layer that takes the input again (default 4; 0: none)", false}
                 .to(&Implicit::skip),
                Flag{"--steps", "N", "training steps (default 20000)", false}.to(&Implicit::steps),
                Flag{"--time-limit", "SECONDS", "stop after this long (then write the model)", false}
                 .to(&Implicit::timeLimit),
                Flag{"--batch", "K", "scans per step (default 8)", false}.to(&Implicit::batch),
                Flag{"--points", "N", "points per scan per step (default 1000)", false}.to(&Implicit::points),
                Flag{"--lr", "RATE", "Adam rate of the network (default 5e-4)", false}.to(&Implicit::lr),
                Flag{"--code-lr", "RATE", "Adam rate of the training codes (default 1e-3)", false}
                 .to(&Implicit::codeLr),
                Flag{"--warmup", "N", "linear warm-up steps (default 100)", false}.to(&Implicit::warmup),
                Flag{"--lr-half-life", "N", "both rates halve every N steps after warm-up (default 20000)", false}
                 .to(&Implicit::halfLife),
                Flag{"--code-regularisation", "L", "the code prior lambda |z|^2 per scan (default 1e-4)", false}
                 .to(&Implicit::codeRegularisation),
                {"--seed", "S", "seed of the weights, codes and batches (default 0)", false},
                Flag{"--log-json", "FILE", "one JSON line per step: step, loss, elapsed_s", false, Kind::OutFile}
                 .to(&Implicit::logJson)},
               [](const auto& a) {
                 pipeline::ImplicitOptions o;
                 o.report = pipeline::stderrReport();
                 a.into(o);
                 o.seed = long(toSeed(a));
                 o.stop = &gStop;
                 std::signal(SIGINT, onInterrupt);
                 const pipeline::ImplicitTrainResult r = pipeline::runBaselineImplicit(o);
                 std::signal(SIGINT, SIG_DFL);
                 if (r.interrupted) throw Interrupted{};
               }});
  c.back().doc = R"md(The implicit per-point MLP baseline, DeepSDF-style (Park et al. 2019) but
for offsets: `offset(p, z) = offset_scale * f([p~ ; z])`, with `p~` the
store's normalised canonical position and `f` L = 8 Linear layers of width
256 (ReLU after all but the last, `Linear(256 -> 3)`); layer K = 4 takes the
input again (`[h ; p~ ; z]`, the layer before it being narrower by 3 + C).
No attention and no encoder: every point is decoded on its own. It is an
auto-decoder: each training scan has a free code (C = 64 by default,
initialised N(0, 1/C), with the prior `L |z|^2`, L = 1e-4), learned with the
network by Adam (rates 5e-4 and 1e-3, warm-up, halving every
`--lr-half-life` steps), on random windows of `--points` rows of `--batch`
scans per step read from the store like `train` (every topology, each scan
on its own). Progress prints the steps, the loss, the RMS point error in the
store's units, the rate and the ETA; Ctrl-C writes nothing. The file holds
`implicit.layers.<l>.weight/bias`, `implicit.training_codes` [N, C],
`canonical.vertices/faces` and `__metadata__["shape_transformer_implicit"]`
(format `shape-transformer-implicit/1`, the sizes, the normalisation).

`evaluate --model IMPLICIT.safetensors` fits a code per scan: Adam on the
code alone (rate 0.02 falling to a tenth, the same prior, from the training
codes' mean), `--fit N` iterations (default 200) on a fresh random subset of
2,000 of the seen vertices (all, `--mask` or `--landmarks`) per iteration,
then decodes every vertex; the fit time per scan is reported.
)md";
}

}  // namespace st::cli
