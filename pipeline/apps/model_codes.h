// A model file's encode and decode, whatever its format: the network of
// MODEL-SPEC.md, and for a format-2 model (config linear_code_size L > 0) its
// linear basis as well (model/linear_basis.h):
//
//   encode: a = the ridge least-squares coefficients of the basis fitted to the
//           input's offsets at every input vertex (every kept vertex, the
//           landmarks or the markers; not only the encoder's samples, from which
//           a linear fit is far worse), then the network's encoder on its usual
//           tokens with the offsets the basis leaves; code = [a ; code[L, C)].
//           With L = C the network's encoder is not needed.
//   decode: the network's offsets plus mean(p) + B(p) a of each point's code.
//
// Every command encodes and decodes through these, so a format-1 model behaves
// exactly as before (the network's encode and decode, unchanged).
#pragma once
#include <string>
#include <vector>

#include "io/model_file.h"
#include "model/linear_basis.h"
#include "model/network.h"
#include "pipeline/apps/applications.h"
#include "pipeline/apps/model_input.h"

namespace st::pipeline {

/// Where `points` (N x 3, canonical space) lie on the model's canonical surface:
/// the canonical vertices themselves when the points are they (N = V and `faces`
/// equal to the canonical's, or the positions equal to 1e-5 of the extent), else
/// each point's closest point on the canonical triangles (Embree). ValueError
/// "`what` I is farther than ..." when point I lies farther than 10 % of
/// position_scale (`what` names the file and the kind of point: "a.ply: vertex").
std::vector<SurfacePoint> canonicalLocations(const io::Model& model, PointsRef<float> points, const io::Faces* faces,
                                             const std::string& what);

/// The code of a scan: `tokens` is the network encoder's input; `fit` (format 2)
/// the points the linear coefficients are fitted to. Both need `at` for a
/// format-2 model (ShapeError otherwise); `fit` null: the tokens.
/// `cache` (may be null) keeps the linear fit's factorisation for the next call at the same points.
RowVec<float> encodeCode(const io::Model& model, const PointSet& tokens, const PointSet* fit,
                         const ChunkOptions& options = {}, Workspace<float>* workspace = nullptr,
                         LinearFitCache<float>* cache = nullptr);

/// A format-2 model's linear fit for a mesh in the canonical topology (V x 3):
/// the selected vertices (every kept one, a random subset of them with --points),
/// or the landmarks or markers themselves (the tokens). Its `at` is set.
PointSet linearFitInput(const io::Model& model, const Mat<float>& vertices, const EncoderSelection& selection);

/// The code of a mesh in the canonical topology from the selected input:
/// encodeCode(selectEncoderInput(...), linearFitInput(...) for format 2).
RowVec<float> encodeMesh(const io::Model& model, const Mat<float>& vertices, const EncoderSelection& selection,
                         const std::string& what, const ChunkOptions& options = {},
                         Workspace<float>* workspace = nullptr);

/// The model's offsets (N x 3, model units) at canonical `points` for `codes`:
/// decode() of the network, plus the linear part of each point's code (the first
/// table's rows; style mixing drives the basis with block 0's code). `located`:
/// canonicalLocations(points) when the caller has them (format 2 only; computed
/// when null).
Mat<float> decodeOffsets(const io::Model& model, const DecoderCodes<float>& codes, PointsRef<float> points,
                         const ChunkOptions& options = {}, Workspace<float>* workspace = nullptr,
                         const std::vector<SurfacePoint>* located = nullptr);

/// The linear part alone (zero rows for a format-1 model), for callers that hand the
/// network's part to the engine themselves (training, fitting).
Mat<float> linearPart(const io::Model& model, const DecoderCodes<float>& codes, const std::vector<SurfacePoint>& at);

/// Copies the UVs of `uvMesh` (per vertex, or per corner with seams) onto `canonical`,
/// which it must match vertex for vertex and face for face; ShapeError naming `what`
/// otherwise, ValueError for a mesh without UVs.
void attachUvs(io::Mesh& canonical, const io::Mesh& uvMesh, const std::string& what);

}  // namespace st::pipeline
