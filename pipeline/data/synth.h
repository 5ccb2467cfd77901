// Synthetic data sets (DATA.md).
//
// `synth ict`: the ICT-bench distribution from the ICT-FaceKit linear model.
//  - identity a ~ N(0, 1)^K, each component clipped to [-3, 3], one per subject;
//  - expression: each of the J blendshapes independently active with
//    probability 0.1, weight U(0, 1), else 0; one draw per scan;
//  - mesh = neutral + sum a_k I_k + sum b_j E_j, in mm;
//  - `count` training scans in subjects of `perSubject` scans, then `valCount`
//    validation scans of fresh subjects (a split by subject);
//  - every draw is a function of (seed, subject) or (seed, scan), so the set is
//    the same for any thread count.
// Output: DIR/neutral.ply (the canonical, with faces), DIR/scans/*.ply
// (vertices only, the canonical's order) and DIR/manifest.json (DESIGN.md's
// manifest plus each scan's true coefficients: `identity_coefficients` and
// all nonzero `blendweights`).
#pragma once
#include <cstdint>
#include <string>

#include "io/mesh.h"
#include "pipeline/report.h"

namespace st::pipeline {

struct SynthIctOptions {
  std::string out, faceModel;                         ///< faceModel: empty = the bundled ICT model
  long count = 2000, perSubject = 10, valCount = -1;  ///< valCount < 0: count / 10
  uint64_t seed = 0;
  double activeProbability = 0.1;
  Report report;  ///< progress and the summary line
};
void runSynthIct(const SynthIctOptions& o);

// `synth dense-actor`: the stand-in for 24 dense scans of one actor (DATA.md),
// honestly synthetic detail on real geometry.
//  - one ICT identity (a ~ N(0, 1)^K clipped to [-3, 3]) and `scans` expression
//    draws (each blendshape active with probability 0.1 at weight U(0, 1));
//  - the coarse meshes are subdivided linearly (edge midpoints, repeated until
//    at least `vertices` vertices: 3 levels give 713k for the ICT face), so
//    every scan keeps the same vertex correspondence;
//  - fine detail in canonical space along the dense canonical's normals, a
//    deterministic function of (canonical position, blend weights, seed):
//    a static pore field (3 octaves of value noise, 0.8 mm base wavelength,
//    ~0.1 mm amplitude) plus expression-driven wrinkles: horizontal forehead
//    lines (9 mm apart, up to 0.8 mm deep) with the brow-raise blendshapes and
//    crow's feet (radial lines at the outer eye corners, up to 0.5 mm) with
//    eyeSquint_L/R.
// Output: DIR/neutral.ply (dense canonical, with faces), DIR/scans/*.ply and
// DIR/manifest.json (all scans `train`, with blend weights and coefficients).
struct SynthDenseActorOptions {
  std::string out, faceModel;
  long scans = 24, vertices = 500000;
  uint64_t seed = 0;
  Report report;  ///< progress and the summary line
};
void runSynthDenseActor(const SynthDenseActorOptions& o);

}  // namespace st::pipeline
