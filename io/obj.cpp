#include "io/obj.h"

#include <charconv>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "io/atomic_file.h"
#include "model/errors.h"

namespace st::io {

namespace {

struct Cursor {
  const char* p;
  const char* end;
  bool atEnd() const { return p >= end; }
  void skipSpace() {
    while (p < end && (*p == ' ' || *p == '\t' || *p == '\r')) ++p;
  }
  std::string_view token() {
    skipSpace();
    const char* b = p;
    while (p < end && *p != ' ' && *p != '\t' && *p != '\r') ++p;
    return {b, size_t(p - b)};
  }
};

std::string shown(std::string_view s) {
  std::string out;
  for (char c : s.substr(0, 24)) out.push_back(std::isprint(static_cast<unsigned char>(c)) ? c : '?');
  return s.size() > 24 ? out + "..." : out;
}

}  // namespace

Mesh parseObj(std::string_view text, const std::string& file) {
  std::vector<float> v, vt;
  size_t vnCount = 0;
  std::vector<int32_t> tris, triTex;
  bool anyTex = false, anyNoTex = false;
  long lineNo = 0;
  std::string joined;  // a statement continued over several lines
  size_t at = 0;
  std::vector<int64_t> pv, pt;
  auto physical = [&]() {
    size_t nl = text.find('\n', at);
    if (nl == std::string_view::npos) nl = text.size();
    std::string_view l = text.substr(at, nl - at);
    at = nl + 1;
    ++lineNo;
    while (!l.empty() && (l.back() == '\r' || l.back() == ' ' || l.back() == '\t')) l.remove_suffix(1);
    return l;
  };
  auto continues = [](std::string_view l) { return !l.empty() && l.back() == '\\'; };
  while (at < text.size()) {
    std::string_view line = physical();
    const long firstLine = lineNo;
    if (continues(line)) {  // '\' at the end joins the next line
      joined.assign(line.substr(0, line.size() - 1));
      while (continues(line) && at < text.size()) {
        line = physical();
        joined += ' ';
        joined.append(continues(line) ? line.substr(0, line.size() - 1) : line);
      }
      line = joined;
    }
    const auto hash = line.find('#');
    if (hash != std::string_view::npos) line = line.substr(0, hash);
    Cursor c{line.data(), line.data() + line.size()};
    const std::string_view kw = c.token();
    if (kw.empty()) continue;
    const std::string where = file + ":" + std::to_string(firstLine) + ": ";
    auto number = [&](std::string_view tok, const char* what) {
      double x = 0;
      auto r = std::from_chars(tok.data(), tok.data() + tok.size(), x);
      if (r.ec == std::errc::result_out_of_range || (r.ec == std::errc() && !std::isfinite(x)))
        throw FormatError(where + what + " is not finite");
      if (r.ec != std::errc() || r.ptr != tok.data() + tok.size())
        throw FormatError(where + "not a number: '" + shown(tok) + "'");
      if (std::abs(x) > 3.0e38) throw FormatError(where + what + " is not finite");
      return x;
    };
    if (kw == "v") {
      for (int k = 0; k < 3; ++k) {
        const std::string_view t = c.token();
        if (t.empty()) throw FormatError(where + "a vertex needs x, y and z");
        v.push_back(float(number(t, "a coordinate")));
      }
      while (!c.token().empty()) {
      }  // w or colours
    } else if (kw == "vt") {
      const std::string_view u = c.token();
      if (u.empty()) throw FormatError(where + "a texture coordinate needs u");
      const std::string_view w = c.token();
      vt.push_back(float(number(u, "a texture coordinate")));
      vt.push_back(w.empty() ? 0.0f : float(number(w, "a texture coordinate")));
    } else if (kw == "vn") {
      for (int k = 0; k < 3; ++k) {
        const std::string_view t = c.token();
        if (t.empty()) throw FormatError(where + "a normal needs x, y and z");
        number(t, "a normal");
      }
      ++vnCount;
    } else if (kw == "f") {
      pv.clear();
      pt.clear();
      bool tex = false, noTex = false;
      for (std::string_view t = c.token(); !t.empty(); t = c.token()) {
        int64_t idx[3] = {0, 0, 0};
        size_t part = 0, start = 0;
        for (size_t i = 0; i <= t.size(); ++i) {
          if (i < t.size() && t[i] != '/') continue;
          if (part > 2) throw FormatError(where + "malformed face corner '" + shown(t) + "'");
          const std::string_view s = t.substr(start, i - start);
          if (!s.empty()) {
            long long x = 0;
            auto r = std::from_chars(s.data(), s.data() + s.size(), x);
            if (r.ec != std::errc() || r.ptr != s.data() + s.size())
              throw FormatError(where + "malformed face corner '" + shown(t) + "'");
            const size_t count = part == 0 ? v.size() / 3 : part == 1 ? vt.size() / 2 : vnCount;
            const char* what = part == 0 ? "vertex" : part == 1 ? "texture coordinate" : "normal";
            const long long resolved = x < 0 ? (long long)count + x : x - 1;
            if (x == 0 || resolved < 0 || resolved >= (long long)count)
              throw FormatError(where + what + " index " + std::to_string(x) + " out of range (" +
                                std::to_string(count) + " so far)");
            idx[part] = resolved;
          } else if (part == 0) {
            throw FormatError(where + "face corner '" + shown(t) + "' has no vertex index");
          }
          if (part == 1) (s.empty() ? noTex : tex) = true;
          ++part;
          start = i + 1;
        }
        if (part == 1) noTex = true;
        pv.push_back(idx[0]);
        pt.push_back(idx[1]);
      }
      if (pv.size() < 3) throw FormatError(where + "a face needs at least 3 corners");
      if (tex && noTex) throw FormatError(where + "face mixes corners with and without texture coordinates");
      anyTex |= tex;
      anyNoTex |= noTex;
      if (anyTex && anyNoTex) throw FormatError(where + "some faces have texture coordinates and some do not");
      for (size_t j = 1; j + 1 < pv.size(); ++j) {
        tris.insert(tris.end(), {int32_t(pv[0]), int32_t(pv[j]), int32_t(pv[j + 1])});
        if (tex) triTex.insert(triTex.end(), {int32_t(pt[0]), int32_t(pt[j]), int32_t(pt[j + 1])});
      }
    } else if (kw == "g" || kw == "o" || kw == "s" || kw == "usemtl" || kw == "mtllib" || kw == "l" || kw == "p" ||
               kw == "vp" || kw == "mg" || kw == "lod" || kw == "shadow_obj" || kw == "trace_obj") {
      continue;
    } else {
      throw FormatError(where + "unknown statement '" + shown(kw) + "'");
    }
  }
  if (v.empty()) throw FormatError(file + ": no vertices");
  Mesh m;
  m.vertices = Eigen::Map<const Mat<float>>(v.data(), Index(v.size() / 3), 3);
  m.faces = Eigen::Map<const Faces>(tris.data(), Index(tris.size() / 3), 3);
  if (anyTex) {
    m.texcoords = Eigen::Map<const Mat<float>>(vt.data(), Index(vt.size() / 2), 2);
    m.faceTexcoords = Eigen::Map<const Faces>(triTex.data(), Index(triTex.size() / 3), 3);
  }
  return m;
}

Mesh readObj(const std::string& path) {
  const MappedFile f(path);
  return parseObj(f.bytes(), path);
}

std::string formatObj(const Mesh& m) {
  const bool corner = m.faceTexcoords.rows() == m.faces.rows() && m.faces.rows() > 0 && m.texcoords.rows() > 0;
  const bool perVertex = !corner && m.uv.rows() == m.vertices.rows() && m.uv.rows() > 0;
  std::string s = "# written by shape-transformer\n";
  char buf[128];
  for (Index i = 0; i < m.vertices.rows(); ++i) {
    std::snprintf(buf, sizeof buf, "v %.9g %.9g %.9g\n", double(m.vertices(i, 0)), double(m.vertices(i, 1)),
                  double(m.vertices(i, 2)));
    s += buf;
  }
  const Mat<float>& t = corner ? m.texcoords : m.uv;
  if (corner || perVertex)
    for (Index i = 0; i < t.rows(); ++i) {
      std::snprintf(buf, sizeof buf, "vt %.9g %.9g\n", double(t(i, 0)), double(t(i, 1)));
      s += buf;
    }
  for (Index f = 0; f < m.faces.rows(); ++f) {
    s += "f";
    for (int k = 0; k < 3; ++k) {
      const long vi = long(m.faces(f, k)) + 1;
      if (corner)
        std::snprintf(buf, sizeof buf, " %ld/%ld", vi, long(m.faceTexcoords(f, k)) + 1);
      else if (perVertex)
        std::snprintf(buf, sizeof buf, " %ld/%ld", vi, vi);
      else
        std::snprintf(buf, sizeof buf, " %ld", vi);
      s += buf;
    }
    s += "\n";
  }
  return s;
}

void writeObj(const std::string& path, const Mesh& m) {
  const std::string s = formatObj(m);
  AtomicFile out(path);
  out.write(s);
  out.commit();
}

}  // namespace st::io
