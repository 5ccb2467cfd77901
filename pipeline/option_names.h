// The name a front end gives an options-struct member: the command line's flag
// without its dashes ("per-subject" for perSubject, "lr" for learningRate) and,
// with '_' for '-', the Python module's keyword. Used to render the library's
// ParameterError ("{perSubject} must be ...") in the front end's words.
#pragma once
#include <map>
#include <string>

#include "model/errors.h"

namespace st::pipeline {

/// kebab-case of member, except for the members whose option has another name.
std::string optionName(const std::string& member);

/// e's text with each {member} as prefix + optionName(member), '-' replaced by separator:
/// ("--", '-') for the command line's flags, ("", '_') for Python's keywords.
/// renamed: members that a front end names otherwise (whole names, prefix included).
std::string renderOptions(const ParameterError& e, const std::string& prefix, char separator,
                          const std::map<std::string, std::string>& renamed = {});

}  // namespace st::pipeline
