// Shape codes on disk (MODEL-SPEC.md, "Shape codes on disk"):
//   one code:     {"code": [C numbers]}
//   several:      {"codes": {"name": [C numbers], ...}}
// Disentangled models may add "identity" and "expression" arrays beside "code".
// Readers check that the JSON parses, that every code has the expected size
// and that every value is finite; errors name the file and the code.
#pragma once
#include <string>
#include <utility>
#include <vector>

namespace st::io {

struct NamedCode {
  std::string name;  ///< "code" for a single-code file
  std::vector<float> values;
};

/// Reads either form; expectedSize > 0 enforces the size.
std::vector<NamedCode> readCodes(const std::string& path, int expectedSize);
/// Reads a single-code file (or a one-entry "codes" file).
std::vector<float> readCode(const std::string& path, int expectedSize);
/// Writes {"code": [...]} atomically, with round-trip float precision; with
/// identitySize > 0 (a disentangled model) also "identity" (the first
/// identitySize values) and "expression" (the rest).
void writeCode(const std::string& path, const std::vector<float>& code, int identitySize = 0);

/// Blend weights by name: {"blendweights": {"jawOpen": 0.3, ...}} (a manifest
/// row's form) or a bare {"jawOpen": 0.3, ...}; values finite. Returns them in
/// `names`' order, 0 for names not given; FormatError naming the file for a
/// name that is not in `names`, a non-number or a malformed file.
std::vector<float> readBlendweights(const std::string& path, const std::vector<std::string>& names);
/// The same from JSON text; `where` starts every error message.
std::vector<float> blendweightsFromJson(const std::string& text, const std::vector<std::string>& names,
                                        const std::string& where);
void writeCodes(const std::string& path, const std::vector<NamedCode>& codes);

}  // namespace st::io
