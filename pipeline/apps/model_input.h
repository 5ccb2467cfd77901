// The encoder's input for a mesh in a model's canonical topology (MODEL-SPEC.md,
// "Encoding a mesh"): every canonical vertex, or the model's fixed surface
// samples with offsets interpolated barycentrically; a mask keeps a subset.
#pragma once
#include <string>
#include <vector>

#include "io/model_file.h"
#include "model/surface_point.h"

namespace st::pipeline {

/// model/surface_point.h: the corners of a triangle and their barycentric weights.
using st::SurfacePoint;

struct PointSet {
  Mat<float> positions, offsets;  ///< N x 3 canonical positions and mesh - canonical
  /// Where each point lies on the canonical surface (a format-2 model's linear
  /// basis is read there); empty when the set is not on the canonical's triangles.
  std::vector<SurfacePoint> at;
};


/// Where the model's encoder looks: its fixed surface samples, or every vertex
/// when it has none; with `keep` (V entries), the kept vertices and the
/// samples whose three corners are kept. Throws ShapeError / ValueError
/// (nothing left) naming `what`.
std::vector<SurfacePoint> encoderPoints(const io::Model& model, const std::vector<char>* keep, const std::string& what);

/// values (V x 3, one row per vertex) at the points, by barycentric interpolation.
Mat<float> interpolateAt(const Mat<float>& values, const std::vector<SurfacePoint>& points);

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
