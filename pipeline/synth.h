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

namespace st::pipeline {

struct SynthIctOptions {
  std::string out, faceModel;  ///< faceModel: empty = the bundled ICT model
  long count = 2000, perSubject = 10, valCount = -1;  ///< valCount < 0: count / 10
  uint64_t seed = 0;
  double activeProbability = 0.1;
};
void runSynthIct(const SynthIctOptions& o);

/// The bundled ICT-FaceKit model file (data/ict-face/ict-face-model.safetensors).
std::string bundledFaceModel();

}  // namespace st::pipeline
