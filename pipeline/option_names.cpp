#include "pipeline/option_names.h"

#include <map>

namespace st::pipeline {

std::string optionName(const std::string& member) {
  static const std::map<std::string, std::string> kRenamed = {{"learningRate", "lr"},
                                                              {"localLearningRate", "local-lr"},
                                                              {"memoryLimitMiB", "memory-limit"},
                                                              {"targetCacheMiB", "target-cache"},
                                                              {"fitIterations", "fit"}};
  if (const auto it = kRenamed.find(member); it != kRenamed.end()) return it->second;
  std::string name;
  for (const char ch : member) {
    if (ch >= 'A' && ch <= 'Z') {
      name += '-';
      name += char(ch - 'A' + 'a');
    } else {
      name += ch;
    }
  }
  return name;
}

std::string renderOptions(const ParameterError& e, const std::string& prefix, char separator,
                          const std::map<std::string, std::string>& renamed) {
  return ParameterError::render(e.text(), [&](const std::string& member) {
    if (const auto it = renamed.find(member); it != renamed.end()) return it->second;
    std::string name = optionName(member);
    for (char& ch : name)
      if (ch == '-') ch = separator;
    return prefix + name;
  });
}

}  // namespace st::pipeline
