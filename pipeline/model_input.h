// The encoder's input for a mesh in a model's canonical topology (MODEL-SPEC.md,
// "Encoding a mesh"): every canonical vertex, or the model's fixed surface
// samples with offsets interpolated barycentrically; a mask keeps a subset.
#pragma once
#include <string>
#include <vector>

#include "io/model_file.h"

namespace st::pipeline {

struct PointSet {
  Mat<float> positions, offsets;  ///< N x 3 canonical positions and mesh - canonical
};

/// vertices: V x 3 in the canonical's vertex order. keep (optional, V entries):
/// the vertices the encoder may use; a surface sample is used when all three
/// corners of its triangle are kept. Throws ShapeError / ValueError naming `what`.
PointSet encoderInput(const io::Model& model, const Mat<float>& vertices, const std::vector<char>* keep,
                      const std::string& what);

/// The same for offsets given at the canonical vertices (V x 3).
PointSet encoderInputFromOffsets(const io::Model& model, const Mat<float>& offsets, const std::vector<char>* keep,
                                 const std::string& what);

/// Millimetres per model unit ("mm", "cm", "m", "in"); ValueError otherwise.
double millimetresPerUnit(const std::string& units);

}  // namespace st::pipeline
