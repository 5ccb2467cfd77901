// PLY meshes (Turk 1994; http://paulbourke.net/dataformats/ply/).
//
// Layout: an ASCII header, then the elements' data in header order.
//   ply
//   format binary_little_endian 1.0        (or binary_big_endian, or ascii)
//   comment ...
//   element vertex V
//   property float x                       (any scalar type, any order;
//   property float y                        extra properties are skipped;
//   property float z                        u/v, s/t or texture_u/texture_v: UVs)
//   element face F
//   property list uchar int vertex_indices (or vertex_index; any integer types)
//   property list uchar float texcoord     (optional: 2 values per corner)
//   element tristrips 1                    (optional: strips, -1 restarts)
//   property list int int vertex_indices
//   end_header
//   <V vertex records><F face records>...
// Scalar types: char/int8 uchar/uint8 short/int16 ushort/uint16 int/int32
// uint/uint32 float/float32 double/float64. Polygons are fan-triangulated;
// strips alternate orientation and drop degenerate triangles. Other elements
// are skipped, also when they hold lists.
//
// Nothing is trusted: element counts are checked against the bytes left
// before anything is allocated, list lengths and indices against their
// ranges, coordinates must be finite. Errors (FormatError) name the file and
// the byte offset (binary) or line (ascii, header).
#pragma once
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "io/mesh.h"

namespace st::io {

Mesh readPly(const std::string& path);
Mesh parsePly(std::string_view bytes, const std::string& nameForErrors);
/// Binary little-endian: float x y z (and u v when present), uchar/int faces
/// (and per-corner texcoord lists when present). Atomic.
/// vertexColors (optional): V x 3 bytes, written as uchar red, green, blue.
void writePly(const std::string& path, const Mesh& mesh, const std::vector<uint8_t>* vertexColors = nullptr);

}  // namespace st::io
