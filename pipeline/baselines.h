// Baselines that `evaluate` compares the transformer with, trained on the same
// dataset store and evaluated by the same command.
//
// PCA (a linear 3DMM with the transformer's code size): the mean training
// shape and the top K principal directions of the training scans, by a
// randomized SVD (Halko, Martinsson & Tropp 2011: Gaussian range finder with
// oversampling and power iterations) that streams the scans from the store,
// so memory is O(K x 3V) whatever the number of scans. Written as a linear
// shape model file (io/linear_model.h: `neutral` = the mean, `identity` = the
// K modes scaled by their standard deviations, so that coefficients are about
// N(0, 1); no expression modes), the format `synth` reads its face model in.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "io/linear_model.h"
#include "io/mesh.h"

namespace st::pipeline {

struct PcaOptions {
  std::string data, out;
  long components = 64;
  long oversampling = 10;
  long powerIterations = 3;
  long seed = 0;
};

struct PcaResult {
  io::LinearShapeModel model;
  std::vector<double> singularValues;  ///< of the centred data matrix, descending
  size_t scans = 0;
  double explainedFraction = 0;  ///< of the total variance, by the K modes
};

/// PCA of the store's training scans of topology 0 (in original vertex order).
PcaResult trainPca(const PcaOptions& options);
void runBaselinePca(const PcaOptions& options);

/// Least-squares coefficients of `target` (V x 3) over the model's modes, fitted
/// on the vertices with keep[v] (all when empty), with a small ridge so that
/// sparse input stays well posed; returns the reconstruction at every vertex.
Mat<float> linearReconstruct(const io::LinearShapeModel& model, const Mat<float>& target,
                             const std::vector<char>& keep = {});

void writeLinearShapeModel(const std::string& path, const io::LinearShapeModel& model);

/// Whether a safetensors file is a linear shape model (a `neutral` tensor and no
/// shape-transformer metadata) rather than a transformer.
bool isLinearModelFile(const std::string& path);

}  // namespace st::pipeline
