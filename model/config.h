// Model hyper-parameters and normalisation: the JSON object stored in
// __metadata__["shape_transformer"] of a model file (MODEL-SPEC.md).
#pragma once
#include <array>
#include <string>

#include "model/errors.h"

namespace st {

struct ModelConfig {
  int width = 64;         ///< token width w
  int heads = 4;          ///< attention heads H (w % H == 0)
  int encoderBlocks = 4;  ///< XCiT blocks in the encoder
  int decoderBlocks = 4;  ///< XCiT blocks in the decoder
  int mlpRatio = 4;       ///< r: hidden width of each block's MLP is r*w
  int codeSize = 64;      ///< C
  double layerNormEps = 1e-6;
  std::array<double, 3> positionCenter{0, 0, 0};
  double positionScale = 1.0;
  double offsetScale = 1.0;
  std::string units = "mm";
  int identityCodeSize = 0;  ///< >0 with expressionInputs>0: disentangled variant
  int expressionInputs = 0;
  /// L > 0: the code's first L entries are the coefficients of the model's linear
  /// basis (model/linear_basis.h; format 2 of MODEL-SPEC.md); 0: none (format 1).
  int linearCodeSize = 0;

  int headDim() const { return width / heads; }
  bool disentangled() const { return identityCodeSize > 0 && expressionInputs > 0; }
  /// The expression part of the code: code_size - identity_code_size (0 when not disentangled).
  int expressionCodeSize() const { return disentangled() ? codeSize - identityCodeSize : 0; }

  /// Throws ValueError naming the first field that is out of range.
  void validate() const {
    auto need = [](bool ok, const char* what) {
      if (!ok) throw ValueError(std::string("model config: ") + what);
    };
    need(width > 0 && width <= 4096, "width must be in 1..4096");
    need(heads > 0 && width % heads == 0, "width must be a multiple of heads");
    need(encoderBlocks >= 0 && encoderBlocks <= 64, "encoder_blocks must be in 0..64");
    need(decoderBlocks >= 0 && decoderBlocks <= 64, "decoder_blocks must be in 0..64");
    need(mlpRatio > 0 && mlpRatio <= 64, "mlp_ratio must be in 1..64");
    need(codeSize > 0 && codeSize <= 65536, "code_size must be in 1..65536");
    need(layerNormEps > 0 && layerNormEps < 1, "layer_norm_eps must be in (0, 1)");
    need(positionScale > 0 && positionScale < 1e30, "position_scale must be positive and finite");
    need(offsetScale > 0 && offsetScale < 1e30, "offset_scale must be positive and finite");
    for (double c : positionCenter) need(c == c && c > -1e30 && c < 1e30, "position_center must be finite");
    need(identityCodeSize >= 0 && identityCodeSize <= codeSize, "identity_code_size must be in 0..code_size");
    need(expressionInputs >= 0 && expressionInputs <= 4096, "expression_inputs must be in 0..4096");
    need((identityCodeSize > 0) == (expressionInputs > 0),
         "identity_code_size and expression_inputs must both be zero or both positive");
    need(identityCodeSize < codeSize || identityCodeSize == 0,
         "identity_code_size must be below code_size (the rest is the expression part)");
    need(linearCodeSize >= 0 && linearCodeSize <= codeSize, "linear_code_size must be in 0..code_size");
    need(linearCodeSize == 0 || !disentangled(),
         "linear_code_size does not combine with the disentangled variant (identity_code_size) yet");
  }
};

}  // namespace st
