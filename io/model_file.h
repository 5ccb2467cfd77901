// A whole model in one safetensors file (MODEL-SPEC.md, "Weight file"):
// every parameter tensor (F32, PyTorch names and [out, in] layouts), the
// canonical surface (`canonical.vertices` F32 [V, 3], `canonical.faces` I32
// [F, 3], optional `canonical.uv` F32 [V, 2] per vertex), the optional fixed
// encoder sample set (`encoder.samples.face` I32 [S], `encoder.samples.barycentric`
// F32 [S, 3]), the optional Gaussian of the training codes that `sample` draws
// from (`statistics.code_mean` F32 [C], `statistics.code_covariance` F32 [C, C];
// written by train, this project's addition to MODEL-SPEC), the optional
// expression support of a disentangled model (`statistics.expression_support`
// F32 [V]: per canonical vertex, how far the training subjects' own scans move
// it, in model units; also this project's addition) and the config as JSON in
// __metadata__["shape_transformer"].
//
// Format 2 (MODEL-SPEC.md, "Linear basis"): a config with linear_code_size L > 0
// and the tensors `linear.mean` F32 [V, 3] and `linear.basis` F32 [L, V, 3]
// (model/linear_basis.h). Models without a basis are written as format 1,
// byte for byte as before; both formats are read.
//
// The reader rejects, naming the tensor: a missing or unknown tensor, a wrong
// shape or dtype, non-finite values, face or sample indices out of range,
// barycentric weights that do not sum to 1, an unknown `format`, and config
// fields that are missing, unknown or out of range.
#pragma once
#include <optional>
#include <string>
#include <vector>

#include "io/mesh.h"
#include "io/safetensors.h"
#include "model/config.h"
#include "model/linear_basis.h"
#include "model/parameters.h"

namespace st::io {

inline constexpr const char* kModelFormat = "shape-transformer/1";
/// The format of models with a linear basis (config linear_code_size > 0).
inline constexpr const char* kModelFormatLinear = "shape-transformer/2";

struct EncoderSamples {
  std::vector<int32_t> face;  ///< S canonical triangle indices
  Mat<float> barycentric;     ///< S x 3 weights of the triangle's corners
};

/// The distribution of the training codes: mean and covariance (C and C x C).
struct CodeDistribution {
  RowVec<double> mean;
  Mat<double> covariance;
  long count = 0;  ///< codes it was fitted to (not stored)
};

struct Model {
  Parameters<float> params;
  Mesh canonical;
  std::optional<EncoderSamples> samples;
  std::optional<CodeDistribution> codeDistribution;
  /// Disentangled models: the blend-weight name of each of the E expression
  /// inputs, in order (__metadata__["expression_names"], a JSON array of strings).
  std::vector<std::string> expressionNames;
  /// Disentangled models (optional): per canonical vertex, the largest extent of
  /// any training subject's scans there (the diagonal of the box of its
  /// positions), in model units. Zero where no expression ever moved it; empty
  /// when the model has none (pipeline/apps/applications.h, expressionSupport).
  std::vector<float> expressionSupport;
  /// Format 2 (config().linearCodeSize > 0): the linear basis at the canonical vertices.
  std::optional<LinearBasis<float>> linear;
  /// How `train` made the model (__metadata__["training_recipe"], JSON; empty: not recorded).
  std::string recipe;
  const ModelConfig& config() const { return params.config(); }
};

Model loadModel(const std::string& path);
/// The same from a file's bytes; `path` names it in errors.
Model modelFromBytes(const std::string& bytes, const std::string& path);
void saveModel(const std::string& path, const Model& model);
/// The in-memory forms (training checkpoints add their own tensors to them).
/// A file whose __metadata__ has a "training" entry is a checkpoint: its
/// `training.*` tensors are not the model's and are skipped by the reader.
SafetensorsFile modelToSafetensors(const Model& model);
Model modelFromSafetensors(const SafetensorsFile& file, const std::string& path);

/// The config object of MODEL-SPEC.md. `where` names the source in errors.
std::string configToJson(const ModelConfig& config);
/// Strict: every architecture key is required in model metadata
/// (requireAll); unknown keys are rejected. Without `validate` the caller
/// completes the config and calls validate() itself (train --disentangle
/// fills in the identity split and the store's blend-weight count).
ModelConfig configFromJson(const std::string& json, const std::string& where, bool requireAll,
                           const ModelConfig& defaults = {}, bool validate = true);

}  // namespace st::io
