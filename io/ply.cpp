#include "io/ply.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstring>
#include <sstream>
#include <vector>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

namespace {

enum class Scalar { I8, U8, I16, U16, I32, U32, F32, F64, None };
enum class Format { Ascii, BinaryLE, BinaryBE };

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

struct Property {
  std::string name;
  Scalar type = Scalar::None;       // scalar type, or list item type
  Scalar countType = Scalar::None;  // != None: a list
  bool isList() const { return countType != Scalar::None; }
};

struct Element {
  std::string name;
  uint64_t count = 0;
  std::vector<Property> props;
  /// The fewest bytes (binary) one record can take.
  size_t minRecordBytes() const {
    size_t s = 0;
    for (const Property& p : props) s += scalarSize(p.isList() ? p.countType : p.type);
    return s;
  }
};

/// One binary value at p (no bounds check: the caller checked).
inline double readBinary(const char* p, Scalar t, bool bigEndian) {
  unsigned char b[8];
  const size_t n = scalarSize(t);
  std::memcpy(b, p, n);
  if (bigEndian)
    for (size_t i = 0; i < n / 2; ++i) std::swap(b[i], b[n - 1 - i]);
  switch (t) {
    case Scalar::I8:
      return double(int8_t(b[0]));
    case Scalar::U8:
      return double(b[0]);
    case Scalar::I16: {
      int16_t v;
      std::memcpy(&v, b, 2);
      return v;
    }
    case Scalar::U16: {
      uint16_t v;
      std::memcpy(&v, b, 2);
      return v;
    }
    case Scalar::I32: {
      int32_t v;
      std::memcpy(&v, b, 4);
      return v;
    }
    case Scalar::U32: {
      uint32_t v;
      std::memcpy(&v, b, 4);
      return v;
    }
    case Scalar::F32: {
      float v;
      std::memcpy(&v, b, 4);
      return v;
    }
    case Scalar::F64: {
      double v;
      std::memcpy(&v, b, 8);
      return v;
    }
    default:
      return 0;
  }
}

std::string printable(const char* b, const char* e);

/// No NaN or Inf among n floats (exponent bits not all set); a loop the compiler vectorises.
bool allFinite(const float* x, size_t n) {
  // Exponent bits all set: Inf or NaN. Blocks of 16 so that the compiler vectorises.
  constexpr uint32_t kExp = 0x7f800000u;
  uint32_t bad = 0;
  size_t i = 0;
  for (; i + 16 <= n; i += 16) {
    uint32_t b[16];
    std::memcpy(b, x + i, sizeof b);
    for (int j = 0; j < 16; ++j) bad |= uint32_t((b[j] & kExp) == kExp);
  }
  for (; i < n; ++i) {
    uint32_t b;
    std::memcpy(&b, x + i, 4);
    bad |= uint32_t((b & kExp) == kExp);
  }
  return bad == 0;
}

/// The largest of n 32-bit values taken as unsigned (negative indices are huge).
uint32_t maxUnsigned(const int32_t* x, size_t n) {
  uint32_t m[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  size_t i = 0;
  for (; i + 8 <= n; i += 8) {
    uint32_t b[8];
    std::memcpy(b, x + i, sizeof b);
    for (int j = 0; j < 8; ++j) m[j] = std::max(m[j], b[j]);
  }
  uint32_t r = 0;
  for (int j = 0; j < 8; ++j) r = std::max(r, m[j]);
  for (; i < n; ++i) r = std::max(r, uint32_t(x[i]));
  return r;
}

/// Reads the body value by value, in either encoding, never past the end.
class Body {
 public:
  Body(std::string_view bytes, size_t start, Format f, const std::string& file)
      : d_(bytes.data()), size_(bytes.size()), pos_(start), format_(f), file_(file) {}

  double next(Scalar t) {
    if (format_ == Format::Ascii) return nextAscii(t);
    const size_t n = scalarSize(t);
    if (n > size_ - pos_) fail("truncated: a value is missing at byte " + std::to_string(pos_));
    const double v = readBinary(d_ + pos_, t, format_ == Format::BinaryBE);
    pos_ += n;
    return v;
  }

  size_t bytesLeft() const { return size_ - pos_; }
  const char* cursor() const { return d_ + pos_; }
  void skip(size_t n) { pos_ += n; }
  /// Where the reader stands, for messages: a byte offset or an ascii line.
  std::string where() const {
    if (format_ != Format::Ascii) return "byte " + std::to_string(pos_);
    return "line " + std::to_string(line_);
  }
  /// After the last element: only whitespace may follow (ascii), at most a newline (binary).
  void finish() {
    if (format_ == Format::Ascii) {
      skipSpace();
      if (pos_ != size_) fail("unexpected data after the last element (" + where() + ")");
    } else if (size_ - pos_ > 1 || (size_ - pos_ == 1 && d_[pos_] != '\n')) {
      fail(std::to_string(size_ - pos_) + " unexpected trailing bytes after the last element (" + where() + ")");
    }
  }
  void setLine(long l) { line_ = l; }
  [[noreturn]] void fail(const std::string& what) const { throw FormatError(file_ + ": " + what); }

 private:
  void skipSpace() {
    while (pos_ < size_ && (d_[pos_] == ' ' || d_[pos_] == '\t' || d_[pos_] == '\r' || d_[pos_] == '\n')) {
      if (d_[pos_] == '\n') ++line_;
      ++pos_;
    }
  }
  double nextAscii(Scalar t) {
    skipSpace();
    if (pos_ >= size_) fail("truncated: a value is missing at the end of the file (" + where() + ")");
    const char* b = d_ + pos_;
    const char* e = b;
    while (e < d_ + size_ && !std::isspace(static_cast<unsigned char>(*e))) ++e;
    double v = 0;
    if (isInteger(t)) {
      long long x = 0;
      auto r = std::from_chars(b, e, x);
      if (r.ec != std::errc() || r.ptr != e) fail("not an integer: '" + printable(b, e) + "' (" + where() + ")");
      v = double(x);
    } else {
      auto r = std::from_chars(b, e, v);
      if (r.ec == std::errc::result_out_of_range)
        v = HUGE_VAL;  // reported as non-finite by the caller
      else if (r.ec != std::errc() || r.ptr != e)
        fail("not a number: '" + printable(b, e) + "' (" + where() + ")");
    }
    pos_ = size_t(e - d_);
    return v;
  }

  const char* d_;
  size_t size_, pos_;
  Format format_;
  const std::string& file_;
  long line_ = 0;
};

/// A token for an error message: at most 24 characters, non-printables as '?'.
std::string printable(const char* b, const char* e) {
  std::string s;
  for (const char* c = b; c < e && s.size() < 24; ++c)
    s.push_back(std::isprint(static_cast<unsigned char>(*c)) ? *c : '?');
  if (e - b > 24) s += "...";
  return s;
}

bool inRange(double v, Scalar t) {
  switch (t) {
    case Scalar::I8:
      return v >= -128 && v <= 127;
    case Scalar::U8:
      return v >= 0 && v <= 255;
    case Scalar::I16:
      return v >= -32768 && v <= 32767;
    case Scalar::U16:
      return v >= 0 && v <= 65535;
    case Scalar::I32:
      return v >= -2147483648.0 && v <= 2147483647.0;
    case Scalar::U32:
      return v >= 0 && v <= 4294967295.0;
    default:
      return true;
  }
}

struct Header {
  std::vector<Element> elements;
  Format format = Format::BinaryLE;
  size_t dataStart = 0;  ///< the byte after end_header's newline
  int lines = 0;         ///< header lines before end_header
};

/// The header at the start of bytes (which may hold just a prefix of the file).
Header parseHeader(std::string_view bytes, const std::string& file) {
  auto fail = [&](const std::string& what) { throw FormatError(file + ": " + what); };
  if (bytes.compare(0, 3, "ply") != 0) fail("not a PLY file (no 'ply' magic)");
  const size_t headerEnd = bytes.find("end_header");
  if (headerEnd == std::string::npos) fail("no end_header in the PLY header");
  size_t dataStart = bytes.find('\n', headerEnd);
  if (dataStart == std::string::npos) fail("header ends without a newline after end_header");
  ++dataStart;
  std::istringstream header{std::string(bytes.substr(0, headerEnd))};
  std::string line;
  std::vector<Element> elements;
  int lineNo = 0;
  bool formatSeen = false;
  Format format = Format::BinaryLE;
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
      if (fmt == "ascii")
        format = Format::Ascii;
      else if (fmt == "binary_little_endian")
        format = Format::BinaryLE;
      else if (fmt == "binary_big_endian")
        format = Format::BinaryBE;
      else
        fail(at + ": unknown PLY format '" + fmt + "'");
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
  return Header{std::move(elements), format, dataStart, lineNo};
}

}  // namespace

Mesh parsePly(std::string_view bytes, const std::string& file) {
  auto fail = [&](const std::string& what) { throw FormatError(file + ": " + what); };
  const Header header = parseHeader(bytes, file);
  const std::vector<Element>& elements = header.elements;
  const Format format = header.format;
  Body body(bytes, header.dataStart, format, file);
  body.setLine(header.lines + 2);  // the first line after end_header
  Mesh mesh;
  std::vector<int32_t> tris, cornerUv;
  std::vector<float> texcoords;
  bool haveVertices = false;
  for (const Element& e : elements) {
    const std::string where = "element '" + e.name + "'";
    // No count is trusted: a record takes at least minRecordBytes (binary) or 2 chars per value (ascii).
    const size_t minBytes = format == Format::Ascii ? 2 * std::max<size_t>(e.props.size(), 1) : e.minRecordBytes();
    if (minBytes && e.count > body.bytesLeft() / minBytes)
      fail(where + ": " + std::to_string(e.count) + " records cannot fit in the " + std::to_string(body.bytesLeft()) +
           " bytes left (" + body.where() + ")");
    const bool isVertex = e.name == "vertex", isFace = e.name == "face", isStrips = e.name == "tristrips";
    int ix = -1, iy = -1, iz = -1, iu = -1, iv = -1, iIdx = -1, iTex = -1;
    for (size_t k = 0; k < e.props.size(); ++k) {
      const Property& p = e.props[k];
      const std::string& n = p.name;
      if (!p.isList()) {
        if (n == "x") ix = int(k);
        if (n == "y") iy = int(k);
        if (n == "z") iz = int(k);
        if (n == "u" || n == "s" || n == "texture_u") iu = int(k);
        if (n == "v" || n == "t" || n == "texture_v") iv = int(k);
      } else {
        if (n == "vertex_indices" || n == "vertex_index") iIdx = int(k);
        if (n == "texcoord") iTex = int(k);
      }
    }
    if (isVertex) {
      if (haveVertices) fail("more than one vertex element");
      if (ix < 0 || iy < 0 || iz < 0) fail(where + ": needs scalar properties x, y and z");
      haveVertices = true;
      mesh.vertices.resize(Index(e.count), 3);
      if (iu >= 0 && iv >= 0) mesh.uv.resize(Index(e.count), 2);
    }
    if ((isFace || isStrips) && iIdx < 0) fail(where + ": needs a list property vertex_indices or vertex_index");
    if ((isFace || isStrips) && !isInteger(e.props[size_t(iIdx)].type))
      fail(where + ": vertex indices must be integers");
    if ((isFace || isStrips) && !haveVertices) fail(where + ": comes before the vertex element");
    // A record without properties holds no bytes: there is nothing to read, however large the count.
    if (e.props.empty()) continue;
    const int64_t V = mesh.vertices.rows();
    const bool binary = format != Format::Ascii, bigEndian = format == Format::BinaryBE;
    // Fast path: binary vertices (fixed-size records, count already checked against the bytes left).
    if (binary && isVertex && e.props.size() && [&] {
          for (const Property& q : e.props)
            if (q.isList()) return false;
          return true;
        }()) {
      std::vector<size_t> off(e.props.size());
      size_t rec = 0;
      for (size_t k = 0; k < e.props.size(); ++k) {
        off[k] = rec;
        rec += scalarSize(e.props[k].type);
      }
      const char* base = body.cursor();
      const Scalar tx = e.props[size_t(ix)].type;
      const bool packedFloat = !bigEndian && tx == Scalar::F32 && e.props[size_t(iy)].type == Scalar::F32 &&
                               e.props[size_t(iz)].type == Scalar::F32 && off[size_t(iy)] == off[size_t(ix)] + 4 &&
                               off[size_t(iz)] == off[size_t(ix)] + 8;
      float* out = mesh.vertices.data();
      if (e.count == 0) {
        // nothing to copy (an empty matrix has no storage)
      } else if (packedFloat && rec == 12) {
        std::memcpy(out, base, size_t(e.count) * 12);
      } else {
        for (uint64_t i = 0; i < e.count; ++i) {
          const char* r = base + i * rec;
          if (packedFloat) {
            std::memcpy(out + 3 * i, r + off[size_t(ix)], 12);
          } else {
            out[3 * i] = float(readBinary(r + off[size_t(ix)], tx, bigEndian));
            out[3 * i + 1] = float(readBinary(r + off[size_t(iy)], e.props[size_t(iy)].type, bigEndian));
            out[3 * i + 2] = float(readBinary(r + off[size_t(iz)], e.props[size_t(iz)].type, bigEndian));
          }
        }
      }
      if (mesh.uv.size())
        for (uint64_t i = 0; i < e.count; ++i) {
          const char* r = base + i * rec;
          mesh.uv(Index(i), 0) = float(readBinary(r + off[size_t(iu)], e.props[size_t(iu)].type, bigEndian));
          mesh.uv(Index(i), 1) = float(readBinary(r + off[size_t(iv)], e.props[size_t(iv)].type, bigEndian));
        }
      if (!allFinite(mesh.vertices.data(), size_t(mesh.vertices.size())) ||
          (mesh.uv.size() && !allFinite(mesh.uv.data(), size_t(mesh.uv.size()))))
        for (Index i = 0; i < mesh.vertices.rows(); ++i)
          if (!mesh.vertices.row(i).allFinite() || (mesh.uv.size() && !mesh.uv.row(i).allFinite()))
            fail("vertex " + std::to_string(i) + " has a non-finite coordinate (byte " +
                 std::to_string(size_t(base - bytes.data()) + size_t(i) * rec) + ")");
      body.skip(size_t(e.count) * rec);
      continue;
    }
    // Fast path: binary faces holding only their index list.
    if (binary && isFace && e.props.size() == 1) {
      const Property& q = e.props[0];
      const size_t cs = scalarSize(q.countType), is = scalarSize(q.type);
      const bool int32le = !bigEndian && (q.type == Scalar::I32 || q.type == Scalar::U32);
      const char* p = body.cursor();
      const char* end = p + body.bytesLeft();
      // Written straight into the face matrix (one row per triangle); polygons grow it.
      Faces out(Index(e.count), 3);
      Index f = 0;
      // Bulk path: every record "3 i j k" with a uchar count and 32-bit indices (13 bytes).
      const size_t rec = 13, count = size_t(e.count);
      if (int32le && q.countType == Scalar::U8 && count && count <= size_t(end - p) / rec) {
        // One pass: counts, copy and range together (the data is touched once).
        int32_t* dst = out.data();
        uint32_t notThree = 0, biggest = 0;  // as unsigned, negative indices are huge too
        for (size_t i = 0; i < count; ++i) {
          const char* r = p + i * rec;
          uint32_t t[3];
          std::memcpy(t, r + 1, 12);
          notThree |= uint32_t(uint8_t(r[0]) ^ 3u);
          biggest = std::max(biggest, std::max(t[0], std::max(t[1], t[2])));
          std::memcpy(dst + 3 * i, t, 12);
        }
        if (notThree == 0) {
          if (biggest < uint64_t(V)) {
            if (tris.empty() && mesh.faces.rows() == 0)
              mesh.faces = std::move(out);
            else
              tris.insert(tris.end(), out.data(), out.data() + out.size());
            body.skip(count * rec);
            continue;
          }
          // else: the general loop below names the face and the index
        }
      }
      int32_t poly[3];
      for (uint64_t i = 0; i < e.count; ++i) {
        if (size_t(end - p) < cs) fail(where + ": truncated at byte " + std::to_string(p - bytes.data()));
        const double cnt = q.countType == Scalar::U8 ? double(uint8_t(*p)) : readBinary(p, q.countType, bigEndian);
        p += cs;
        if (cnt < 3)
          fail("face " + std::to_string(i) + " has " + std::to_string((long long)cnt) + " vertices (byte " +
               std::to_string(p - bytes.data()) + ")");
        const uint64_t n = uint64_t(cnt);
        if (n > size_t(end - p) / is)
          fail(where + ": record " + std::to_string(i) + " lists " + std::to_string(n) + " values past the end (byte " +
               std::to_string(p - bytes.data()) + ")");
        if (f + Index(n) - 2 > out.rows()) out.conservativeResize(std::max(2 * out.rows(), f + Index(n)), 3);
        if (n == 3 && int32le) {  // the common case: one triangle of 32-bit indices
          uint32_t t[3];
          std::memcpy(t, p, 12);
          const uint64_t limit = uint64_t(V);
          const bool ok = q.type == Scalar::U32 ? (t[0] < limit && t[1] < limit && t[2] < limit)
                                                : (int32_t(t[0]) >= 0 && int32_t(t[1]) >= 0 && int32_t(t[2]) >= 0 &&
                                                   t[0] < limit && t[1] < limit && t[2] < limit);
          if (ok) {
            std::memcpy(out.data() + 3 * f++, t, 12);
            p += 12;
            continue;
          }  // else: the general loop below names the bad index
        }
        for (uint64_t j = 0; j < n; ++j) {
          int64_t v;
          if (int32le) {
            int32_t x;
            std::memcpy(&x, p + j * 4, 4);
            v = q.type == Scalar::U32 ? int64_t(uint32_t(x)) : int64_t(x);
          } else {
            v = int64_t(readBinary(p + j * is, q.type, bigEndian));
          }
          if (v < 0 || v >= V)
            fail("face " + std::to_string(i) + " references vertex " + std::to_string(v) + " outside [0, " +
                 std::to_string(V) + ") (byte " + std::to_string(p + j * is - bytes.data()) + ")");
          if (j < 2) {
            poly[j] = int32_t(v);
          } else {
            out.row(f++) << poly[0], poly[1], int32_t(v);
            poly[1] = int32_t(v);
          }
        }
        p += n * is;
      }
      if (f != out.rows()) out.conservativeResize(f, 3);
      if (tris.empty() && mesh.faces.rows() == 0) {
        mesh.faces = std::move(out);
      } else {
        tris.insert(tris.end(), out.data(), out.data() + out.size());
      }
      body.skip(size_t(p - body.cursor()));
      continue;
    }
    std::vector<int32_t> list;
    std::vector<double> tex;
    for (uint64_t i = 0; i < e.count; ++i) {
      bool hasTex = false;
      for (size_t k = 0; k < e.props.size(); ++k) {
        const Property& p = e.props[k];
        if (!p.isList()) {
          const double v = body.next(p.type);
          if (isVertex) {
            const int c = int(k) == ix ? 0 : int(k) == iy ? 1 : int(k) == iz ? 2 : -1;
            if (c >= 0) {
              if (!std::isfinite(v) || std::abs(v) > 3.0e38)
                fail("vertex " + std::to_string(i) + " has a non-finite coordinate (" + body.where() + ")");
              mesh.vertices(Index(i), c) = float(v);
            } else if (mesh.uv.size() && (int(k) == iu || int(k) == iv)) {
              if (!std::isfinite(v))
                fail("vertex " + std::to_string(i) + " has a non-finite UV (" + body.where() + ")");
              mesh.uv(Index(i), int(k) == iu ? 0 : 1) = float(v);
            }
          }
          continue;
        }
        const double cnt = body.next(p.countType);
        if (cnt < 0) fail(where + ": negative list length (" + body.where() + ")");
        const uint64_t n = uint64_t(cnt);
        const size_t minItem = format == Format::Ascii ? 2 : scalarSize(p.type);
        if (n > body.bytesLeft() / minItem)
          fail(where + ": record " + std::to_string(i) + " lists " + std::to_string(n) + " values past the end (" +
               body.where() + ")");
        const bool wanted = (isFace || isStrips) && (int(k) == iIdx || int(k) == iTex);
        if (!wanted) {
          for (uint64_t j = 0; j < n; ++j) body.next(p.type);
          continue;
        }
        if (int(k) == iTex) {
          tex.resize(n);
          for (uint64_t j = 0; j < n; ++j) {
            tex[j] = body.next(p.type);
            if (!std::isfinite(tex[j]))
              fail("face " + std::to_string(i) + " has a non-finite texcoord (" + body.where() + ")");
          }
          hasTex = true;
          continue;
        }
        list.resize(n);
        for (uint64_t j = 0; j < n; ++j) {
          const double v = body.next(p.type);
          if (isStrips && v == -1) {
            list[j] = -1;
            continue;
          }
          if (v < 0 || v >= double(V) || !inRange(v, p.type))
            fail(std::string(isFace ? "face " : "strip ") + std::to_string(i) + " references vertex " +
                 std::to_string((long long)v) + " outside [0, " + std::to_string(V) + ") (" + body.where() + ")");
          list[j] = int32_t(v);
        }
      }
      if (isFace) {
        const size_t n = list.size();
        if (n < 3) fail("face " + std::to_string(i) + " has " + std::to_string(n) + " vertices (" + body.where() + ")");
        if (hasTex && tex.size() != 2 * n)
          fail("face " + std::to_string(i) + " has " + std::to_string(tex.size()) + " texcoord values for " +
               std::to_string(n) + " corners (" + body.where() + ")");
        const int32_t t0 = int32_t(texcoords.size() / 2);
        if (hasTex) texcoords.insert(texcoords.end(), tex.begin(), tex.end());
        for (size_t j = 1; j + 1 < n; ++j) {
          tris.insert(tris.end(), {list[0], list[j], list[j + 1]});
          if (hasTex) cornerUv.insert(cornerUv.end(), {t0, t0 + int32_t(j), t0 + int32_t(j + 1)});
        }
        if (!hasTex && !cornerUv.empty())
          fail("face " + std::to_string(i) + " has no texcoord while earlier faces do (" + body.where() + ")");
      } else if (isStrips) {
        // A strip a b c d ... makes triangles (a b c), (c b d), ... alternating
        // orientation; -1 restarts. Degenerate triangles (repeated index) are dropped.
        size_t start = 0;
        for (size_t j = 0; j <= list.size(); ++j) {
          if (j < list.size() && list[j] != -1) continue;
          for (size_t k = start; k + 2 < j; ++k) {
            const int32_t a = list[k], b = list[k + 1], c = list[k + 2];
            if (a == b || b == c || a == c) continue;
            if ((k - start) % 2 == 0)
              tris.insert(tris.end(), {a, b, c});
            else
              tris.insert(tris.end(), {b, a, c});
          }
          start = j + 1;
        }
      }
    }
  }
  if (!haveVertices) fail("no vertex element");
  body.finish();
  if (!tris.empty()) {
    std::vector<int32_t> all(mesh.faces.data(), mesh.faces.data() + mesh.faces.size());
    all.insert(all.end(), tris.begin(), tris.end());
    mesh.faces = Eigen::Map<const Faces>(all.data(), Index(all.size() / 3), 3);
  }
  if (!cornerUv.empty() && cornerUv.size() != size_t(mesh.faces.size()))
    fail("texcoords are given for only some faces");  // e.g. faces with texcoords plus tristrips without
  if (!cornerUv.empty()) {
    mesh.texcoords = Eigen::Map<const Mat<float>>(texcoords.data(), Index(texcoords.size() / 2), 2);
    mesh.faceTexcoords = Eigen::Map<const Faces>(cornerUv.data(), Index(cornerUv.size() / 3), 3);
  }
  return mesh;
}

namespace {

/// pread() exactly n bytes from offset; false on a short read.
bool preadExactly(int fd, void* dst, size_t n, size_t offset) {
  char* p = static_cast<char*>(dst);
  while (n) {
    const ssize_t r = ::pread(fd, p, n, off_t(offset));
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0) return false;
    p += r;
    n -= size_t(r);
    offset += size_t(r);
  }
  return true;
}

/// The layout almost every scanner and DCC tool writes: binary little endian,
/// vertices of exactly float x y z, triangles as uchar 3 + three 32-bit indices,
/// nothing else. Read with read() straight into the vertex matrix and through a
/// cache-sized buffer into the face matrix: no mapping, no second copy of the
/// file. Returns false (nothing thrown) when the file is anything else, or
/// anything is wrong with it, so that parsePly() reads it and names the problem.
bool readCommonLayout(int fd, size_t fileSize, std::string_view prefix, const std::string& path, Mesh& mesh) {
  Header h;
  try {
    h = parseHeader(prefix, path);
  } catch (const FormatError&) {
    return false;  // also: a header longer than the prefix
  }
  if (h.format != Format::BinaryLE || h.elements.size() != 2) return false;
  const Element& ve = h.elements[0];
  const Element& fe = h.elements[1];
  if (ve.name != "vertex" || ve.props.size() != 3 || fe.name != "face" || fe.props.size() != 1) return false;
  for (int k = 0; k < 3; ++k)
    if (ve.props[size_t(k)].isList() || ve.props[size_t(k)].type != Scalar::F32 ||
        ve.props[size_t(k)].name != std::string(1, char('x' + k)))
      return false;
  const Property& q = fe.props[0];
  if (!q.isList() || q.countType != Scalar::U8 || (q.type != Scalar::I32 && q.type != Scalar::U32) ||
      (q.name != "vertex_indices" && q.name != "vertex_index"))
    return false;
  const uint64_t V = ve.count, F = fe.count;
  if (V == 0 || V > (uint64_t(1) << 31) || F > (uint64_t(1) << 40)) return false;
  const uint64_t body = V * 12 + F * 13;
  if (fileSize != h.dataStart + body && fileSize != h.dataStart + body + 1) return false;
  const size_t vertexBytes = size_t(V) * 12;
  if (fileSize == h.dataStart + body + 1) {
    char last = 0;
    if (::pread(fd, &last, 1, off_t(h.dataStart + body)) != 1 || last != '\n') return false;
  }
  mesh.vertices.resize(Index(V), 3);
  mesh.faces.resize(Index(F), 3);
  // Blocks of 8192 records (96 or 104 KiB) read with pread() in parallel, each
  // checked and unpacked while it sits in cache: vertices straight into the
  // matrix, faces through a per-task buffer (13-byte records to 12-byte rows).
  constexpr size_t kBlock = 8192;
  const size_t vertexBlocks = (size_t(V) + kBlock - 1) / kBlock, faceBlocks = (size_t(F) + kBlock - 1) / kBlock;
  std::atomic<bool> bad{false};
  tbb::parallel_for(tbb::blocked_range<size_t>(0, vertexBlocks + faceBlocks, 4), [&](const tbb::blocked_range<size_t>& r) {
    std::vector<char> buf;
    for (size_t blk = r.begin(); blk != r.end() && !bad.load(std::memory_order_relaxed); ++blk) {
      if (blk < vertexBlocks) {
        const size_t first = blk * kBlock, n = std::min(kBlock, size_t(V) - first);
        float* out = mesh.vertices.data() + 3 * first;
        if (!preadExactly(fd, out, n * 12, h.dataStart + first * 12) || !allFinite(out, 3 * n)) bad = true;
        continue;
      }
      const size_t first = (blk - vertexBlocks) * kBlock, n = std::min(kBlock, size_t(F) - first);
      buf.resize(n * 13);
      if (!preadExactly(fd, buf.data(), n * 13, h.dataStart + vertexBytes + first * 13)) {
        bad = true;
        continue;
      }
      int32_t* out = mesh.faces.data() + 3 * first;
      const char* in = buf.data();
      uint32_t counts = 0;
      for (size_t i = 0; i < n; ++i) {
        counts |= uint32_t(uint8_t(in[13 * i]) ^ 3u);
        std::memcpy(out + 3 * i, in + 13 * i + 1, 12);
      }
      if (counts != 0 || maxUnsigned(out, 3 * n) >= V) bad = true;
    }
  });
  if (bad) {
    mesh = Mesh();
    return false;
  }
  return true;
}

}  // namespace

Mesh readPly(const std::string& path) {
  {
    const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd >= 0) {
      struct stat st;
      char prefix[4096];
      ssize_t got = 0;
      if (::fstat(fd, &st) == 0 && S_ISREG(st.st_mode)) got = ::pread(fd, prefix, sizeof prefix, 0);
      Mesh mesh;
      const bool ok =
          got > 0 && readCommonLayout(fd, size_t(st.st_size), std::string_view(prefix, size_t(got)), path, mesh);
      ::close(fd);
      if (ok) return mesh;
    }
  }
  // Everything else, and every error message: the general parser over the mapped file.
  const MappedFile f(path);
  return parsePly(f.bytes(), path);
}

void writePly(const std::string& path, const Mesh& m, const std::vector<uint8_t>* colors) {
  const bool uv = m.uv.rows() == m.vertices.rows() && m.uv.cols() == 2 && m.uv.rows() > 0;
  if (colors && colors->size() != size_t(m.vertices.rows()) * 3)
    throw ShapeError(path + ": " + std::to_string(colors->size()) + " colour bytes for " +
                     std::to_string(m.vertices.rows()) + " vertices");
  const bool cornerUv = m.faceTexcoords.rows() == m.faces.rows() && m.faces.rows() > 0 && m.texcoords.rows() > 0;
  std::ostringstream h;
  h << "ply\nformat binary_little_endian 1.0\ncomment written by shape-transformer\n"
    << "element vertex " << m.vertices.rows() << "\nproperty float x\nproperty float y\nproperty float z\n";
  if (uv) h << "property float u\nproperty float v\n";
  if (colors) h << "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  if (m.faces.rows()) {
    h << "element face " << m.faces.rows() << "\nproperty list uchar int vertex_indices\n";
    if (cornerUv) h << "property list uchar float texcoord\n";
  }
  h << "end_header\n";
  const std::string head = h.str();
  const size_t vrow = (uv ? 20 : 12) + (colors ? 3 : 0), frow = cornerUv ? 13 + 25 : 13;
  std::vector<char> buf(size_t(m.vertices.rows()) * vrow + size_t(m.faces.rows()) * frow);
  char* p = buf.data();
  for (Index i = 0; i < m.vertices.rows(); ++i) {
    std::memcpy(p, m.vertices.row(i).data(), 12);
    p += 12;
    if (uv) {
      std::memcpy(p, m.uv.row(i).data(), 8);
      p += 8;
    }
    if (colors) {
      std::memcpy(p, &(*colors)[size_t(i) * 3], 3);
      p += 3;
    }
  }
  for (Index i = 0; i < m.faces.rows(); ++i) {
    *p++ = 3;
    std::memcpy(p, m.faces.row(i).data(), 12);
    p += 12;
    if (cornerUv) {
      *p++ = 6;
      for (int c = 0; c < 3; ++c) {
        const int32_t t = m.faceTexcoords(i, c);
        if (t < 0 || t >= m.texcoords.rows()) throw ValueError(path + ": face texcoord index out of range");
        std::memcpy(p, m.texcoords.row(t).data(), 8);
        p += 8;
      }
    }
  }
  AtomicFile f(path);
  f.write(head);
  f.write(buf.data(), buf.size());
  f.commit();
}

}  // namespace st::io
