// The project's exception family. Thrown at API boundaries with a one-line
// message that names the file, tensor or option at fault; the CLI turns each
// into a one-line error and exit code 2.
#pragma once
#include <stdexcept>
#include <string>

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
/// Tensor or array dimensions do not fit together.
struct ShapeError : Error {
  using Error::Error;
};
/// A value or option is out of its allowed range.
struct ValueError : Error {
  using Error::Error;
};

}  // namespace st
