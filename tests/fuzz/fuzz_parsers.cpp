// libFuzzer targets, one per parser, selected at compile time with
// -DST_FUZZ_PLY / _OBJ / _SAFETENSORS / _MANIFEST (scripts/fuzz builds them).
// A parser may only return a value or throw st::Error; anything else (a
// crash, a sanitizer report, another exception) is a finding.
#include <cstddef>
#include <cstdint>
#include <string>

#include "io/manifest.h"
#include "io/model_file.h"
#include "io/obj.h"
#include "io/ply.h"
#include "model/errors.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string bytes(reinterpret_cast<const char*>(data), size);
  try {
#if defined(ST_FUZZ_PLY)
    const st::io::Mesh m = st::io::parsePly(bytes, "fuzz.ply");
    for (st::Index i = 0; i < m.faces.size(); ++i)
      if (m.faces.data()[i] < 0 || m.faces.data()[i] >= m.vertices.rows()) __builtin_trap();
#elif defined(ST_FUZZ_OBJ)
    const st::io::Mesh m = st::io::parseObj(bytes, "fuzz.obj");
    for (st::Index i = 0; i < m.faces.size(); ++i)
      if (m.faces.data()[i] < 0 || m.faces.data()[i] >= m.vertices.rows()) __builtin_trap();
#elif defined(ST_FUZZ_SAFETENSORS)
    st::io::modelFromBytes(bytes, "fuzz.safetensors");
#elif defined(ST_FUZZ_MANIFEST)
    st::io::parseManifest(bytes, "/nonexistent/fuzz.json", false);
#else
#error "define one of ST_FUZZ_PLY, ST_FUZZ_OBJ, ST_FUZZ_SAFETENSORS, ST_FUZZ_MANIFEST"
#endif
  } catch (const st::Error&) {
  }
  return 0;
}
