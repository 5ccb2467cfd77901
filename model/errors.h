// The project's exception family. Thrown at API boundaries with a one-line
// message that names the file, tensor or option at fault; the CLI turns each
// into a one-line error and exit code 2.
#pragma once
#include <cstddef>
#include <stdexcept>
#include <string>
#include <type_traits>

namespace st {

/// Base of every error the project throws on purpose.
struct Error : std::runtime_error {
  using std::runtime_error::runtime_error;
};
/// A file could not be opened, read, written or renamed.
struct IoError : Error {
  using Error::Error;
};
/// A file's contents are malformed (bad header, lying counts, NaN, junk).
struct FormatError : Error {
  using Error::Error;
};
/// Throws FormatError("FILE: what"), the one-line form of a file that does not read as its format.
[[noreturn]] inline void formatError(const std::string& file, const std::string& what) {
  throw FormatError(file + ": " + what);
}
/// Tensor or array dimensions do not fit together.
struct ShapeError : Error {
  using Error::Error;
};
/// A value or option is out of its allowed range.
struct ValueError : Error {
  using Error::Error;
};
/// A value that must be finite holds an infinity or NaN: a decoder's code or a
/// context's attention, given or computed. A training step that meets one has
/// diverged (the trainer says so).
struct NonFiniteError : ValueError {
  using ValueError::ValueError;
};

/// A parameter of a library call that is out of range, or parameters that do
/// not combine. The text names each parameter as {name}, the member of the
/// options struct that holds it ("{steps} must be at least 1"); what() shows
/// the bare names ("steps must be at least 1"), and a front end renders them
/// as its own options (the command line: "--steps must be at least 1").
class ParameterError : public ValueError {
 public:
  explicit ParameterError(const std::string& text) : ValueError(render(text, nullptr)), text_(text) {}
  const std::string& text() const { return text_; }
  /// The text with every {name} replaced by name(name) (the bare name when name is null).
  template <class F>
  static std::string render(const std::string& text, const F& name) {
    std::string out;
    for (size_t i = 0; i < text.size(); ++i) {
      const size_t close = text[i] == '{' ? text.find('}', i) : std::string::npos;
      bool word = close != std::string::npos && close > i + 1;
      for (size_t k = i + 1; word && k < close; ++k)
        word = (text[k] >= 'a' && text[k] <= 'z') || (text[k] >= 'A' && text[k] <= 'Z') || (text[k] >= '0' && text[k] <= '9');
      if (!word) {
        out += text[i];
        continue;
      }
      const std::string n = text.substr(i + 1, close - i - 1);
      if constexpr (std::is_same_v<F, std::nullptr_t>)
        out += n;
      else
        out += name(n);
      i = close;
    }
    return out;
  }

 private:
  std::string text_;
};

}  // namespace st
