#include "pipeline/cli/flags.h"

#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <sstream>

#include "pipeline/option_names.h"
#include "pipeline/version.h"

namespace st::cli {

namespace fs = std::filesystem;

std::atomic<bool> gStop{false};
extern "C" void onInterrupt(int) {
  gStop.store(true);
  std::signal(SIGINT, SIG_DFL);
}

const std::vector<Flag>& commonFlags() {
  static const std::vector<Flag> flags = {{"--threads", "N", "worker threads (default: all cores)", false}};
  return flags;
}

void parseValue(const std::string& k, const std::string& value, long& out) {
  errno = 0;
  char* end = nullptr;
  const long v = std::strtol(value.c_str(), &end, 10);
  if (errno || end == value.c_str() || *end) throw UsageError(k + ": not an integer: '" + value + "'");
  out = v;
}

void parseValue(const std::string& k, const std::string& value, double& out) {
  errno = 0;
  char* end = nullptr;
  const double v = std::strtod(value.c_str(), &end);
  if (errno || end == value.c_str() || *end) throw UsageError(k + ": not a number: '" + value + "'");
  out = v;
}

void parseValue(const std::string& k, const std::string& value, uint64_t& out) {
  long s = 0;
  parseValue(k, value, s);
  if (s < 0) throw UsageError(k + " must be non-negative");
  out = uint64_t(s);
}

void parseValue(const std::string&, const std::string& value, std::string& out) { out = value; }

void parseValue(const std::string&, const std::string&, bool& out) { out = true; }

std::string valueText(long v) { return std::to_string(v); }

std::string valueText(double v) {
  char text[32];
  for (int digits = 1; digits <= 17; ++digits) {
    std::snprintf(text, sizeof text, "%.*g", digits, v);
    if (std::strtod(text, nullptr) == v) break;
  }
  return text;
}

std::string valueText(uint64_t v) { return std::to_string(v); }

std::string valueText(const std::string& v) { return v; }

std::string valueText(bool) { return {}; }

long toLong(const Args& a, const std::string& k, long def) {
  auto it = a.find(k);
  if (it != a.end()) parseValue(k, it->second, def);
  return def;
}

double toDouble(const Args& a, const std::string& k, double def) {
  auto it = a.find(k);
  if (it != a.end()) parseValue(k, it->second, def);
  return def;
}

std::string get(const Args& a, const std::string& k) {
  auto it = a.find(k);
  return it == a.end() ? std::string() : it->second;
}

uint64_t toSeed(const Args& a, const std::string& k) {
  uint64_t s = 0;
  if (auto it = a.find(k); it != a.end()) parseValue(k, it->second, s);
  return s;
}

void holdStaticOptions(const Args& a, bool& hold, double& threshold) {
  hold = a.count("--hold-static") > 0;
  threshold = 0;
  if (!a.count("--static-threshold")) return;
  if (!hold) throw UsageError("--static-threshold is for --hold-static");
  checkRange("--static-threshold", get(a, "--static-threshold"), Range{0, true});
  threshold = toDouble(a, "--static-threshold", 0);
}

Args parseArgs(const Command& c, int argc, char** argv, int first, bool& help) {
  Args args;
  args.command = &c;
  help = false;
  for (int i = first; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "--help" || a == "-h") {
      help = true;
      return args;
    }
    std::string value;
    const auto eq = a.find('=');
    if (eq != std::string::npos) {
      value = a.substr(eq + 1);
      a = a.substr(0, eq);
    }
    const Flag* flag = nullptr;
    for (const auto* list : {&c.flags, &commonFlags()})
      for (const Flag& f : *list)
        if (f.name == a) flag = &f;
    if (!flag) throw UsageError("unknown option '" + a + "' (see shape-transformer " + c.name + " --help)");
    if (flag->resolved() == Kind::Switch) {
      if (eq != std::string::npos) throw UsageError(a + " takes no value");
      value.assign(1, '1');
    } else if (eq == std::string::npos) {
      if (i + 1 >= argc) throw UsageError(a + " needs a value (" + flag->metavar + ")");
      value = argv[++i];
    }
    if (args.count(a)) throw UsageError(a + " given twice");
    args[a] = value;
  }
  for (const Flag& f : c.flags)
    if (f.required && !args.count(f.name)) throw UsageError("missing required option " + f.name + " " + f.metavar);
  for (const auto& [a, b] : c.excludes)
    if (args.count(a) && args.count(b)) throw UsageError(a + " and " + b + " exclude each other");
  for (const auto& [a, b] : c.needs)
    if (args.count(a) && !args.count(b)) throw UsageError(a + " goes with " + b);
  return args;
}

void checkRange(const std::string& flag, const std::string& value, const Range& range) {
  double v = 0;
  parseValue(flag, value, v);
  if (std::isfinite(v) && (range.open ? v > range.low : v >= range.low)) return;
  const std::string what = range.low == 0 ? (range.open ? "positive" : "non-negative")
                                          : (range.open ? "above " : "at least ") + valueText(range.low);
  throw UsageError(flag + " must be " + what + ", not '" + value + "'");
}

std::string unreadFlag(const Args& a) {
  if (!a.command) return {};
  for (const Flag& f : a.command->flags)
    if (f.binding.options && a.count(f.name) &&
        std::find(a.read.begin(), a.read.end(), std::type_index(*f.binding.options)) == a.read.end())
      return f.name;
  return {};
}

std::string renderParameterError(const Command& c, const ParameterError& e) {
  return pipeline::renderOptions(e, "--", '-', c.params);
}

namespace {

bool writable(const fs::path& folder) { return ::access(folder.c_str(), W_OK) == 0; }

/// An output file or PREFIX.* files: into a folder that exists and is writable.
void checkFileFolder(const std::string& given, bool isPrefix) {
  const fs::path path(given);
  const fs::path folder = path.parent_path().empty() ? fs::path(".") : path.parent_path();
  std::error_code ec;
  if (!fs::is_directory(folder, ec)) throw IoError(given + ": cannot create file (no folder '" + folder.string() + "')");
  if (!writable(folder))
    throw IoError(given + ": cannot create file (folder '" + folder.string() + "' is not writable)");
  if (!isPrefix && fs::is_directory(path, ec)) throw IoError(given + ": cannot create file (it is a folder)");
}

/// An output folder the command creates: not a file, and creatable (or writable when it exists).
void checkFolder(const std::string& given) {
  std::error_code ec;
  fs::path p(given);
  if (fs::exists(p, ec)) {
    if (!fs::is_directory(p, ec)) throw IoError(given + ": cannot create folder (a file of that name exists)");
    if (!writable(p)) throw IoError(given + ": the folder is not writable");
    return;
  }
  fs::path up = p.parent_path();
  while (!up.empty() && !fs::exists(up, ec)) up = up.parent_path();
  if (up.empty()) up = ".";
  if (!fs::is_directory(up, ec))
    throw IoError(given + ": cannot create folder ('" + up.string() + "' is a file)");
  if (!writable(up)) throw IoError(given + ": cannot create folder ('" + up.string() + "' is not writable)");
}

}  // namespace

void checkOutputs(const Command& c, const Args& args) {
  for (const Flag& f : c.flags) {
    const Kind k = f.resolved();
    if (k != Kind::OutFile && k != Kind::OutPrefix && k != Kind::OutFolder) continue;
    const auto it = args.find(f.name);
    if (it == args.end() || it->second.empty()) continue;
    if (k == Kind::OutFolder)
      checkFolder(it->second);
    else
      checkFileFolder(it->second, k == Kind::OutPrefix);
  }
}

void printHelp(const Command& c) {
  std::printf("usage: shape-transformer %s\n\n%s\n\noptions:\n", c.usage.c_str(), c.summary.c_str());
  auto show = [](const Flag& f) {
    std::string left = f.metavar.empty() ? f.name : f.name + " " + f.metavar;
    std::printf("  %-26s %s%s\n", left.c_str(), f.help.c_str(), f.required ? " (required)" : "");
  };
  for (const Flag& f : c.flags) show(f);
  for (const Flag& f : commonFlags()) show(f);
  std::printf("  %-26s %s\n", "--help", "this text");
}

void printMainHelp(const std::vector<Command>& cs) {
  std::printf(
      "shape-transformer %s: topology-independent 3D shape models with transformers\n\n"
      "usage: shape-transformer COMMAND [options]   (shape-transformer COMMAND --help for its options)\n\n"
      "commands:\n",
      pipeline::version());
  for (const Command& c : cs) std::printf("  %-17s %s\n", c.name.c_str(), c.summary.c_str());
  std::printf("\nErrors print one line naming the file or option and exit with status 2.\n");
}

namespace {

const char* kIntro = R"md(# Command-line reference

Generated by `shape-transformer help --markdown` from the flag table
(`pipeline/cli/group_*.cpp`); a test compares this file with its output.

`shape-transformer COMMAND [options]`; `shape-transformer COMMAND --help`
lists a command's options. Every command accepts `--threads N`. A value is
given as `--flag VALUE` or `--flag=VALUE`; a switch takes none.

Errors: one line on stderr, `shape-transformer COMMAND: error: FILE: problem`,
exit status 2 (1 only for internal errors). Outputs are written to
`OUT.tmp.PID` and renamed into place, so a failed command leaves no output.
Every output location is checked before any work starts (so a training run
does not find out at its end): an output file or a `PREFIX` of files goes
into a folder that exists and is writable (and a file's path is not a
folder); an output folder (`--out DIR`, `--out-dir`, `--checkpoint-dir`) is
created, so it must not be a file and the nearest existing folder on its
path must be writable.
)md";

const char* kEpilogue = R"md(## File formats

- Model: safetensors, see docs/MODEL-SPEC.md and `io/model_file.h`.
- Codes: `{"code": [...]}` or `{"codes": {"name": [...]}}` (`io/code_json.h`).
- Meshes: PLY (binary either endian or ascii; `io/ply.h`) and OBJ (`io/obj.h`), chosen by extension.
)md";

/// "a [b c] [d]" wrapped at `width` columns between top-level words, continuation lines indented by 4.
std::string wrapUsage(const std::string& usage, size_t width) {
  std::vector<std::string> words;
  std::string w;
  int depth = 0;
  for (const char ch : usage) {
    if (ch == '[' || ch == '(') ++depth;
    if (ch == ']' || ch == ')') --depth;
    if (ch == ' ' && depth == 0) {
      if (!w.empty()) words.push_back(w);
      w.clear();
    } else {
      w += ch;
    }
  }
  if (!w.empty()) words.push_back(w);
  std::string out, line;
  for (const std::string& word : words) {
    if (!line.empty() && line.size() + 1 + word.size() > width) {
      out += line + "\n";
      line = "   ";
    }
    line += (line.empty() ? "" : " ") + word;
  }
  return out + line + "\n";
}

std::string cell(std::string text) {
  std::string out;
  for (const char ch : text) out += ch == '|' ? std::string("\\|") : std::string(1, ch);
  return out;
}

std::string optionTable(const Command& c) {
  std::ostringstream s;
  s << "| option | |\n|---|---|\n";
  for (const Flag& f : c.flags) {
    std::string with, without;
    for (const auto& [a, b] : c.needs)
      if (a == f.name) with += (with.empty() ? "" : ", ") + ("`" + b + "`");
    for (const auto& [a, b] : c.excludes) {
      if (a == f.name) without += (without.empty() ? "" : ", ") + ("`" + b + "`");
      if (b == f.name) without += (without.empty() ? "" : ", ") + ("`" + a + "`");
    }
    s << "| `" << cell(f.metavar.empty() ? f.name : f.name + " " + f.metavar) << "` | " << cell(f.help)
      << (f.required ? " (required)" : "") << (with.empty() ? "" : "; with " + with)
      << (without.empty() ? "" : "; not with " + without) << " |\n";
  }
  return s.str();
}

}  // namespace

std::string markdown(const std::vector<Command>& cs) {
  std::ostringstream s;
  s << kIntro;
  for (size_t i = 0; i < cs.size();) {
    const std::string section = cs[i].section.empty() ? cs[i].name : cs[i].section;
    size_t j = i + 1;
    while (j < cs.size() && !cs[i].section.empty() && cs[j].section == cs[i].section) ++j;
    s << "\n## " << section << "\n\n```\n";
    for (size_t k = i; k < j; ++k) s << wrapUsage("shape-transformer " + cs[k].usage, 100);
    s << "```\n";
    for (size_t k = i; k < j; ++k)
      if (!cs[k].doc.empty()) s << "\n" << cs[k].doc;
    for (size_t k = i; k < j; ++k) {
      if (j - i > 1) s << "\n`" << cs[k].name << "`:\n";
      s << "\n" << optionTable(cs[k]);
    }
    i = j;
  }
  s << "\n" << kEpilogue;
  return s.str();
}

std::vector<Command> commands() {
  std::vector<Command> c;
  addModelCommands(c);
  addAppCommands(c);
  addExportCommands(c);
  addDataCommands(c);
  addTrainCommands(c);
  addEvalCommands(c);
  return c;
}

}  // namespace st::cli
