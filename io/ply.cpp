#include "io/ply.h"

#include <cmath>
#include <cstring>
#include <sstream>
#include <vector>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

namespace {

enum class Scalar { I8, U8, I16, U16, I32, U32, F32, F64, None };

Scalar scalarFromName(const std::string& s) {
  if (s == "char" || s == "int8") return Scalar::I8;
  if (s == "uchar" || s == "uint8") return Scalar::U8;
  if (s == "short" || s == "int16") return Scalar::I16;
  if (s == "ushort" || s == "uint16") return Scalar::U16;
  if (s == "int" || s == "int32") return Scalar::I32;
  if (s == "uint" || s == "uint32") return Scalar::U32;
  if (s == "float" || s == "float32") return Scalar::F32;
  if (s == "double" || s == "float64") return Scalar::F64;
  return Scalar::None;
}

size_t scalarSize(Scalar s) {
  switch (s) {
    case Scalar::I8:
    case Scalar::U8:
      return 1;
    case Scalar::I16:
    case Scalar::U16:
      return 2;
    case Scalar::I32:
    case Scalar::U32:
    case Scalar::F32:
      return 4;
    case Scalar::F64:
      return 8;
    default:
      return 0;
  }
}

bool isInteger(Scalar s) { return s != Scalar::F32 && s != Scalar::F64; }

double readScalar(const char* p, Scalar s) {
  switch (s) {
    case Scalar::I8: return double(*reinterpret_cast<const int8_t*>(p));
    case Scalar::U8: return double(*reinterpret_cast<const uint8_t*>(p));
    case Scalar::I16: { int16_t v; std::memcpy(&v, p, 2); return v; }
    case Scalar::U16: { uint16_t v; std::memcpy(&v, p, 2); return v; }
    case Scalar::I32: { int32_t v; std::memcpy(&v, p, 4); return v; }
    case Scalar::U32: { uint32_t v; std::memcpy(&v, p, 4); return v; }
    case Scalar::F32: { float v; std::memcpy(&v, p, 4); return v; }
    case Scalar::F64: { double v; std::memcpy(&v, p, 8); return v; }
    default: return 0;
  }
}

struct Property {
  std::string name;
  Scalar type = Scalar::None;       // scalar type, or list item type
  Scalar countType = Scalar::None;  // != None: a list
};

struct Element {
  std::string name;
  uint64_t count = 0;
  std::vector<Property> props;
  bool fixedSize() const {
    for (const Property& p : props)
      if (p.countType != Scalar::None) return false;
    return true;
  }
  size_t rowSize() const {
    size_t s = 0;
    for (const Property& p : props) s += scalarSize(p.type);
    return s;
  }
};

}  // namespace

Mesh parsePly(const std::string& bytes, const std::string& file) {
  auto fail = [&](const std::string& what) -> void { throw FormatError(file + ": " + what); };
  // ---- header
  const size_t headerEnd = bytes.find("end_header");
  if (bytes.compare(0, 3, "ply") != 0) fail("not a PLY file (no 'ply' magic)");
  if (headerEnd == std::string::npos) fail("no end_header in the PLY header");
  size_t dataStart = bytes.find('\n', headerEnd);
  if (dataStart == std::string::npos) fail("header ends without a newline after end_header");
  ++dataStart;
  std::istringstream header(bytes.substr(0, headerEnd));
  std::string line;
  std::vector<Element> elements;
  int lineNo = 0;
  bool formatSeen = false;
  while (std::getline(header, line)) {
    ++lineNo;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    std::istringstream ls(line);
    std::string kw;
    ls >> kw;
    const std::string at = "header line " + std::to_string(lineNo);
    if (kw.empty() || kw == "ply" || kw == "comment" || kw == "obj_info") continue;
    if (kw == "format") {
      std::string fmt, ver;
      ls >> fmt >> ver;
      if (fmt != "binary_little_endian")
        fail(at + ": PLY format '" + fmt + "' is not supported yet (binary_little_endian only)");
      if (ver != "1.0") fail(at + ": PLY version '" + ver + "' (expected 1.0)");
      formatSeen = true;
    } else if (kw == "element") {
      Element e;
      long long count = -1;
      ls >> e.name >> count;
      if (e.name.empty() || count < 0 || ls.fail()) fail(at + ": malformed element line");
      e.count = uint64_t(count);
      elements.push_back(e);
    } else if (kw == "property") {
      if (elements.empty()) fail(at + ": property before any element");
      Property p;
      std::string t;
      ls >> t;
      if (t == "list") {
        std::string ct, it;
        ls >> ct >> it >> p.name;
        p.countType = scalarFromName(ct);
        p.type = scalarFromName(it);
        if (p.countType == Scalar::None || p.type == Scalar::None || !isInteger(p.countType))
          fail(at + ": bad list property types '" + ct + " " + it + "'");
      } else {
        p.type = scalarFromName(t);
        ls >> p.name;
        if (p.type == Scalar::None) fail(at + ": unknown property type '" + t + "'");
      }
      if (p.name.empty()) fail(at + ": property without a name");
      elements.back().props.push_back(p);
    } else {
      fail(at + ": unknown header keyword '" + kw + "'");
    }
  }
  if (!formatSeen) fail("the PLY header has no format line");

  // ---- body
  Mesh mesh;
  size_t pos = dataStart;
  const size_t size = bytes.size();
  const char* d = bytes.data();
  bool haveVertices = false;
  for (const Element& e : elements) {
    const std::string where = "element '" + e.name + "'";
    if (e.fixedSize()) {
      const size_t row = e.rowSize();
      if (row && e.count > (size - pos) / row)
        fail(where + ": " + std::to_string(e.count) + " records of " + std::to_string(row) +
             " bytes overrun the file at byte " + std::to_string(pos));
    } else if (e.count > size - pos) {
      fail(where + ": count " + std::to_string(e.count) + " exceeds the bytes left at byte " + std::to_string(pos));
    }
    if (e.name == "vertex") {
      haveVertices = true;
      int ix = -1, iy = -1, iz = -1, iu = -1, iv = -1;
      for (size_t k = 0; k < e.props.size(); ++k) {
        const std::string& n = e.props[k].name;
        if (e.props[k].countType != Scalar::None) continue;
        if (n == "x") ix = int(k);
        if (n == "y") iy = int(k);
        if (n == "z") iz = int(k);
        if (n == "u" || n == "s" || n == "texture_u") iu = int(k);
        if (n == "v" || n == "t" || n == "texture_v") iv = int(k);
      }
      if (ix < 0 || iy < 0 || iz < 0) fail(where + ": needs scalar properties x, y and z");
      if (!e.fixedSize()) fail(where + ": list properties on vertices are not supported");
      std::vector<size_t> offs(e.props.size());
      size_t o = 0;
      for (size_t k = 0; k < e.props.size(); ++k) {
        offs[k] = o;
        o += scalarSize(e.props[k].type);
      }
      mesh.vertices.resize(Index(e.count), 3);
      const bool uv = iu >= 0 && iv >= 0;
      if (uv) mesh.uv.resize(Index(e.count), 2);
      for (uint64_t i = 0; i < e.count; ++i, pos += o) {
        const int idx[3] = {ix, iy, iz};
        for (int c = 0; c < 3; ++c) {
          const double v = readScalar(d + pos + offs[size_t(idx[c])], e.props[size_t(idx[c])].type);
          if (!std::isfinite(v))
            fail("vertex " + std::to_string(i) + " has a non-finite coordinate (byte " + std::to_string(pos) + ")");
          mesh.vertices(Index(i), c) = float(v);
        }
        if (uv) {
          mesh.uv(Index(i), 0) = float(readScalar(d + pos + offs[size_t(iu)], e.props[size_t(iu)].type));
          mesh.uv(Index(i), 1) = float(readScalar(d + pos + offs[size_t(iv)], e.props[size_t(iv)].type));
        }
      }
      continue;
    }
    const bool isFace = e.name == "face";
    std::vector<int32_t> tris;
    int listIndex = -1;
    if (isFace) {
      for (size_t k = 0; k < e.props.size(); ++k)
        if (e.props[k].countType != Scalar::None &&
            (e.props[k].name == "vertex_indices" || e.props[k].name == "vertex_index"))
          listIndex = int(k);
      if (listIndex < 0) fail(where + ": needs a list property vertex_indices or vertex_index");
      if (!isInteger(e.props[size_t(listIndex)].type)) fail(where + ": vertex indices must be integers");
      if (!haveVertices) fail(where + ": faces come before the vertices");
      tris.reserve(size_t(std::min<uint64_t>(e.count, 1u << 26)) * 3);
    }
    const int64_t V = mesh.vertices.rows();
    for (uint64_t i = 0; i < e.count; ++i) {
      for (size_t k = 0; k < e.props.size(); ++k) {
        const Property& p = e.props[k];
        if (p.countType == Scalar::None) {
          if (pos + scalarSize(p.type) > size) fail(where + ": truncated at byte " + std::to_string(pos));
          pos += scalarSize(p.type);
          continue;
        }
        if (pos + scalarSize(p.countType) > size) fail(where + ": truncated at byte " + std::to_string(pos));
        const double cnt = readScalar(d + pos, p.countType);
        pos += scalarSize(p.countType);
        if (cnt < 0) fail(where + ": negative list length at byte " + std::to_string(pos));
        const uint64_t n = uint64_t(cnt);
        const size_t is = scalarSize(p.type);
        if (n > (size - pos) / is)
          fail(where + ": record " + std::to_string(i) + " list of " + std::to_string(n) +
               " overruns the file at byte " + std::to_string(pos));
        if (isFace && int(k) == listIndex) {
          if (n < 3) fail("face " + std::to_string(i) + " has " + std::to_string(n) + " vertices (byte " + std::to_string(pos) + ")");
          std::vector<int32_t> poly(n);
          for (uint64_t j = 0; j < n; ++j) {
            const double v = readScalar(d + pos + j * is, p.type);
            if (v < 0 || v >= double(V))
              fail("face " + std::to_string(i) + " references vertex " + std::to_string((long long)v) +
                   " outside [0, " + std::to_string(V) + ") (byte " + std::to_string(pos + j * is) + ")");
            poly[j] = int32_t(v);
          }
          for (uint64_t j = 1; j + 1 < n; ++j) tris.insert(tris.end(), {poly[0], poly[j], poly[j + 1]});
        }
        pos += n * is;
      }
    }
    if (isFace) mesh.faces = Eigen::Map<const Faces>(tris.data(), Index(tris.size() / 3), 3);
  }
  if (!haveVertices) fail("no vertex element");
  if (pos != size && size - pos > 1)  // tolerate one trailing newline
    fail(std::to_string(size - pos) + " unexpected trailing bytes after the last element (byte " +
         std::to_string(pos) + ")");
  return mesh;
}

Mesh readPly(const std::string& path) { return parsePly(readWholeFile(path), path); }

void writePly(const std::string& path, const Mesh& m) {
  const bool uv = m.uv.rows() == m.vertices.rows() && m.uv.cols() == 2 && m.uv.rows() > 0;
  std::ostringstream h;
  h << "ply\nformat binary_little_endian 1.0\ncomment written by shape-transformer\n"
    << "element vertex " << m.vertices.rows() << "\nproperty float x\nproperty float y\nproperty float z\n";
  if (uv) h << "property float u\nproperty float v\n";
  if (m.faces.rows()) h << "element face " << m.faces.rows() << "\nproperty list uchar int vertex_indices\n";
  h << "end_header\n";
  std::string body = h.str();
  const size_t vrow = uv ? 20 : 12;
  std::vector<char> buf(size_t(m.vertices.rows()) * vrow + size_t(m.faces.rows()) * 13);
  char* p = buf.data();
  for (Index i = 0; i < m.vertices.rows(); ++i) {
    std::memcpy(p, m.vertices.row(i).data(), 12);
    p += 12;
    if (uv) {
      std::memcpy(p, m.uv.row(i).data(), 8);
      p += 8;
    }
  }
  for (Index i = 0; i < m.faces.rows(); ++i) {
    *p++ = 3;
    std::memcpy(p, m.faces.row(i).data(), 12);
    p += 12;
  }
  AtomicFile f(path);
  f.write(body);
  f.write(buf.data(), buf.size());
  f.commit();
}

}  // namespace st::io
