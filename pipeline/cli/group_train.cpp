// The command line, train: a model from a dataset store.
#include <csignal>
#include <string>
#include <vector>

#include "model/errors.h"
#include "pipeline/cli/flags.h"
#include "pipeline/report.h"
#include "pipeline/train/train.h"

namespace st::cli {

void addTrainCommands(std::vector<Command>& c) {
  using Train = pipeline::TrainOptions;
  c.push_back({"train",
               "train a model on a dataset store (the TBB training graph)",
               "train --data STORE --out M.safetensors [--config C.json] [--steps N] [--time-limit SECONDS] [--seed S] "
               "[--checkpoint-dir D] [--resume] [--log-json FILE] ...",
               {Flag{"--data", "STORE", "the dataset store written by prepare", true}.to(&Train::data),
                Flag{"--out", "M.safetensors", "the trained model (and M.curves.svg beside it)", true, Kind::OutFile}
                 .to(&Train::out),
                Flag{"--config", "C.json", "model architecture (MODEL-SPEC keys; default w 64, 4 + 4 blocks, code 64)", false}
                 .to(&Train::config),
                Flag{"--init", "M.safetensors", "start from this model's weights (fine-tuning; same canonical surface)",
                 false}.to(&Train::init),
                Flag{"--steps", "N", "training steps (default 2000)", false}.to(&Train::steps),
                Flag{"--time-limit", "SECONDS", "stop after this long (then validate and write the model)", false}
                 .to(&Train::timeLimit),
                Flag{"--seed", "S", "seed of the weights, samples and batches (default 0)", false}.to(&Train::seed),
                Flag{"--batch", "K", "scans per step (default 8)", false}.to(&Train::batch),
                Flag{"--encoder-samples", "N", "dart-thrown encoder samples on the canonical surface (default 20000)", false}
                 .to(&Train::encoderSamples),
                Flag{"--decoder-points", "N", "decoder points per scan per step (default 20000; all when fewer)", false}
                 .to(&Train::decoderPoints),
                Flag{"--lr", "RATE", "AdamW learning rate (default 3e-4; 1e-3 stalls the default model)", false}
                 .to(&Train::learningRate),
                Flag{"--warmup", "N", "linear warm-up steps (default 100)", false}.to(&Train::warmup),
                Flag{"--lr-half-life", "N", "the rate halves every N steps after warm-up (default 3000)", false}
                 .to(&Train::lrHalfLife),
                Flag{"--weight-decay", "W", "AdamW decoupled weight decay on matrices (default 0)", false}
                 .to(&Train::weightDecay),
                {"--loss", "squared|distance", "mean squared offset error, or mean per-point distance (default squared)",
                 false},
                Flag{"--val-every", "N", "validate every N steps (default: automatic, below; also at the first and last)", false}
                 .to(&Train::valEvery),
                Flag{"--val-scans", "N", "validation scans used during training (default 32; the last step uses all; 0: all)",
                 false}.to(&Train::valScans),
                Flag{"--patience", "N", "early stop after N validations without improvement, best weights kept (default off)",
                 false}.to(&Train::patience),
                Flag{"--checkpoint-dir", "D", "write checkpoints there (atomically)", false, Kind::OutFolder}
                 .to(&Train::checkpointDir),
                Flag{"--checkpoint-every", "N", "steps between checkpoints (default 100)", false}
                 .to(&Train::checkpointEvery),
                Flag{"--keep", "K", "checkpoints kept (default 3)", false}.to(&Train::keep),
                Flag{"--resume", "", "continue from the newest checkpoint in --checkpoint-dir", false}
                 .to(&Train::resume),
                Flag{"--log-json", "FILE", "one JSON object per step: step, loss, lr, val_mm when validated", false, Kind::OutFile}
                 .to(&Train::logJson),
                Flag{"--uv-mesh", "MESH",
                 "the canonical topology with UVs: stored in the model (export-offsets then needs no --uv-mesh)",
                 false}.to(&Train::uvMesh),
                Flag{"--memory-limit", "MIB", "bound the resident memory (sets the batches in flight; a step's gradient "
                                          "groups, or its scans, go through the engine in turn where they do not "
                                          "fit at once; per rank under mpirun)",
                 false}.to(&Train::memoryLimitMiB),
                Flag{"--target-cache", "MIB", "keep the scans' encoder targets in memory once computed, up to MIB "
                                          "(default: up to 1024, a quarter of --memory-limit; 0: recompute them "
                                          "on every visit)",
                 false}.to(&Train::targetCacheMiB).atLeast(0),
                Flag{"--gradient-groups", "G", "sum each step's gradient over G fixed groups of its scans: the same "
                                           "weights for any thread or MPI rank count up to G (default: plain and "
                                           "linear-basis steps of at least 4 scans 4 to 8 groups by their size, "
                                           "smaller ones 1; the other losses 8; 8 under mpirun)",
                 false}.to(&Train::gradientGroups).atLeast(1),
                Flag{"--chunk", "N", "tokens per tile of the engine (default 256)", false}.to(&Train::chunk),
                Flag{"--disentangle", "", "identity/expression variant: one identity per subject, the expression "
                                      "from the scans' blend weights (identity_code_size: default half the code)",
                 false}.to(&Train::disentangle),
                Flag{"--vary-sampling", "", "per scan and step: the encoder on the samples or a vertex window, the "
                                        "decoder on a vertex window or area-uniform points (other topologies)",
                 false}.to(&Train::varySampling),
                Flag{"--code-table", "", "a learned code per training scan (the identity per subject with "
                                     "--disentangle) for the decoder, the encoder trained to estimate it",
                 false}.to(&Train::codeTable),
                Flag{"--code-lr", "RATE", "Adam rate of the --code-table codes (default 3e-2)", false}
                 .to(&Train::codeLr),
                Flag{"--augment-blend", "P", "replace each training scan with probability P by its variance-preserving "
                                         "blend with another (new shapes; default 0)",
                 false}.to(&Train::augmentBlend),
                Flag{"--expression-delta", "W", "with --disentangle: weight W of matching the decoded change between a "
                                            "subject's two scans to their change (default 0)",
                 false}.to(&Train::expressionDelta),
                Flag{"--linear", "L", "a residual over a linear basis (format 2): the code's first L entries are the "
                                  "coefficients of the training scans' principal modes, the network learns what they "
                                  "leave (default 0: none)",
                 false}.to(&Train::linear),
                Flag{"--linear-similarity", "", "with --linear: the basis' first 6 modes are the similarity directions "
                                            "(baseline pca --similarity)",
                 false}.to(&Train::linearSimilarity),
                Flag{"--linear-regions", "R", "with --linear: a local basis of R regions (baseline pca --regions)", false}
                 .to(&Train::linearRegions),
                Flag{"--linear-mirror", "", "with --linear: the scans' mirror images join them (baseline pca --mirror)",
                 false}.to(&Train::linearMirror),
                Flag{"--linear-region-seed", "S", "with --linear-regions: the regions' k-means seed (default: --seed)",
                 false}.to(&Train::linearRegionSeed).atLeast(0),
                Flag{"--linear-softness", "S", "with --linear-regions: the regions' blend width (baseline pca "
                                           "--region-softness; default 0.2)",
                 false}.to(&Train::linearSoftness)},
               [](const auto& a) {
                 pipeline::TrainOptions o;
                 o.report = pipeline::stderrReport();
                 // no recipe flag at all: train chooses one from the store (and prints it)
                 static const char* recipeFlags[] = {
                     "--config", "--init", "--steps", "--batch", "--encoder-samples", "--decoder-points", "--lr",
                     "--warmup", "--lr-half-life", "--weight-decay", "--loss", "--disentangle", "--vary-sampling",
                     "--code-table", "--code-lr", "--augment-blend", "--expression-delta", "--linear",
                     "--linear-similarity", "--linear-regions", "--linear-softness", "--linear-mirror", "--linear-region-seed", "--resume"};
                 o.autoRecipe = std::none_of(std::begin(recipeFlags), std::end(recipeFlags),
                                             [&](const char* f) { return a.count(f) > 0; });
                 a.into(o);
                 const std::string loss = a.count("--loss") ? get(a, "--loss") : "squared";
                 if (loss != "squared" && loss != "distance")
                   throw UsageError("--loss must be squared or distance, not '" + loss + "'");
                 o.distanceLoss = loss == "distance";
                 o.stop = &gStop;
                 // Ctrl-C, and the signals a batch system sends before it ends a job (SIGTERM;
                 // SIGUSR1, which mpirun forwards to every rank): stop after the step, checkpoint
                 for (const int sig : {SIGINT, SIGTERM, SIGUSR1}) std::signal(sig, onInterrupt);
                 const pipeline::TrainResult r = pipeline::runTrain(o);
                 for (const int sig : {SIGINT, SIGTERM, SIGUSR1}) std::signal(sig, SIG_DFL);
                 if (r.interrupted) throw Interrupted{};
               }});
  c.back().doc = R"md(**With no recipe flag** (none of `--config`, `--init`, `--steps`, `--batch`,
the point counts, the rate options, `--loss`, the variants, `--linear*`,
`--resume`), `train` picks the recipe for the store, prints one
`train: recipe:` line per choice as it makes it and records the options and
those lines in the model (`__metadata__["training_recipe"]`). Each basis of
the checks below is announced (`train: recipe: checking ...`) before it is
built, and Ctrl-C or SIGTERM ends the choice there, with nothing written; so
does a stop while the chosen basis is built (before its decomposition, or
when it ends). For a store of one topology with 3 or more training scans: a linear basis of 64 modes (format 2, below).
When the training scans span fewer modes than the code (scans - 1 < 64), the
checks below fit a basis to half the training scans (alternate scans, or
whole subjects when there are several) and measure it on the other half,
both ways round: the scans' mirror images are taken when the canonical is
mirror-symmetric and the check says they generalise (the scans and their
images then span 2 (scans - 1) modes); the basis is split into
`ceil(64 / span)` regions (the dense actor's 24 scans with their images: 2;
without: 3); and the regions' partition is the k-means seed (of 0-5) whose
basis fits the other half best. With more scans than that: the
similarity directions when they fit half the training subjects' scans
better after fitting the other half (both ways round). Always: no network
steps, because on every benchmark of the project the network's corrective
over the basis raised the held-out error (docs/RESULTS.md). Several
topologies train the network alone with 16 scans x (64 + 64) points per
step and `--augment-blend 1`. `--time-limit` bounds the network steps either
way; the checks and the basis come before them and are not counted (with
2 cores: ICT-bench's 15 s, the dense actor's 2.5 minutes in all).

**A residual over a linear basis** (`--linear L`): the fresh model is of
format 2 (MODEL-SPEC "Linear basis"). Its basis is `baseline pca` of the
store's training scans with L components (`--linear-similarity`:
`--similarity`; `--linear-regions R`, `--linear-softness S`: `--regions`,
`--region-softness`; `--linear-region-seed S`: the regions' `--seed`, default
`--seed`; `--linear-mirror`: `--mirror`); every scan's coefficients are fitted at all its
vertices, the network is trained on what they leave (its `offset_scale` is
that residual's RMS) with the code `[coefficients ; encoder code[L, C)]`,
and its output head starts at zero, so `--steps 0` writes the linear model
itself. With L equal to the code size the encoder is not trained. Needs a
store of one topology; not with `--disentangle` or `--code-table`. An
`--init` or resumed model keeps its own basis.

Trains a model on a store written by `prepare`, through a oneTBB flow graph
(`pipeline/train/step_graph.h`): a source of step plans, a `limiter_node` that
admits a bounded number of batches, batch assembly (positioned reads of just
the rows a batch needs, so resident memory does not grow with the store), a
`sequencer_node` that restores step order, the trainer, and the progress,
`--log-json` and checkpoint sinks, which run beside the trainer.

- **Model.** A fresh model for the store's canonical surface and
  normalisation (`--config` sets the architecture; MODEL-SPEC keys), seeded.
- **Fine-tuning** (`--init M0.safetensors`). Starts from that model's
  weights, architecture, normalisation and canonical surface instead of a
  fresh model: a per-actor model from a general face model, or a second
  schedule on a trained one. The store's canonical surface must be the
  model's (same vertices and triangles; refused otherwise, and with
  `--config`). The optimizer starts afresh at step 0 with this run's
  learning-rate options; the model's encoder samples are kept when
  `--encoder-samples` gives their count, and dart-thrown anew otherwise.
  With `--resume`, a checkpoint in `--checkpoint-dir` takes precedence, so a
  fine-tuning run is resumed like any other.
- **Encoder set.** `--encoder-samples` (default 20,000) Poisson-disk samples
  on the canonical surface, dart-thrown over area-weighted candidates with an
  OpenVDB `PointIndexGrid` for the radius queries, the radius bisected and
  the surplus eliminated (closest pair first) to hit the count exactly;
  stored in the model as `encoder.samples.*`. A scan's targets there are the
  barycentric interpolation of its offsets. Scans of another topology use a
  fixed random subset of their own (mapped) vertices.
- **Decoder batches.** Per step and per scan, `--decoder-points` (default
  20,000; all points when the scan has fewer) consecutive rows of the
  store's random vertex order: one contiguous read. Over `ceil(V / points)`
  visits of a scan its windows cover every vertex; each such cycle starts at
  a new random phase. Each step takes `--batch` scans (default 8); every
  training scan is visited once per epoch, in a fresh order per epoch.
- **Varied sampling** (`--vary-sampling`). The fixed encoder set is
  area-uniform and the decoder windows follow the vertex density, so a model
  trained that way meets one sampling on each side only. With this option a
  seeded coin per scan and step gives the encoder either the fixed samples or
  a random window of as many store rows (the vertex density), and a second
  coin gives the decoder either its vertex window or as many area-uniform
  points of the canonical surface (a random triangle by area, a uniform
  barycentric point; the target is the barycentric interpolation of the
  scan's offsets, read whole for that scan). For models that will meet other
  topologies and densities (`evaluate --resample`); recorded in checkpoints
  (a resume must match).
- **Optimisation.** Gradients of all scans of a step are accumulated with the
  engine's exact chunked backward, then one AdamW step (`--lr`, default
  3e-4; 1e-3 stalls the default model on ICT-bench; linear warm-up over
  `--warmup` steps, default 100; the rate halves
  every `--lr-half-life` steps, independently of `--steps`, so a resumed run
  follows the same schedule). A non-finite loss, gradient, code or
  validation error stops the run with an error naming the step (`training
  diverged at step N ...: lower --lr`; exit code 2, no model written). The
  scans of a step are split into gradient groups (`--gradient-groups`; by
  default 4 to 8 by the step's size, one call below 4 scans; with
  `--disentangle` or `--code-table`, 8 groups of subjects or scans) that run
  in parallel, each into its own gradient buffer, summed in group order: a step of many
  small scans uses every core, and the sum is the same for any thread count.
- **Code table** (`--code-table`). The auto-decoder's way of training a
  decoder: every training scan (every subject with `--disentangle`: its
  identity part) gets a learned code in a table, the decoder is trained on
  the table's codes, and the encoder to estimate them (the mean squared
  difference, weight 1; the table entry is the target there). The table
  starts at the untrained encoder's codes (a subject's: the mean of its
  scans'), has its own Adam rate (`--code-lr`, default 3e-2, with the
  warm-up and decay of `--lr`: a code moves only when its scan is in a
  step, and DeepSDF's 1e-3 left the codes far behind on ICT-bench) and
  DeepSDF's prior (1e-4 |z|^2 per visit),
  and lives in checkpoints (`training.code_table`, a resume must match).
  Validation and every command use the encoder, as without it. Measured
  on ICT-bench it learns more slowly than training through the encoder,
  and the per-subject identity table is no better than pooling
  (docs/RESULTS.md), so it is off by default.
- **Blended shapes** (`--augment-blend P`). With probability P (a seeded
  coin per scan and step) a training scan is replaced by its blend with
  another training scan of its topology, drawn uniformly:
  `mean + cos t (a - mean) + sin t (b - mean)` per row, `t ~ U(0, pi/2)`,
  where `mean` is the mean offset of the topology's training scans (one
  pass over them at the start). The blend preserves the variance, so
  Gaussian shapes stay Gaussian, and the model meets new shapes instead
  of the same training set again and again: the remedy for a model that
  memorises a fixed set of faces (docs/RESULTS.md). With `--disentangle` the coin is per subject group:
  both scans of the group are blended with two scans of one other subject
  (drawn among the subjects whose training scans all have the group's
  topology; a group whose scans differ in topology stays unblended) at
  one `t`, so that the two blends still share an identity,
  and their blend weights are blended the same way, with the training
  scans' mean weights (for a linear face model such as ICT's, the blend is
  then exactly the face of the blended identity and expression
  coefficients; the weights may leave [0, 1] a little; docs/RESULTS.md
  measures its effect on the expression swap). With
  `--vary-sampling` the partner and the mean are read at the shape's own
  points (its vertex windows, or the same area-uniform surface points).
  Recorded in checkpoints (a resume must match); not combined with
  `--code-table` yet.
- **Loss.** `--loss squared` (default): the mean squared error of the
  normalised offsets, per coordinate. `--loss distance`: the mean per-point
  distance, the quantity `evaluate` reports (docs/RESULTS.md compares the two). Recorded in
  checkpoints (a resume must match).
- **Validation.** Mean per-vertex error in mm over every vertex of the val
  split's scans (the training scans, marked as such, when the store has no
  val split): after the first step, every `--val-every` steps on
  `--val-scans` scans (default 32) spread evenly over the split, and at the
  end on all of the val split (on the same `--val-scans` training scans when
  there is no val split). A validation decodes every vertex of its scans,
  which can cost more than the steps between: by default the interval is
  100 steps, or as many hundreds as keep a validation's arithmetic at a
  tenth of the steps' between (counted from the model's FLOPs, so the same
  on every machine): 700 for the README's 16 x (64 + 64) recipe on
  ICT-bench, where 100 spent more than a quarter of a long run validating.
  Validation does not change the weights. The header line names the
  interval, the last line the share of the time validation took.
  `--patience N` stops after N validations without improvement and keeps
  the best weights.
- **Stopping.** `--steps` (default 2000), `--time-limit` (then the run
  validates and writes the model), or Ctrl-C: the run finishes the step in
  progress, writes a checkpoint, writes no model and exits with status 130;
  a second Ctrl-C kills it.
- **Checkpoints.** With `--checkpoint-dir D`: every `--checkpoint-every`
  steps (default 100) and at the end, `D/step-NNNNNNNN.safetensors`, written
  atomically (temporary name, then rename), the newest `--keep` (default 3)
  kept. A checkpoint is a model file (any command loads it) plus
  `training.adam_m`, `training.adam_v`, `training.history` and training
  metadata. `--resume` continues from the newest checkpoint that loads
  (an unreadable one is reported and skipped) and must be given the same
  seed, batch, point counts and learning-rate options (checked, by name);
  every batch is a function of (seed, step), so 30 steps + resume to 60 ends
  with the same weights as 60 straight steps (tested bit for bit).
- **Determinism.** The same options give the same weights, for any thread
  count. `--gradient-groups G` sums each step's gradient over G fixed groups
  of its scans in group order: the same weights for one process and for any
  number of MPI ranks up to G (`mpirun -np N shape-transformer train ...`,
  where G defaults to 8; docs/CLUSTER.md). Without it, one process splits
  a plain or linear-basis step of at least 4 scans into 4 to 8 groups by
  the step's shape alone (about one per 1,536 tokens: 4 for the README's
  ICT recipe, 8 for the dense actor's), the step's parallel units, and
  takes a smaller step as one batched engine call (`--gradient-groups 1`
  asks for that at any size); the progress line says how many groups.
- **Across machines.** Under `mpirun` or `srun` each rank assembles and
  computes its own groups' scans, the gradients are summed in group order,
  rank 0 writes the log, checkpoints and model; `--resume` works with
  another rank count; `SIGUSR1` or `SIGTERM` stops every rank after the same
  step with a checkpoint (docs/CLUSTER.md).
- **Memory.** `--memory-limit MIB` sets how many batches may be in flight
  (1 to 3) from an estimate of what a batch and the engine take, and fits
  the step to it. Gradient groups that do not fit at once run one after
  another on one workspace, with the same results (a batch of 4 dense-actor
  scans: 240 MiB instead of 2.1 GiB, the same model). Where one group does
  not fit either, one process without `--gradient-groups` runs the step's
  scans through the engine a few at a time (the most that fit), into one
  gradient: the same results on any thread count, equal to the unlimited
  step's to float rounding, recorded in the model's recipe
  (`scans_per_call`). The progress line says which. A limit below what that
  needs is refused, naming the least limit that would do. Under `mpirun` it
  holds per rank (groups one after another; no split calls).
  The encoder targets of a scan (its offsets at the encoder samples, which
  read most of a dense scan's rows) are computed on its first visit and kept
  (`--target-cache MIB`, by default up to 1 GiB and a quarter of the limit),
  so later epochs read only their decoder windows from the store; the final
  line and the `--log-json` summary give the bytes read (`store_read_mib`).
- **Output.** `M.safetensors` and `M.curves.svg` (training loss, log scale,
  and validation error against the step). Progress on stderr: one updating
  line on a terminal (step, loss, validation mm, learning rate, steps/s,
  ETA), plain lines every 10 s otherwise. `--log-json FILE`: one JSON object
  per step (`step`, `loss`, `lr`, `elapsed_s`; `val_mm` and `val_scans` when
  validation ran), then a summary object (`"final": true`, the final
  `val_mm`, `data_wait_fraction`: the share of the trainer's time spent
  waiting for batches, `max_in_flight`, `peak_rss_mib`). On resume the log
  is cut back to the checkpoint's step and continued.
- **Disentangled variant** (`--disentangle`): the code splits into an
  identity part (`identity_code_size`, default half of `code_size`; set it
  in `--config`, e.g. `{"code_size": 96, "identity_code_size": 64}`; too
  small an identity part limits the expression swap, docs/RESULTS.md) and an expression part computed from blend weights by
  `decoder.expression` (docs/ENGINE.md). Every training scan needs a subject
  and the store's blend weights (`synth ict` writes both); the model's
  inputs are the sorted names of all blend weights in the store. A step
  takes `--batch / 2` subjects, in a fresh order per epoch, and two of each
  one's scans; their identity is the mean of their encoders' identity
  parts, and each is decoded with `[identity ; decoder.expression(its blend
  weights)]`. The encoder's expression part is trained to estimate the
  expression code of the scan it sees (weight 1), so `encode` writes
  `"identity"` and `"expression"` beside `"code"`. Validation decodes each
  val scan with its own encoded identity and its blend weights.
  `evaluate --swap-expressions` measures the disentanglement. At the
  end the model gets its expression support from the training subjects'
  scans of the canonical topology (for `decode --hold-static`). Since a
  step sees two scans of each person, many people with few expressions
  each generalise better than few people with many (docs/RESULTS.md).
- **Expression deltas** (`--expression-delta W`, with `--disentangle`,
  default 0: off). Adds W times the mean squared difference between the
  decoded change from one of a subject's scans to the other and the change
  between their targets (docs/ENGINE.md): the error that a change of
  expression brings, which must be zero where the scans agree, such as the
  back of the head that no blendshape moves. For that, a subject group's
  scans of one topology are decoded at the same points: the first scan
  draws `--decoder-points` for each scan of the group (a vertex window, or
  area-uniform points with `--vary-sampling`) and every scan is decoded at
  all of them, so a subject gets as many distinct points as without the
  term and each scan twice as many (slower steps: docs/PERFORMANCE.md).
  The term reduces the movement of the static vertices under the
  expression swap, and it trains the decoded change itself, so for
  `retarget --scans` a larger W (16, then 128) is better, while for plain
  decodes of a cast of known actors a small one (W = 1) is:
  docs/RESULTS.md has the figures.
  Recorded in checkpoints (a resume must match); needs `--loss squared`.
)md";
}

}  // namespace st::cli
