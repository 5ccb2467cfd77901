// Wavefront OBJ meshes.
//
// Layout: one statement per line ('\' at the end of a line continues it):
//   # comment
//   v x y z [w | r g b]     position (w / colours ignored)
//   vt u [v [w]]            texture coordinate
//   vn x y z                normal (indices checked, values not kept)
//   f a b c ...             polygon; each corner v, v/vt, v//vn or v/vt/vn,
//                           1-based, negative = relative to the end so far
//   g o s usemtl mtllib l p vp ...   grouping, materials, lines, points: skipped
// Polygons are fan-triangulated. Texture coordinates become per-corner
// texcoords (Mesh::texcoords + Mesh::faceTexcoords); faces must use them all
// or none.
//
// Errors (FormatError) name the file and the line: unknown statements,
// malformed numbers, non-finite values, indices out of range or zero.
// The writer uses 9 significant digits, so float positions round-trip exactly.
#pragma once
#include <string>
#include <string_view>

#include "io/mesh.h"

namespace st::io {

Mesh readObj(const std::string& path);
Mesh parseObj(std::string_view text, const std::string& nameForErrors);
/// v, vt (when the mesh has per-corner texcoords, or per-vertex uv), f. Atomic.
void writeObj(const std::string& path, const Mesh& mesh);
/// The text writeObj writes (for callers that commit several files together).
std::string formatObj(const Mesh& mesh);

}  // namespace st::io
