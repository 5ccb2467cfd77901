// The training pipeline: dart throwing, decoder windows, the bounded step
// graph, and train itself (exact resume, determinism, cancellation, bad
// options), plus evaluate against train's own validation.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <atomic>
#include <cmath>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <cstdlib>
#include <set>
#include <stdexcept>
#include <thread>

#include "geometry/surface_samples.h"
#include "io/atomic_file.h"
#include "io/dataset_store.h"
#include "io/linear_model.h"
#include "io/manifest.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "io/ply.h"
#include "model/errors.h"
#include "pipeline/apps/applications.h"
#include "pipeline/baselines/baselines.h"
#include "pipeline/data/prepare.h"
#include "pipeline/data/synth.h"
#include "pipeline/eval/evaluate.h"
#include "pipeline/train/distributed.h"
#include "pipeline/train/step_graph.h"
#include "pipeline/train/train.h"
#include "tests/common/fixtures.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

namespace fs = std::filesystem;
using st::test::expectThrowContaining;
using st::test::TempDir;


TEST(DecoderWindow, CoversEveryRowOverACycleAndMovesBetweenCycles) {
  const long V = 1000, B = 300;
  std::vector<int> hits(size_t(V), 0);
  for (long visit = 0; visit < 4; ++visit) {  // ceil(1000 / 300) = 4 visits
    const RowWindow w = decoderWindow(5, 2, visit, V, B);
    EXPECT_EQ(w.count, B);
    for (long k = 0; k < w.count; ++k) ++hits[size_t((w.begin + k) % V)];
  }
  for (long r = 0; r < V; ++r) EXPECT_GE(hits[size_t(r)], 1) << "row " << r;
  std::set<long> phases;
  for (long cycle = 0; cycle < 8; ++cycle) phases.insert(decoderWindow(5, 2, 4 * cycle, V, B).begin);
  EXPECT_GT(phases.size(), 4u);
  const RowWindow all = decoderWindow(5, 2, 7, 100, 300);
  EXPECT_EQ(all.begin, 0);
  EXPECT_EQ(all.count, 100);
}

/// A small ICT-bench store and a tiny model config, shared by the train tests.
class Train : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new TempDir;
    test::synthIctStore(dir_->path(), 24, 4, 4, 9);
    std::ofstream(dir_->file("tiny.json"))
        << R"({"width": 16, "heads": 2, "encoder_blocks": 1, "decoder_blocks": 1, "mlp_ratio": 2, "code_size": 8})";
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }
  TrainOptions options(const std::string& out, long steps) const {
    TrainOptions o;
    o.data = dir_->file("store");
    o.out = local.file(out);
    o.config = dir_->file("tiny.json");
    o.steps = steps;
    o.seed = 4;
    o.batch = 3;
    o.encoderSamples = 300;
    o.decoderPoints = 500;
    o.warmup = 3;
    o.learningRate = 2e-3;
    o.valEvery = 5;
    o.checkpointEvery = 4;
    o.quiet = true;
    return o;
  }
  static std::vector<float> weights(const std::string& path) { return io::loadModel(path).params.values; }
  /// o run for `first` steps (a checkpoint at the end, in TAG-ck), then resumed to o.steps: the weights.
  std::vector<float> resumedWeights(TrainOptions o, long first, const std::string& tag) const {
    const long steps = o.steps;
    o.out = local.file(tag + "-half.safetensors");
    o.steps = first;
    o.checkpointDir = local.file(tag + "-ck");
    o.checkpointEvery = first;
    runTrain(o);
    o.out = local.file(tag + "-rest.safetensors");
    o.steps = steps;
    o.resume = true;
    runTrain(o);
    return weights(o.out);
  }

  /// o (run already, its weights in o.out) is a function of its options: resumed after `first`
  /// steps and on one thread it ends with the same weights, and with `switchOff` applied (an
  /// option turned off) with others.
  void expectExactAndChangedBy(TrainOptions o, long first, const std::function<void(TrainOptions&)>& switchOff) const {
    o.inspectBatch = nullptr;
    const std::vector<float> ran = weights(o.out);
    EXPECT_EQ(ran, resumedWeights(o, first, "resumed"));
    {
      tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
      TrainOptions single = o;
      single.out = local.file("one.safetensors");
      runTrain(single);
      EXPECT_EQ(ran, weights(single.out));
    }
    TrainOptions off = o;
    off.out = local.file("off.safetensors");
    switchOff(off);
    runTrain(off);
    EXPECT_NE(ran, weights(off.out));
  }
  void expectExactAndChangedByBlending(const TrainOptions& o, long first) const {
    expectExactAndChangedBy(o, first, [](TrainOptions& off) { off.augmentBlend = 0; });
  }

  static TempDir* dir_;
  TempDir local;
};
TempDir* Train::dir_ = nullptr;

/// The store row of each canonical position of topology 0: where a batch's vertex point was read.
std::map<std::array<float, 3>, Index> rowsByPosition(const io::DatasetStore& store) {
  const Mat<float> canonical = store.canonicalRows(0);
  std::map<std::array<float, 3>, Index> rowAt;
  for (Index r = 0; r < canonical.rows(); ++r) rowAt[{canonical(r, 0), canonical(r, 1), canonical(r, 2)}] = r;
  return rowAt;
}

TEST_F(Train, ResumeContinuesExactly) {
  // the issue's check: 30 steps + resume to 60 ends with the weights of 60 straight steps
  TrainOptions straight = options("straight.safetensors", 60);
  straight.checkpointDir = local.file("ckA");
  straight.checkpointEvery = 20;
  const TrainResult a = runTrain(straight);
  EXPECT_EQ(a.steps, 60);
  TrainOptions first = options("half.safetensors", 30);
  first.checkpointDir = local.file("ckB");
  first.checkpointEvery = 20;
  runTrain(first);
  TrainOptions second = options("resumed.safetensors", 60);
  second.checkpointDir = local.file("ckB");
  second.checkpointEvery = 20;
  second.resume = true;
  const TrainResult b = runTrain(second);
  EXPECT_EQ(b.steps, 60);
  EXPECT_EQ(weights(local.file("straight.safetensors")), weights(local.file("resumed.safetensors")));
  EXPECT_EQ(a.finalValMm, b.finalValMm);
  // the checkpoint of step 60 holds the optimizer state too, and loads as a model
  EXPECT_EQ(io::loadModel(local.file("ckB/step-00000060.safetensors")).params.values,
            weights(local.file("straight.safetensors")));
  // the last --keep (3) checkpoints are kept
  size_t files = 0;
  for (const auto& e : fs::directory_iterator(local.file("ckA"))) files += e.path().extension() == ".safetensors";
  EXPECT_EQ(files, 3u);
}

TEST_F(Train, LinearBasisStartsAtItsPcaAndTrainsTheResidualExactly) {
  const io::DatasetStore store(dir_->file("store"));
  std::vector<size_t> val;
  for (size_t s = 0; s < store.scans().size(); ++s)
    if (store.scans()[s].split == "val") val.push_back(s);
  // no steps: the model is the PCA baseline of the store (its modes, its fit at every vertex)
  TrainOptions o = options("lin0.safetensors", 0);
  o.linear = 6;
  o.valScans = 0;
  const TrainResult r0 = runTrain(o);
  PcaOptions po;
  po.data = dir_->file("store");
  po.components = 6;
  const double pcaMm = linearFitError(store, trainPca(po).model, val);  // the store is in mm
  EXPECT_NEAR(r0.finalValMm, pcaMm, 1e-5 * pcaMm);
  const io::Model m = io::loadModel(o.out);
  EXPECT_EQ(m.config().linearCodeSize, 6);
  ASSERT_TRUE(m.linear);
  EXPECT_EQ(m.linear->size(), 6);
  const LinearSlot& head = m.params.layout->decOffset[3];  // the network's offsets start at zero
  EXPECT_EQ(Eigen::Map<const RowVec<float>>(m.params.data() + head.weight, head.in * head.out).cwiseAbs().maxCoeff(),
            0.0f);
  // with steps the network learns the residual: exact on resume and on one thread, and not the plain model
  TrainOptions t = options("lin.safetensors", 10);
  t.linear = 6;
  runTrain(t);
  expectExactAndChangedBy(t, 5, [](TrainOptions& off) { off.linear = 0; });
  // the network's offsets have left zero, and its scale is that of what the basis leaves
  const io::Model trained = io::loadModel(t.out);
  EXPECT_GT(Eigen::Map<const RowVec<float>>(trained.params.data() + head.weight, head.in * head.out).cwiseAbs().maxCoeff(),
            0.0f);
  EXPECT_LT(trained.config().offsetScale, 0.5 * store.normalisation().offsetScale);
  TrainOptions plain = options("plain.safetensors", 2);
  runTrain(plain);
  // as many modes as the code: the decoder alone trains, the encoder keeps its initial weights
  TrainOptions full = options("full.safetensors", 0);
  full.linear = 8;
  runTrain(full);
  full.out = local.file("full10.safetensors");
  full.steps = 10;
  runTrain(full);
  const io::Model a = io::loadModel(local.file("full.safetensors")), b = io::loadModel(full.out);
  const Index encoderEnd = a.params.layout->decPosition[0].weight;
  EXPECT_TRUE(std::equal(a.params.data(), a.params.data() + encoderEnd, b.params.data()));
  EXPECT_NE(a.params.values, b.params.values);
  // the similarity directions and regions change the basis, not its size
  TrainOptions sim = options("sim.safetensors", 0);
  sim.linear = 8;
  sim.linearSimilarity = true;
  sim.linearRegions = 2;
  runTrain(sim);
  const io::Model c = io::loadModel(sim.out);
  EXPECT_EQ(c.linear->size(), 8);
  EXPECT_GT((c.linear->modes - a.linear->modes).cwiseAbs().maxCoeff(), 1e-3f);
  // refusals
  TrainOptions bad = options("bad.safetensors", 1);
  bad.linear = 9;
  expectThrowContaining<ValueError>([&] { runTrain(bad); }, "linear 9 is above the code size 8");
  bad.linear = 4;
  bad.disentangle = true;
  expectThrowContaining<ValueError>([&] { runTrain(bad); }, "linear does not combine with disentangle");
  TrainOptions init = options("init.safetensors", 1);
  init.config.clear();
  init.init = local.file("plain.safetensors");
  init.linear = 4;
  expectThrowContaining<ValueError>([&] { runTrain(init); }, "the model has no linear basis");
}

TEST_F(Train, ChosenRecipeSaysWhyAndFillsTheCode) {
  TrainOptions o;
  o.data = dir_->file("store");
  o.out = local.file("auto.safetensors");
  o.autoRecipe = true;
  std::vector<std::string> why;
  const TrainOptions r = chooseRecipe(o, why);
  // 24 training scans of 6 subjects span 23 modes: 3 regions fill the 64-entry code, no network steps
  EXPECT_EQ(r.linear, 64);
  EXPECT_EQ(r.linearRegions, 3);
  EXPECT_EQ(r.steps, 0);
  ASSERT_GE(why.size(), 4u);
  const auto line = [&](const std::string& text) {
    for (const std::string& w : why)
      if (w.find(text) != std::string::npos) return w;
    return std::string();
  };
  EXPECT_NE(why[0].find("24 training scans of 11248 vertices, 6 subjects"), std::string::npos) << why[0];
  // the store's canonical is the scans' mean, which is not symmetric: no mirror images
  EXPECT_FALSE(r.linearMirror);
  EXPECT_NE(line("no mirror images: the canonical is not mirror-symmetric"), "");
  EXPECT_NE(line("local basis of 3 regions"), "");
  // the regions' seed is the one of the lowest half-against-half error it prints
  const std::string seeds = line("the regions of k-means seed");
  ASSERT_NE(seeds, "");
  std::vector<double> errors;
  for (size_t at = seeds.find("(mm: ") + 5; at < seeds.size() && seeds[at] != ')';) {
    size_t used = 0;
    errors.push_back(std::stod(seeds.substr(at), &used));
    at += used;
    while (at < seeds.size() && (seeds[at] == ',' || seeds[at] == ' ')) ++at;
  }
  ASSERT_EQ(errors.size(), 6u) << seeds;
  EXPECT_EQ(r.linearRegionSeed, long(std::min_element(errors.begin(), errors.end()) - errors.begin())) << seeds;
  o.quiet = true;
  const TrainResult t = runTrain(o);
  EXPECT_EQ(t.steps, 0);
  const io::Model m = io::loadModel(o.out);
  EXPECT_EQ(m.config().linearCodeSize, 64);
  const nlohmann::json recipe = nlohmann::json::parse(m.recipe);
  EXPECT_TRUE(recipe.at("chosen_by_train").get<bool>());
  EXPECT_EQ(recipe.at("linear_regions").get<long>(), 3);
  EXPECT_EQ(recipe.at("linear_region_seed").get<long>(), r.linearRegionSeed);
  EXPECT_EQ(recipe.at("why").size(), why.size());
}

TEST_F(Train, ARecipeChoiceStopsAtItsNextBasisAndWritesNothing) {
  // the choice says each line as it makes it and shows each basis of its checks before it
  // builds it; a stop set while it checks ends it at the next basis
  TrainOptions o;
  o.data = dir_->file("store");
  o.out = local.file("stopped.safetensors");
  o.autoRecipe = true;
  std::atomic<bool> stop{false};
  o.stop = &stop;
  std::vector<std::string> said, shown;
  o.report.line = [&](const std::string& s) { said.push_back(s); };
  o.report.status = [&](const std::string& s, bool) {
    shown.push_back(s);
    if (s.find("seed 2 of 0-5 (basis 1 of 2)") != std::string::npos) stop = true;
  };
  std::vector<std::string> why;
  EXPECT_THROW(chooseRecipe(o, why), RecipeInterrupted);
  ASSERT_EQ(shown.size(), 5u);  // seeds 0 and 1 (2 bases each), then seed 2's first
  EXPECT_EQ(shown[0], "train: recipe: checking the regions of k-means seed 0 of 0-5 (basis 1 of 2)");
  EXPECT_EQ(shown[4], "train: recipe: checking the regions of k-means seed 2 of 0-5 (basis 1 of 2)");
  ASSERT_EQ(said.size(), why.size());  // each choice made so far, said as it was made
  for (size_t i = 0; i < why.size(); ++i) EXPECT_EQ(said[i], "train: recipe: " + why[i]);
  EXPECT_NE(why.back().find("local basis of 3 regions"), std::string::npos) << why.back();
  // runTrain: interrupted (already stopped: at the first basis), nothing written
  said.clear();
  shown.clear();
  const TrainResult t = runTrain(o);
  EXPECT_TRUE(t.interrupted);
  EXPECT_EQ(t.steps, 0);
  EXPECT_FALSE(std::filesystem::exists(o.out));
  ASSERT_FALSE(said.empty());
  EXPECT_EQ(said.back(), "train: interrupted while choosing the recipe; nothing written");
  EXPECT_TRUE(shown.empty());
}

TEST_F(Train, AStopWhileTheBasisIsBuiltEndsTheSetupAndWritesNothing) {
  // after the recipe is chosen the trainer builds its basis: a stop is answered before the
  // decomposition and after it, and nothing is written either way
  TrainOptions o;
  o.data = dir_->file("store");
  o.out = local.file("basis-stopped.safetensors");
  o.autoRecipe = true;
  std::atomic<bool> stop{false};
  o.stop = &stop;
  std::vector<std::string> said, shown;
  const std::string building = "train: building the linear basis of 64 modes";
  o.report.line = [&](const std::string& s) {
    said.push_back(s);
    if (s.find("corrective over the basis is not trained") != std::string::npos) stop = true;  // the last choice
  };
  o.report.status = [&](const std::string& s, bool) { shown.push_back(s); };
  TrainResult t = runTrain(o);
  EXPECT_TRUE(t.interrupted);
  EXPECT_EQ(t.steps, 0);
  EXPECT_FALSE(std::filesystem::exists(o.out));
  ASSERT_FALSE(said.empty());
  EXPECT_EQ(said.back(), "train: interrupted while building the linear basis; nothing written");
  EXPECT_TRUE(std::none_of(shown.begin(), shown.end(), [&](const std::string& s) { return s.rfind(building, 0) == 0; }));
  // a stop that comes while it decomposes the scans: answered when the decomposition ends
  stop = false;
  said.clear();
  shown.clear();
  o.report.line = [&](const std::string& s) { said.push_back(s); };
  o.report.status = [&](const std::string& s, bool) {
    shown.push_back(s);
    if (s.rfind(building, 0) == 0) stop = true;
  };
  t = runTrain(o);
  EXPECT_TRUE(t.interrupted);
  EXPECT_FALSE(std::filesystem::exists(o.out));
  ASSERT_FALSE(shown.empty());
  EXPECT_EQ(shown.back().rfind(building, 0), 0u) << shown.back();
  EXPECT_EQ(said.back(), "train: interrupted while building the linear basis; nothing written");
  EXPECT_TRUE(std::none_of(said.begin(), said.end(),
                           [](const std::string& s) { return s.find("train: a linear basis of") == 0; }));
}

TEST_F(Train, ChosenRecipeTakesMirrorImagesOfASymmetricCanonicalWhenTheyGeneralise) {
  PrepareOptions p;
  p.manifest = dir_->file("ict/manifest.json");
  p.out = local.file("store-sym");
  p.canonical = "manifest";  // the ICT neutral: mirror-symmetric
  runPrepare(p);
  TrainOptions o;
  o.data = local.file("store-sym");
  o.autoRecipe = true;
  std::vector<std::string> why;
  const TrainOptions r = chooseRecipe(o, why);
  std::string mirror;
  for (const std::string& w : why)
    if (w.rfind("mirror images ", 0) == 0) mirror = w;
  ASSERT_NE(mirror, "");
  // the decision is the lower of the two half-against-half errors it prints
  const size_t to = mirror.find(" to "), without = mirror.find(" mm, ");
  ASSERT_NE(to, std::string::npos);
  ASSERT_NE(without, std::string::npos);
  const double with = std::stod(mirror.substr(to + 4)), plain = std::stod(mirror.substr(without + 5));
  EXPECT_EQ(r.linearMirror, with < plain) << mirror;
  EXPECT_EQ(mirror.find(r.linearMirror ? "mirror images taken" : "mirror images left out"), 0u) << mirror;
  // scans and images span 2 x 23 modes: 2 regions fill the code (3 without the images)
  EXPECT_EQ(r.linearRegions, r.linearMirror ? 2 : 3);
}

TEST_F(Train, DeterministicAndIndependentOfTheThreadCount) {
  runTrain(options("a.safetensors", 5));
  runTrain(options("b.safetensors", 5));
  {
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    runTrain(options("c.safetensors", 5));
  }
  EXPECT_EQ(weights(local.file("a.safetensors")), weights(local.file("b.safetensors")));
  EXPECT_EQ(weights(local.file("a.safetensors")), weights(local.file("c.safetensors")));
  TrainOptions other = options("d.safetensors", 5);
  other.seed = 5;
  runTrain(other);
  EXPECT_NE(weights(local.file("a.safetensors")), weights(local.file("d.safetensors")));
  // more scans per step than gradient groups (uneven groups), and the distance loss: still thread-independent
  auto wide = [&](const std::string& out) {
    TrainOptions o = options(out, 3);
    o.batch = 11;
    o.encoderSamples = 40;
    o.decoderPoints = 60;
    o.distanceLoss = true;
    return o;
  };
  runTrain(wide("e.safetensors"));
  {
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    runTrain(wide("f.safetensors"));
  }
  EXPECT_EQ(weights(local.file("e.safetensors")), weights(local.file("f.safetensors")));
  TrainOptions squared = wide("g.safetensors");
  squared.distanceLoss = false;
  runTrain(squared);
  EXPECT_NE(weights(local.file("e.safetensors")), weights(local.file("g.safetensors")));
}

TEST_F(Train, GradientGroupsAreThreadIndependentResumeExactlyAndAgreeWithTheBatchedStep) {
  // --gradient-groups (what every MPI rank count reproduces): G fixed groups of a step's scans,
  // 5 over 4 groups (uneven), summed in group order
  auto grouped = [&](const std::string& out) {
    TrainOptions o = options(out, 6);
    o.batch = 5;
    o.gradientGroups = 4;
    return o;
  };
  const TrainOptions g = grouped("g.safetensors");
  runTrain(g);
  expectExactAndChangedBy(g, 3, [](TrainOptions& off) { off.gradientGroups = 2; });
  // one group: one parallel batched call over every scan, the same sums in another order, to
  // float rounding
  TrainOptions batched = grouped("batched.safetensors");
  batched.gradientGroups = 1;
  runTrain(batched);
  const std::vector<float> a = weights(g.out), b = weights(batched.out);
  ASSERT_EQ(a.size(), b.size());
  double worst = 0, scale = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    worst = std::max(worst, std::abs(double(a[i]) - double(b[i])));
    scale = std::max(scale, std::abs(double(b[i])));
  }
  EXPECT_GT(worst, 0.0);  // they are different arithmetic
  EXPECT_LT(worst, 1e-5 * scale);
  TrainOptions bad = grouped("bad.safetensors");
  bad.gradientGroups = -1;
  EXPECT_THROW(runTrain(bad), ValueError);
}

TEST_F(Train, ADivergingRunStopsWithAnErrorAndWritesNoModel) {
  // a learning rate that throws the weights to float's limits after the first step: the
  // codes are no longer finite (here first in the validation after step 1), and the run
  // stops with the trainer's error, not the decoder's, with or without gradient groups
  for (const long groups : {0L, 1L, 3L}) {
    SCOPED_TRACE(groups);
    TrainOptions o = options("diverged.safetensors", 20);
    o.learningRate = 1e30;
    o.warmup = 0;
    o.batch = 3;
    o.gradientGroups = groups;
    expectThrowContaining<ParameterError>([&] { runTrain(o); }, "training diverged");
    EXPECT_FALSE(fs::exists(o.out));
  }
  // weights whose activations overflow from the start: the first step's codes are not
  // finite, and the step (before any validation) says so
  runTrain(options("sane.safetensors", 1));
  io::Model huge = io::loadModel(local.file("sane.safetensors"));
  for (float& v : huge.params.values) v *= 1e20f;
  io::saveModel(local.file("huge.safetensors"), huge);
  TrainOptions o = options("from-huge.safetensors", 5);
  o.config.clear();
  o.init = local.file("huge.safetensors");
  expectThrowContaining<ParameterError>([&] { runTrain(o); }, "training diverged at step 1 (non-finite codes");
  EXPECT_FALSE(fs::exists(o.out));
}

TEST_F(Train, AutomaticGroupsFollowTheStepsShapeAlone) {
  // without --gradient-groups: one parallel call below 4 scans, else 4 to 8 groups, about one
  // per 1,536 tokens; the same weights as those groups given explicitly
  auto run = [&](const std::string& out, long batch, long groups) {
    TrainOptions o = options(out, 2);
    o.batch = batch;
    o.gradientGroups = groups;
    o.valEvery = 100;
    runTrain(o);
    return weights(o.out);
  };
  EXPECT_EQ(run("a3.safetensors", 3, 0), run("g1.safetensors", 3, 1));
  EXPECT_EQ(run("a5.safetensors", 5, 0), run("g4.safetensors", 5, 4));  // 5 x 801 tokens: 4 groups
  const std::vector<float> a12 = run("a12.safetensors", 12, 0);          // 12 x 801 tokens: 7 groups
  EXPECT_EQ(a12, run("g7.safetensors", 12, 7));
  EXPECT_NE(a12, run("g8.safetensors", 12, 8));
}

/// The least --memory-limit (MiB) that `train` names for o when refusing one of 8 MiB.
double leastMemoryLimit(TrainOptions o) {
  o.memoryLimitMiB = 8;
  try {
    runTrain(o);
  } catch (const ValueError& e) {
    const std::string what = e.what(), key = "MiB is below what training needs (about ";
    const size_t at = what.find(key);
    if (at != std::string::npos) return std::stod(what.substr(at + key.size()));
    ADD_FAILURE() << what;
  }
  ADD_FAILURE() << "8 MiB was not refused";
  return 0;
}

/// o run with its progress lines: whether one of them contains `part`.
bool trainSays(TrainOptions o, const std::string& part) {
  std::vector<std::string> lines;
  o.quiet = false;
  o.report.line = [&](const std::string& l) { lines.push_back(l); };
  runTrain(o);
  return std::any_of(lines.begin(), lines.end(), [&](const std::string& l) { return l.find(part) != std::string::npos; });
}

TEST_F(Train, MemoryLimitRunsAStepsScansInTurnWhereTheyDoNotFitAtOnce) {
  // a limit below what the step's one call needs, above what one scan at a time needs: the
  // step's scans go through the engine in calls of fewer scans, into one gradient, in turn
  TrainOptions o = options("limited.safetensors", 3);
  o.valEvery = 100;
  o.memoryLimitMiB = leastMemoryLimit(o);
  ASSERT_GT(o.memoryLimitMiB, 8);
  EXPECT_TRUE(trainSays(o, "through the engine at a time (--memory-limit)"));
  const nlohmann::json recipe = nlohmann::json::parse(io::loadModel(o.out).recipe);
  EXPECT_GE(recipe.at("scans_per_call").get<long>(), 1);
  EXPECT_LT(recipe.at("scans_per_call").get<long>(), o.batch);
  const std::vector<float> limited = weights(o.out);
  {  // the calls' arithmetic is the same on any thread count
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    TrainOptions single = o;
    single.out = local.file("limited-one.safetensors");
    runTrain(single);
    EXPECT_EQ(limited, weights(single.out));
  }
  // the same step as one call over every scan, to float rounding
  TrainOptions free = options("free.safetensors", 3);
  free.valEvery = 100;
  runTrain(free);
  const std::vector<float> all = weights(free.out);
  ASSERT_EQ(limited.size(), all.size());
  double worst = 0, scale = 0;
  for (size_t i = 0; i < all.size(); ++i) {
    worst = std::max(worst, std::abs(double(limited[i]) - double(all[i])));
    scale = std::max(scale, std::abs(double(all[i])));
  }
  EXPECT_LT(worst, 1e-5 * scale);
  // a limit below one scan at a time is refused, naming that need; with --gradient-groups,
  // which asks for its arithmetic, the split is not taken: the refusal names what it would need
  const long least = long(o.memoryLimitMiB);
  TrainOptions asked = o;
  asked.gradientGroups = 1;
  expectThrowContaining<ValueError>([&] { runTrain(asked); },
                                    "or leave out gradientGroups (about " + std::to_string(least) + " MiB");
  o.memoryLimitMiB -= 1;
  expectThrowContaining<ValueError>([&] { runTrain(o); }, "(about " + std::to_string(least) + " MiB");
}

TEST_F(Train, MemoryLimitRunsTheGroupsOneAfterAnotherWithTheSameWeights) {
  // --gradient-groups 3 under a limit below what 3 groups at once need: the groups run one
  // after another on one workspace, the same arithmetic as at once
  TrainOptions o = options("turn.safetensors", 3);
  o.valEvery = 100;
  o.gradientGroups = 3;
  o.memoryLimitMiB = leastMemoryLimit(o);
  ASSERT_GT(o.memoryLimitMiB, 8);
  EXPECT_TRUE(trainSays(o, "3 gradient groups, one after another (--memory-limit)"));
  TrainOptions free = o;
  free.out = local.file("turn-free.safetensors");
  free.memoryLimitMiB = 0;
  runTrain(free);
  EXPECT_EQ(weights(o.out), weights(free.out));
}

TEST_F(Train, DisentangledResumesExactlyIndependentOfThreadsAndLearns) {
  auto dis = [&](const std::string& out, long steps) {
    TrainOptions o = options(out, steps);
    o.disentangle = true;
    o.batch = 4;  // two subjects, two scans each
    return o;
  };
  TrainOptions straight = dis("s.safetensors", 8);
  runTrain(straight);
  TrainOptions first = dis("h.safetensors", 4);
  first.checkpointDir = local.file("ck");
  first.checkpointEvery = 2;
  runTrain(first);
  TrainOptions second = dis("r.safetensors", 8);
  second.checkpointDir = local.file("ck");
  second.resume = true;
  runTrain(second);
  EXPECT_EQ(weights(local.file("s.safetensors")), weights(local.file("r.safetensors")));
  {
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    runTrain(dis("one.safetensors", 8));
  }
  EXPECT_EQ(weights(local.file("s.safetensors")), weights(local.file("one.safetensors")));
  // the model: half the code is identity, the inputs are the store's blend-weight names, sorted
  const io::Model m = io::loadModel(local.file("s.safetensors"));
  EXPECT_EQ(m.config().identityCodeSize, 4);
  std::set<std::string> names;
  for (const io::ManifestScan& sc : io::readManifest(dir_->file("ict/manifest.json")).scans)
    for (const auto& [name, value] : sc.blendweights) names.insert(name);
  EXPECT_EQ(m.expressionNames, std::vector<std::string>(names.begin(), names.end()));
  EXPECT_EQ(m.config().expressionInputs, int(names.size()));
  // its expression support, from the store's offsets, is the one expressionSupport finds in the training
  // meshes themselves (per subject, the box of its scans), and zero exactly where no blendshape of the
  // generator moves a vertex
  {
    const Index V = m.canonical.vertices.rows();
    ASSERT_EQ(m.expressionSupport.size(), size_t(V));
    std::map<std::string, std::vector<Mat<float>>> bySubject;
    for (const io::ManifestScan& sc : io::readManifest(dir_->file("ict/manifest.json")).scans)
      if (sc.split == "train") bySubject[sc.subject].push_back(io::readMesh(sc.resolved).vertices);
    std::vector<std::vector<Mat<float>>> groups;
    std::vector<size_t> sizes;
    for (auto& [subject, own] : bySubject) {
      groups.push_back(own);
      sizes.push_back(own.size());
    }
    const std::vector<float> fromMeshes =
        expressionSupport(sizes, [&](size_t g, size_t k) { return groups[g][k]; }, V, "meshes");
    ASSERT_EQ(fromMeshes.size(), size_t(V));
    const io::LinearShapeModel face =
        io::readLinearShapeModel(std::string(ST_SOURCE_DIR) + "/data/ict-face/ict-face-model.safetensors");
    ASSERT_EQ(face.neutral.rows(), V);
    long still = 0;
    for (Index v = 0; v < V; ++v) {
      EXPECT_NEAR(m.expressionSupport[size_t(v)], fromMeshes[size_t(v)], 1e-3f) << "vertex " << v;
      const bool moves = (face.expression.middleCols(3 * v, 3).array() != 0.0f).any();
      if (!moves) {
        ++still;
        EXPECT_LT(m.expressionSupport[size_t(v)], 1e-4f) << "vertex " << v;
      }
    }
    EXPECT_GT(still, 100);
    EXPECT_GT(*std::max_element(fromMeshes.begin(), fromMeshes.end()), 1.0f);  // mm: the expressions do move it
  }
  // it learns (a quality check: skipped under the sanitizers, ST_TEST_QUICK, where it would take a minute)
  if (!st::test::quickTests()) {
    EXPECT_LT(runTrain(dis("long.safetensors", 120)).finalValMm, runTrain(dis("1.safetensors", 1)).finalValMm);
  }
  // a plain checkpoint does not resume as a disentangled run, nor the reverse
  TrainOptions mixed = options("x.safetensors", 8);
  mixed.batch = 4;
  mixed.checkpointDir = local.file("ck");
  mixed.resume = true;
  expectThrowContaining<ValueError>([&] { runTrain(mixed); }, "the model is disentangled; train it with disentangle");
}

TEST_F(Train, DisentangledConfigSetsTheIdentitySplit) {
  // --config with only identity_code_size: train fills in the store's blend-weight count before it
  // validates; a wrong count, an identity as large as the code, or the split without --disentangle
  // are errors naming the config file
  auto run = [&](const std::string& json, bool disentangle) {
    const std::string config = local.file("split.json");
    std::ofstream(config) << json;
    TrainOptions o = options("split.safetensors", 1);
    o.config = config;
    o.disentangle = disentangle;
    o.batch = 4;
    runTrain(o);
    return io::loadModel(o.out);
  };
  const io::Model m = run(R"({"width": 16, "heads": 2, "code_size": 8, "identity_code_size": 6})", true);
  EXPECT_EQ(m.config().identityCodeSize, 6);
  EXPECT_EQ(m.config().expressionCodeSize(), 2);
  EXPECT_EQ(m.config().expressionInputs, int(m.expressionNames.size()));
  EXPECT_GT(m.config().expressionInputs, 0);
  const std::string file = local.file("split.json");
  expectThrowContaining<ValueError>([&] { run(R"({"code_size": 8, "identity_code_size": 8})", true); },
                                    file + ": model config: identity_code_size must be below code_size");
  expectThrowContaining<ValueError>([&] { run(R"({"code_size": 8, "expression_inputs": 1000})", true); },
                                    file + ": expression_inputs 1000, the store has");
  expectThrowContaining<FormatError>([&] { run(R"({"code_size": 8, "identity_code_size": 4})", false); },
                                     file + ": model config: identity_code_size and expression_inputs must both be");
}

TEST_F(Train, LearnsAndLogsValidation) {
  // Four scans and no val split: the error is reported on the training scans,
  // and a tiny model must fit them far below the mean shape's error.
  test::synthIct(local.file("four"), 4, 1, 0, 2);
  PrepareOptions p;
  p.manifest = local.file("four/manifest.json");
  p.out = local.file("four-store");
  runPrepare(p);
  TrainOptions o = options("m.safetensors", 400);
  o.data = p.out;
  o.batch = 4;
  o.learningRate = 3e-4;
  o.warmup = 10;
  o.valEvery = 100;
  o.logJson = local.file("log.jsonl");
  const TrainResult r = runTrain(o);
  std::ifstream in(o.logJson);
  std::string line;
  std::vector<nlohmann::json> rows;
  while (std::getline(in, line)) rows.push_back(nlohmann::json::parse(line));
  ASSERT_EQ(rows.size(), 401u);  // one per step, then the summary
  const nlohmann::json summary = rows.back();
  rows.pop_back();
  EXPECT_TRUE(summary.at("final").get<bool>());
  EXPECT_EQ(summary.at("step"), 400);
  EXPECT_EQ(summary.at("val_mm").get<double>(), r.finalValMm);
  EXPECT_LE(summary.at("max_in_flight").get<int>(), 2);
  EXPECT_GT(summary.at("peak_rss_mib").get<double>(), 0.0);
  EXPECT_EQ(rows.front().at("step"), 1);
  EXPECT_TRUE(rows.front().contains("val_mm"));
  EXPECT_TRUE(rows.front().at("val_on_training_scans").get<bool>());
  EXPECT_TRUE(rows[99].contains("val_mm"));
  EXPECT_FALSE(rows[98].contains("val_mm"));
  EXPECT_TRUE(rows.back().contains("val_mm"));
  EXPECT_EQ(rows.back().at("val_scans"), 4);
  EXPECT_EQ(rows.back().at("val_mm").get<double>(), r.finalValMm);
  EXPECT_LT(r.finalValMm, 0.6 * rows.front().at("val_mm").get<double>());  // it learns
  EXPECT_TRUE(fs::exists(local.file("m.curves.svg")));
  EXPECT_NE(io::readWholeFile(local.file("m.curves.svg")).find("<polyline"), std::string::npos);
  const io::Model m = io::loadModel(o.out);
  ASSERT_TRUE(m.samples.has_value());
  EXPECT_EQ(m.samples->face.size(), 300u);
}

TEST_F(Train, AutomaticValidationIntervalKeepsValidationAtATenthOfTheArithmetic) {
  // Steps of 1 x (300 + 8) points against validations that decode every vertex of 4
  // scans: the interval is the hundreds of steps whose arithmetic is 10 validations'.
  const io::DatasetStore store(dir_->file("store"));
  long val = 0;
  for (const io::StoreScan& sc : store.scans()) val += sc.split == "val";
  const Index rows = store.topologies()[0].vertices;
  TrainOptions o = options("auto.safetensors", 2);
  o.valEvery = 0;
  o.batch = 1;
  o.decoderPoints = 8;
  const TrainResult r = runTrain(o);
  const ModelConfig c = io::loadModel(o.out).params.config();
  const double valFlops = double(val) * (encoderForwardFlops(c, 300) + decoderForwardFlops(c, rows));
  const double stepFlops = 3.0 * (encoderForwardFlops(c, 300) + decoderForwardFlops(c, 8));
  const long expected = long(std::ceil(valFlops / (0.1 * stepFlops) / 100.0)) * 100;
  ASSERT_GT(val, 0);
  EXPECT_GT(expected, 100);
  EXPECT_EQ(r.valEvery, expected);
  EXPECT_GE(r.validationSeconds, 0.0);
  // steps as large as the validations: every 100 steps; a given interval is kept
  o.batch = 8;
  o.decoderPoints = 100000;
  EXPECT_EQ(runTrain(o).valEvery, 100);
  o.valEvery = 7;
  EXPECT_EQ(runTrain(o).valEvery, 7);
}

TEST_F(Train, EvaluateAgreesWithTrainingValidation) {
  TrainOptions o = options("m.safetensors", 8);
  const TrainResult r = runTrain(o);
  EvaluateOptions e;
  e.model = o.out;
  e.manifest = dir_->file("ict/manifest.json");
  e.split = "val";
  e.json = local.file("eval.json");
  const EvaluateResult ev = runEvaluate(e);
  EXPECT_EQ(ev.scans, 4u);
  EXPECT_NEAR(ev.meanMm, r.finalValMm, 1e-4 * r.finalValMm);
  // a model over a linear basis (format 2): validation fits the coefficients at the store's rows,
  // evaluate at the manifest's vertices; the same numbers either way
  TrainOptions lin = options("lin.safetensors", 4);
  lin.linear = 6;
  const TrainResult rl = runTrain(lin);
  EvaluateOptions el = e;
  el.model = lin.out;
  el.json.clear();
  EXPECT_NEAR(runEvaluate(el).meanMm, rl.finalValMm, 1e-4 * rl.finalValMm);
  const nlohmann::json j = nlohmann::json::parse(io::readWholeFile(e.json));
  EXPECT_EQ(j.at("per_scan").size(), 4u);
  EXPECT_DOUBLE_EQ(j.at("mean_mm").get<double>(), ev.meanMm);
  EXPECT_LE(j.at("median_mm").get<double>(), j.at("max_mm").get<double>());
  EXPECT_GT(j.at("std_mm").get<double>(), 0.0);
}

TEST_F(Train, KeptEncoderTargetsChangeNothingButTheStoreReads) {
  // 20 steps of 3 scans: every one of the 24 training scans is visited, most of them twice
  TrainOptions kept = options("kept.safetensors", 20);
  const TrainResult a = runTrain(kept);
  TrainOptions recomputed = options("recomputed.safetensors", 20);
  recomputed.targetCacheMiB = 0;
  const TrainResult b = runTrain(recomputed);
  EXPECT_EQ(weights(kept.out), weights(recomputed.out));
  EXPECT_EQ(a.finalValMm, b.finalValMm);
  // every training and validation scan's targets are kept (300 samples x 3 floats each) ...
  const io::DatasetStore store(dir_->file("store"));
  size_t scans = 0;
  for (const io::StoreScan& sc : store.scans()) scans += sc.split == "train" || sc.split == "val";
  EXPECT_EQ(a.targetCacheBytes, uint64_t(scans) * 300 * 12);
  EXPECT_EQ(b.targetCacheBytes, 0u);
  // ... and read once: each later visit of a scan read at least its targets' worth of rows before
  EXPECT_GT(b.storeBytesRead, a.storeBytesRead + uint64_t(20 * 3 - 24) * 300 * 12 / 3);
  // a budget below two scans' targets keeps one; a negative one is refused
  TrainOptions one = options("one.safetensors", 4);
  one.targetCacheMiB = 1.5 * 300 * 12 / 1048576.0;
  EXPECT_EQ(runTrain(one).targetCacheBytes, 300u * 12);
  one.targetCacheMiB = -2;
  expectThrowContaining<ValueError>([&] { runTrain(one); }, "targetCacheMiB must be non-negative (or -1: automatic)");
}

TEST_F(Train, StopLeavesAGoodCheckpointThatResumesExactly) {
  std::atomic<bool> stop{false};
  TrainOptions o = options("stopped.safetensors", 400);
  o.checkpointDir = local.file("ck");
  o.checkpointEvery = 2;
  o.stop = &stop;
  std::thread watcher([&] {  // "Ctrl-C" once the first checkpoint is there
    for (int i = 0; i < 20000 && !stop; ++i) {
      std::error_code ec;
      if (fs::exists(local.file("ck/step-00000002.safetensors"), ec)) stop = true;
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
    stop = true;
  });
  const TrainResult r = runTrain(o);
  watcher.join();
  ASSERT_TRUE(r.interrupted);
  EXPECT_LT(r.steps, 400);
  EXPECT_FALSE(fs::exists(o.out));  // no model from an interrupted run
  const long at = r.steps;
  char name[40];
  std::snprintf(name, sizeof name, "ck/step-%08ld.safetensors", at);
  ASSERT_TRUE(fs::exists(local.file(name))) << name;
  // resuming from it to step at + 3 equals training at + 3 steps straight
  TrainOptions resumed = options("resumed.safetensors", at + 3);
  resumed.checkpointDir = local.file("ck");
  resumed.checkpointEvery = 2;
  resumed.resume = true;
  runTrain(resumed);
  TrainOptions straight = options("straight.safetensors", at + 3);
  runTrain(straight);
  EXPECT_EQ(weights(resumed.out), weights(straight.out));
}

TEST_F(Train, ACorruptNewestCheckpointFallsBackToTheOneBefore) {
  TrainOptions o = options("m.safetensors", 8);
  o.checkpointDir = local.file("ck");
  runTrain(o);  // checkpoints at 4 and 8
  const std::string newest = local.file("ck/step-00000008.safetensors");
  std::string bytes = io::readWholeFile(newest);
  bytes.resize(bytes.size() / 2);
  st::test::writeBytes(newest, bytes);
  TrainOptions resumed = options("resumed.safetensors", 10);
  resumed.checkpointDir = local.file("ck");
  resumed.resume = true;
  runTrain(resumed);  // from step 4
  runTrain(options("straight.safetensors", 10));
  EXPECT_EQ(weights(resumed.out), weights(local.file("straight.safetensors")));
}

TEST_F(Train, MixedTopologiesTrainTogether) {
  // A second topology: the 24 training scans subdivided once (edge midpoints),
  // mapped onto the main canonical surface by prepare.
  const std::string data = local.file("mixed");
  fs::copy(dir_->file("ict"), data, fs::copy_options::recursive);
  test::addSubdividedTopology(data, 24);
  PrepareOptions p;
  p.manifest = data + "/manifest.json";
  p.out = local.file("mixed-store");
  runPrepare(p);
  TrainOptions o = options("mixed.safetensors", 6);
  o.data = p.out;
  o.batch = 8;  // every step sees both topologies
  const TrainResult r = runTrain(o);
  EXPECT_EQ(r.steps, 6);
  EXPECT_TRUE(std::isfinite(r.finalValMm));
  EXPECT_EQ(io::DatasetStore(p.out).topologies().size(), 2u);
  TrainOptions again = o;
  again.out = local.file("mixed2.safetensors");
  runTrain(again);
  EXPECT_EQ(weights(o.out), weights(again.out));
  TrainOptions coarse = options("coarse.safetensors", 6);
  coarse.batch = 8;
  runTrain(coarse);
  EXPECT_NE(weights(o.out), weights(coarse.out));  // the fine scans took part
}

TEST_F(Train, VarySamplingChangesTheBatchesResumesExactlyAndIgnoresThreads) {
  TrainOptions plain = options("plain.safetensors", 12);
  runTrain(plain);
  TrainOptions vary = options("vary.safetensors", 12);
  vary.varySampling = true;
  vary.checkpointDir = local.file("ckV");
  vary.checkpointEvery = 6;
  const TrainResult a = runTrain(vary);
  EXPECT_TRUE(std::isfinite(a.finalValMm));
  EXPECT_NE(weights(plain.out), weights(vary.out));  // other encoder and decoder points
  {
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    TrainOptions single = vary;
    single.out = local.file("vary1.safetensors");
    single.checkpointDir = local.file("ckV1");
    runTrain(single);
    EXPECT_EQ(weights(vary.out), weights(single.out));
  }
  EXPECT_EQ(weights(vary.out), resumedWeights(vary, 6, "varyR"));
  // resuming without the option is refused, naming it
  TrainOptions other = vary;
  other.checkpointDir = local.file("varyR-ck");
  other.resume = true;
  other.varySampling = false;
  other.out = local.file("varyother.safetensors");
  expectThrowContaining<ValueError>([&] { runTrain(other); }, "varySampling");
}

TEST_F(Train, EarlyStoppingAfterPatienceValidations) {
  // A rate so small that no weight moves: the validation error never improves.
  TrainOptions o = options("m.safetensors", 50);
  o.learningRate = 1e-20;
  o.valEvery = 1;
  o.patience = 2;
  o.logJson = local.file("log.jsonl");
  const TrainResult r = runTrain(o);
  EXPECT_TRUE(r.earlyStopped);
  EXPECT_EQ(r.steps, 3);  // best at step 1, no better at 2 and 3
  const std::string log = io::readWholeFile(o.logJson);
  EXPECT_NE(log.find("\"restored_best\":true"), std::string::npos);
  EXPECT_TRUE(fs::exists(o.out));
}

TEST_F(Train, CodeTableResumesExactlyIgnoresThreadsAndLearns) {
  // plain (a code per scan; 24 training scans, 5 per step: steps straddle the epochs' ends, where a
  // scan can come twice in one step) and disentangled (an identity per subject; 6 subjects, 4 per step)
  for (const bool disentangle : {false, true}) {
    SCOPED_TRACE(disentangle ? "disentangled" : "plain");
    const std::string tag = disentangle ? "d" : "p";
    auto table = [&](const std::string& out, long steps) {
      TrainOptions o = options(tag + out, steps);
      o.codeTable = true;
      o.codeLr = 1e-2;
      o.disentangle = disentangle;
      o.batch = disentangle ? 8 : 5;
      return o;
    };
    const TrainResult straight = runTrain(table("s.safetensors", 12));
    TrainOptions first = table("h.safetensors", 6);
    first.checkpointDir = local.file(tag + "ck");
    first.checkpointEvery = 3;
    runTrain(first);
    TrainOptions second = table("r.safetensors", 12);
    second.checkpointDir = local.file(tag + "ck");
    second.resume = true;
    const TrainResult resumed = runTrain(second);
    EXPECT_EQ(weights(local.file(tag + "s.safetensors")), weights(local.file(tag + "r.safetensors")));
    EXPECT_EQ(straight.finalValMm, resumed.finalValMm);
    // the checkpoint holds the table: one row per training scan (subject), the code's (identity's) width
    const io::SafetensorsFile ck = io::readSafetensors(local.file(tag + "ck/step-00000012.safetensors"));
    const io::StTensor* t = ck.find("training.code_table");
    ASSERT_NE(t, nullptr);
    EXPECT_EQ(t->shape[1], disentangle ? 4 : 8);
    {
      tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
      runTrain(table("one.safetensors", 12));
    }
    EXPECT_EQ(weights(local.file(tag + "s.safetensors")), weights(local.file(tag + "one.safetensors")));
    // the table changes the training: not the weights of a run without it
    TrainOptions without = table("w.safetensors", 12);
    without.codeTable = false;
    runTrain(without);
    EXPECT_NE(weights(local.file(tag + "s.safetensors")), weights(local.file(tag + "w.safetensors")));
    // the code learning rate is part of the trajectory: a resume must match it, and the option itself
    TrainOptions otherLr = table("x.safetensors", 14);
    otherLr.checkpointDir = local.file(tag + "ck");
    otherLr.resume = true;
    otherLr.codeLr = 1e-3;
    expectThrowContaining<ValueError>([&] { runTrain(otherLr); }, "codeLr 0.001 differs from the checkpoint's 0.01");
    TrainOptions off = table("x.safetensors", 14);
    off.checkpointDir = local.file(tag + "ck");
    off.resume = true;
    off.codeTable = false;
    expectThrowContaining<ValueError>([&] { runTrain(off); }, "trained with codeTable");
  }
  // the decoder learns on the table's codes: the training loss falls (a quality check, skipped under
  // the sanitizers, ST_TEST_QUICK). On this tiny store (24 training scans) the encoder does not learn to
  // reproduce the codes for new faces, so the validation error is not the measure here (docs/RESULTS.md
  // has the ICT-bench comparison).
  if (!st::test::quickTests()) {
    auto run = [&](const std::string& out, long steps) {
      TrainOptions o = options(out, steps);
      o.codeTable = true;
      o.codeLr = 3e-2;
      return runTrain(o).finalLoss;
    };
    EXPECT_LT(run("longer.safetensors", 300), 0.7 * run("first.safetensors", 1));
  }
}

TEST_F(Train, AugmentBlendResumesExactlyIgnoresThreadsAndChangesTheBatches) {
  auto blend = [&](const std::string& out, long steps) {
    TrainOptions o = options(out, steps);
    o.augmentBlend = 0.5;
    return o;
  };
  const TrainResult straight = runTrain(blend("s.safetensors", 10));
  TrainOptions first = blend("h.safetensors", 5);
  first.checkpointDir = local.file("ck");
  first.checkpointEvery = 5;
  runTrain(first);
  TrainOptions second = blend("r.safetensors", 10);
  second.checkpointDir = local.file("ck");
  second.resume = true;
  EXPECT_EQ(runTrain(second).finalValMm, straight.finalValMm);
  EXPECT_EQ(weights(local.file("s.safetensors")), weights(local.file("r.safetensors")));
  {
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    runTrain(blend("one.safetensors", 10));
  }
  EXPECT_EQ(weights(local.file("s.safetensors")), weights(local.file("one.safetensors")));
  TrainOptions off = blend("off.safetensors", 10);
  off.augmentBlend = 0;
  runTrain(off);
  EXPECT_NE(weights(local.file("s.safetensors")), weights(local.file("off.safetensors")));
  TrainOptions other = blend("x.safetensors", 12);
  other.checkpointDir = local.file("ck");
  other.resume = true;
  other.augmentBlend = 1;
  expectThrowContaining<ValueError>([&] { runTrain(other); }, "augmentBlend 1.0 differs from the checkpoint's 0.5");
  TrainOptions bad = blend("b.safetensors", 1);
  bad.augmentBlend = 1.5;
  expectThrowContaining<ValueError>([&] { runTrain(bad); }, "augmentBlend must be in [0, 1]");
  TrainOptions mixed = blend("m.safetensors", 1);
  mixed.codeTable = true;
  expectThrowContaining<ValueError>([&] { runTrain(mixed); }, "does not combine with codeTable");
}

TEST_F(Train, VarySamplingBlendsEachShapeAtItsOwnPoints) {
  // --augment-blend 1 with --vary-sampling: whatever points a shape's encoder and decoder got (the
  // fixed samples or a vertex window; a vertex window or area-uniform surface points), the partner
  // and the training mean are read at the same points. Checked against the store, read here.
  const io::DatasetStore store(dir_->file("store"));
  std::vector<size_t> train;
  for (size_t s = 0; s < store.scans().size(); ++s)
    if (store.scans()[s].split == "train") train.push_back(s);
  const Index V = store.topologies()[0].vertices;
  Eigen::MatrixXd meanRows = Eigen::MatrixXd::Zero(V, 3);
  for (size_t s : train) meanRows += store.offsets(s, 0, V).cast<double>();
  meanRows /= double(train.size());
  const Mat<float> canonical = store.canonicalRows(0);
  const std::map<std::array<float, 3>, Index> rowAt = rowsByPosition(store);
  const double tolerance = 1e-4 * std::max(1.0, meanRows.cwiseAbs().maxCoeff());

  std::mutex mutex;
  long encoderWindows = 0, encoderSamples = 0, surfaces = 0, windows = 0;
  TrainOptions o = options("vb.safetensors", 6);
  o.varySampling = true;
  o.augmentBlend = 1;
  o.inspectBatch = [&](const BatchView& b) {
    std::lock_guard<std::mutex> lock(mutex);
    for (size_t i = 0; i < b.shapes.size(); ++i) {
      const ShapeSample<float>& s = b.shapes[i];
      ASSERT_GE(b.blendPartner[i], 0);
      const size_t scan = b.scans[i], partner = size_t(b.blendPartner[i]);
      EXPECT_NE(partner, scan);
      const double t = b.blendAngle[i], c = std::cos(t), sn = std::sin(t), m = 1 - c - sn;
      const Eigen::MatrixXd own = store.offsets(scan, 0, V).cast<double>(),
                            theirs = store.offsets(partner, 0, V).cast<double>();
      const Eigen::MatrixXd blended = m * meanRows + c * own + sn * theirs;
      // rows found by their canonical position: a vertex window's points (-1: not a vertex)
      auto rowsOf = [&](const Mat<float>& positions) {
        std::vector<Index> rows;
        for (Index k = 0; k < positions.rows(); ++k) {
          const auto it = rowAt.find({positions(k, 0), positions(k, 1), positions(k, 2)});
          rows.push_back(it == rowAt.end() ? -1 : it->second);
        }
        return rows;
      };
      auto worstAtRows = [&](const std::vector<Index>& rows, const Mat<float>& offsets) {
        double worst = 0;
        for (size_t k = 0; k < rows.size(); ++k)
          worst = std::max(worst, (offsets.row(Index(k)).cast<double>() - blended.row(rows[k])).cwiseAbs().maxCoeff());
        return worst;
      };
      const std::vector<Index> encRows = rowsOf(s.encoderPositions);
      if (std::count(encRows.begin(), encRows.end(), -1) == 0) {
        ++encoderWindows;
        EXPECT_LT(worstAtRows(encRows, s.encoderOffsets), tolerance);
      } else {
        ++encoderSamples;  // the fixed samples: interpolated, checked by the plain blend tests
      }
      const std::vector<SurfacePoint>& pts = b.decoderSurface[i];
      if (pts.empty()) {
        ++windows;
        const std::vector<Index> decRows = rowsOf(s.decoderPositions);
        ASSERT_EQ(std::count(decRows.begin(), decRows.end(), -1), 0);
        EXPECT_LT(worstAtRows(decRows, s.decoderOffsets), tolerance);
        continue;
      }
      ++surfaces;
      ASSERT_EQ(Index(pts.size()), s.decoderPositions.rows());
      double worstPosition = 0, worstOffset = 0;
      for (size_t k = 0; k < pts.size(); ++k) {
        const SurfacePoint& p = pts[k];
        EXPECT_NEAR(p.weight[0] + p.weight[1] + p.weight[2], 1.0f, 1e-5f);
        Eigen::RowVector3d position = Eigen::RowVector3d::Zero(), offset = Eigen::RowVector3d::Zero();
        for (int j = 0; j < 3; ++j) {
          position += double(p.weight[j]) * canonical.row(p.corner[j]).cast<double>();
          offset += double(p.weight[j]) * blended.row(p.corner[j]);
        }
        worstPosition =
            std::max(worstPosition, (s.decoderPositions.row(Index(k)).cast<double>() - position).cwiseAbs().maxCoeff());
        worstOffset = std::max(worstOffset, (s.decoderOffsets.row(Index(k)).cast<double>() - offset).cwiseAbs().maxCoeff());
      }
      EXPECT_LT(worstPosition, 1e-4 * std::max(1.0, double(canonical.cwiseAbs().maxCoeff())));
      EXPECT_LT(worstOffset, tolerance);
    }
  };
  runTrain(o);
  // 6 steps of 3 shapes, two coins each: every kind of point set came up
  EXPECT_EQ(encoderWindows + encoderSamples, 18);
  EXPECT_EQ(surfaces + windows, 18);
  EXPECT_GT(encoderWindows, 0);
  EXPECT_GT(encoderSamples, 0);
  EXPECT_GT(surfaces, 0);
  EXPECT_GT(windows, 0);
  // exact resume, the same weights on one thread, and blending changes them
  expectExactAndChangedByBlending(o, 3);
}

TEST_F(Train, DisentangledBlendKeepsEachGroupsIdentitySharedAndItsBlendWeightsConsistent) {
  // --augment-blend 1 with --disentangle: every group of two scans of a subject is blended with two
  // scans of one other subject at one angle, so that both blends share an identity, and each blend's
  // weights are blended as its shape is. Checked against the store, read here independently.
  const io::DatasetStore store(dir_->file("store"));
  std::vector<size_t> train;
  for (size_t s = 0; s < store.scans().size(); ++s)
    if (store.scans()[s].split == "train") train.push_back(s);
  std::set<std::string> nameSet;
  for (const io::StoreScan& sc : store.scans())
    for (const auto& [name, value] : sc.blendweights) nameSet.insert(name);
  const std::vector<std::string> names(nameSet.begin(), nameSet.end());
  auto weightsOf = [&](size_t scan) {
    Eigen::RowVectorXd e = Eigen::RowVectorXd::Zero(Index(names.size()));
    for (const auto& [name, value] : store.scans()[scan].blendweights)
      e[Index(std::lower_bound(names.begin(), names.end(), name) - names.begin())] = value;
    return e;
  };
  const Index V = store.topologies()[0].vertices;
  Eigen::MatrixXd meanRows = Eigen::MatrixXd::Zero(V, 3);
  Eigen::RowVectorXd meanWeights = Eigen::RowVectorXd::Zero(Index(names.size()));
  const size_t ids = store.scans()[train[0]].identityCoefficients.size();
  ASSERT_GT(ids, 0u);
  Eigen::RowVectorXd meanIdentity = Eigen::RowVectorXd::Zero(Index(ids));
  auto identityOf = [&](size_t scan) {
    return Eigen::Map<const Eigen::RowVectorXd>(store.scans()[scan].identityCoefficients.data(), Index(ids));
  };
  for (size_t s : train) {
    meanRows += store.offsets(s, 0, V).cast<double>();
    meanWeights += weightsOf(s);
    meanIdentity += identityOf(s);
  }
  meanRows /= double(train.size());
  meanWeights /= double(train.size());
  meanIdentity /= double(train.size());
  const std::map<std::array<float, 3>, Index> rowAt = rowsByPosition(store);

  std::mutex mutex;
  long groupsSeen = 0;
  std::set<size_t> partnersSeen;
  TrainOptions o = options("b.safetensors", 6);
  o.disentangle = true;
  o.batch = 4;
  o.augmentBlend = 1;
  o.inspectBatch = [&](const BatchView& b) {
    std::lock_guard<std::mutex> lock(mutex);
    ASSERT_EQ(b.groups, (std::vector<size_t>{2, 2}));
    for (size_t g = 0; g < b.groups.size(); ++g) {
      const size_t first = 2 * g;
      const std::string& subject = store.scans()[b.scans[first]].subject;
      ASSERT_GE(b.blendPartner[first], 0);
      const std::string& partnerSubject = store.scans()[size_t(b.blendPartner[first])].subject;
      EXPECT_NE(partnerSubject, subject);
      EXPECT_NE(b.blendPartner[first], b.blendPartner[first + 1]);  // two scans of the partner: it has four
      Eigen::RowVectorXd sharedIdentity;
      for (size_t i = first; i < first + 2; ++i) {
        const size_t scan = b.scans[i], partner = size_t(b.blendPartner[i]);
        EXPECT_EQ(store.scans()[partner].subject, partnerSubject);
        EXPECT_EQ(b.blendAngle[i], b.blendAngle[first]);
        const double t = b.blendAngle[i], c = std::cos(t), sn = std::sin(t), m = 1 - c - sn;
        EXPECT_GE(t, 0.0);
        EXPECT_LE(t, 1.5707963267948966);
        // the blend weights: blended like the shape, with the training mean
        const Eigen::RowVectorXd want = m * meanWeights + c * weightsOf(scan) + sn * weightsOf(partner);
        EXPECT_LT((b.blendweights.row(Index(i)).cast<double>() - want).cwiseAbs().maxCoeff(), 1e-5);
        // the decoder targets, row by row
        const ShapeSample<float>& s = b.shapes[i];
        const Mat<float> own = store.offsets(scan, 0, V), theirs = store.offsets(partner, 0, V);
        double worst = 0;
        for (Index k = 0; k < s.decoderPositions.rows(); ++k) {
          const Index r = rowAt.at({s.decoderPositions(k, 0), s.decoderPositions(k, 1), s.decoderPositions(k, 2)});
          const Eigen::RowVector3d expect = m * meanRows.row(r) + c * own.row(r).cast<double>() +
                                            sn * theirs.row(r).cast<double>();
          worst = std::max(worst, (s.decoderOffsets.row(k).cast<double>() - expect).cwiseAbs().maxCoeff());
        }
        EXPECT_LT(worst, 1e-4 * std::max(1.0, meanRows.cwiseAbs().maxCoeff()));
        // the generator's identity of the blend: the same for both shapes of the group
        const Eigen::RowVectorXd identity = m * meanIdentity + c * identityOf(scan) + sn * identityOf(partner);
        if (i == first)
          sharedIdentity = identity;
        else
          EXPECT_LT((identity - sharedIdentity).cwiseAbs().maxCoeff(), 1e-9);
        partnersSeen.insert(partner);
      }
      ++groupsSeen;
    }
  };
  runTrain(o);
  EXPECT_EQ(groupsSeen, 6 * 2);        // 6 steps of 2 groups
  EXPECT_GT(partnersSeen.size(), 4u);  // the partners vary
  // exact resume, the same weights on one thread, and blending changes them
  expectExactAndChangedByBlending(o, 3);
}

TEST_F(Train, ExpressionDeltaDecodesEachGroupAtSharedPointsResumesExactlyAndChangesTraining) {
  // --expression-delta: the two scans of a subject group are decoded at the first one's points (a
  // vertex window, or area-uniform surface points under --vary-sampling), each with its own targets
  const io::DatasetStore store(dir_->file("store"));
  const Index V = store.topologies()[0].vertices;
  const std::map<std::array<float, 3>, Index> rowAt = rowsByPosition(store);
  std::mutex mutex;
  long windows = 0, surfaces = 0;
  TrainOptions o = options("d.safetensors", 6);
  o.disentangle = true;
  o.batch = 4;
  o.decoderPoints = 40;
  o.varySampling = true;
  o.expressionDelta = 2;
  o.inspectBatch = [&](const BatchView& b) {
    std::lock_guard<std::mutex> lock(mutex);
    ASSERT_EQ(b.groups, (std::vector<size_t>{2, 2}));
    for (size_t first = 0; first < 4; first += 2) {
      const ShapeSample<float>&a = b.shapes[first], &f = b.shapes[first + 1];
      EXPECT_EQ(store.scans()[b.scans[first]].subject, store.scans()[b.scans[first + 1]].subject);
      ASSERT_EQ(f.decoderPositions.rows(), 80);  // --decoder-points for each of the two
      EXPECT_EQ(f.decoderPositions, a.decoderPositions);
      EXPECT_NE(f.decoderOffsets, a.decoderOffsets);  // two expressions
      if (!b.decoderSurface[first].empty()) {
        ++surfaces;
        ASSERT_EQ(b.decoderSurface[first + 1].size(), b.decoderSurface[first].size());
        for (size_t k = 0; k < b.decoderSurface[first].size(); ++k)
          for (int j = 0; j < 3; ++j) {
            EXPECT_EQ(b.decoderSurface[first + 1][k].corner[j], b.decoderSurface[first][k].corner[j]);
            EXPECT_EQ(b.decoderSurface[first + 1][k].weight[j], b.decoderSurface[first][k].weight[j]);
          }
        continue;
      }
      ++windows;
      EXPECT_TRUE(b.decoderSurface[first + 1].empty());
      const Mat<float> own = store.offsets(b.scans[first + 1], 0, V);  // the follower's own targets
      for (Index k = 0; k < f.decoderPositions.rows(); ++k) {
        const Index r = rowAt.at({f.decoderPositions(k, 0), f.decoderPositions(k, 1), f.decoderPositions(k, 2)});
        ASSERT_EQ(f.decoderOffsets.row(k), own.row(r)) << k;
      }
    }
  };
  runTrain(o);
  EXPECT_GT(windows, 0);
  EXPECT_GT(surfaces, 0);
  // exact resume, the same weights on one thread, and the term changes them
  expectExactAndChangedBy(o, 3, [](TrainOptions& off) { off.expressionDelta = 0; });
  TrainOptions other = o;
  other.inspectBatch = nullptr;
  other.out = local.file("x.safetensors");
  other.steps = 8;
  other.checkpointDir = local.file("resumed-ck");
  other.resume = true;
  other.expressionDelta = 1;
  expectThrowContaining<ValueError>([&] { runTrain(other); }, "expressionDelta 1.0 differs from the checkpoint's 2.0");
  TrainOptions plain = options("p.safetensors", 1);
  plain.expressionDelta = 1;
  expectThrowContaining<ValueError>([&] { runTrain(plain); }, "expressionDelta needs disentangle");
  TrainOptions distance = other;
  distance.resume = false;
  distance.distanceLoss = true;
  expectThrowContaining<ValueError>([&] { runTrain(distance); }, "expressionDelta needs loss squared");
  distance.distanceLoss = false;
  distance.expressionDelta = -1;
  expectThrowContaining<ValueError>([&] { runTrain(distance); }, "expressionDelta must be non-negative");
}

TEST_F(Train, InitStartsFromTheModelsWeightsAndFineTunes) {
  const TrainResult base = runTrain(options("base.safetensors", 10));
  // a vanishing learning rate: the weights stay the model's, bit for bit, and so does its validation error
  TrainOptions keep = options("kept.safetensors", 1);
  keep.config.clear();
  keep.init = local.file("base.safetensors");
  keep.learningRate = 1e-30;
  keep.warmup = 0;
  const TrainResult kept = runTrain(keep);
  EXPECT_EQ(weights(local.file("base.safetensors")), weights(local.file("kept.safetensors")));
  EXPECT_EQ(base.finalValMm, kept.finalValMm);
  EXPECT_EQ(io::loadModel(local.file("base.safetensors")).samples->face,
            io::loadModel(local.file("kept.safetensors")).samples->face);  // the same sample count: its samples
  // fine-tuning at the usual rate goes on learning from there
  TrainOptions tune = options("tuned.safetensors", 10);
  tune.config.clear();
  tune.init = local.file("base.safetensors");
  const TrainResult tuned = runTrain(tune);
  EXPECT_LT(tuned.finalValMm, base.finalValMm);
  // another sample count: fresh samples of that count
  TrainOptions fewer = options("fewer.safetensors", 1);
  fewer.config.clear();
  fewer.init = local.file("base.safetensors");
  fewer.encoderSamples = 100;
  runTrain(fewer);
  EXPECT_EQ(io::loadModel(local.file("fewer.safetensors")).samples->face.size(), 100u);
  // refused: an architecture beside the model's, and a model of another canonical surface
  TrainOptions both = options("both.safetensors", 1);
  both.init = local.file("base.safetensors");
  expectThrowContaining<ValueError>([&] { runTrain(both); }, "config and init exclude each other");
  io::Model moved = io::loadModel(local.file("base.safetensors"));
  moved.canonical.vertices *= 1.1f;
  io::saveModel(local.file("moved.safetensors"), moved);
  TrainOptions other = options("other.safetensors", 1);
  other.config.clear();
  other.init = local.file("moved.safetensors");
  expectThrowContaining<ValueError>([&] { runTrain(other); }, "moved.safetensors: its canonical surface differs");
  EXPECT_FALSE(fs::exists(local.file("both.safetensors")));
  EXPECT_FALSE(fs::exists(local.file("other.safetensors")));
}

TEST_F(Train, RejectsMismatchedResumeAndBadOptions) {
  TrainOptions o = options("m.safetensors", 4);
  o.checkpointDir = local.file("ck");
  runTrain(o);
  TrainOptions other = options("m2.safetensors", 8);
  other.checkpointDir = local.file("ck");
  other.resume = true;
  other.batch = 2;
  expectThrowContaining<ValueError>([&] { runTrain(other); }, "batch 2 differs from the checkpoint's 3");
  TrainOptions otherLoss = options("m2.safetensors", 8);
  otherLoss.checkpointDir = local.file("ck");
  otherLoss.resume = true;
  otherLoss.distanceLoss = true;
  expectThrowContaining<ValueError>([&] { runTrain(otherLoss); }, "trained with loss squared, not distance");
  TrainOptions tight = options("m3.safetensors", 4);
  tight.memoryLimitMiB = 8;
  expectThrowContaining<ValueError>([&] { runTrain(tight); }, "memoryLimitMiB 8 MiB is below");
  TrainOptions noData = options("m4.safetensors", 4);
  noData.data = local.file("missing-store");
  EXPECT_THROW(runTrain(noData), Error);
  TrainOptions zero = options("m5.safetensors", 0);
  expectThrowContaining<ValueError>([&] { runTrain(zero); }, "steps must be at least 1");
  EXPECT_FALSE(fs::exists(local.file("m5.safetensors")));
}

}  // namespace
}  // namespace st::pipeline
