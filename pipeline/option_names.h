// The name a front end gives an options-struct member: the command line's flag
// without its dashes ("per-subject" for perSubject, "lr" for learningRate) and,
// with '_' for '-', the Python module's keyword. Used to render the library's
// ParameterError ("{perSubject} must be ...") in the front end's words.
#pragma once
#include <string>

namespace st::pipeline {

/// kebab-case of member, except for the members whose option has another name.
std::string optionName(const std::string& member);

}  // namespace st::pipeline
