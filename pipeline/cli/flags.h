// The command line's flag table: every command's flags with their kind, and
// what is done with the table (parsing, the checks of output locations before
// any work, --help, and docs/CLI.md: `shape-transformer help --markdown`).
//
// A command group (group_*.cpp) adds its commands with add*Commands: name,
// summary, usage, flags, what it does with the parsed values, and its section
// of CLI.md.
#pragma once
#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <optional>
#include <string>
#include <typeindex>
#include <typeinfo>
#include <vector>

#include "model/errors.h"

namespace st::cli {

/// What a flag's value is. Outputs are checked before the command runs:
///   OutFile    its folder exists and is writable, and it is not a folder;
///   OutPrefix  PREFIX.* files: PREFIX's folder exists and is writable;
///   OutFolder  created by the command: not a file, and the nearest existing
///              folder on its path is writable.
enum class Kind { Auto, Switch, Value, OutFile, OutPrefix, OutFolder };

/// Where a flag's value goes: a member of a command's options struct (Flag::to). Args::into
/// sets every bound flag that was given, parsed by the member's type.
struct Binding {
  const std::type_info* options = nullptr;  ///< the struct; null: the command reads the flag itself
  std::function<void(void* options, const std::string& flag, const std::string& value)> set;
  /// The member's value in a default-constructed struct, as text (empty for a switch): what the
  /// command uses when the flag is not given.
  std::function<std::string()> defaultValue;
};

/// A flag's value parsed as the member's type: long (an integer), double (a number), uint64_t
/// (a seed: a non-negative integer), std::string (as given), bool (a switch: true). UsageError
/// naming the flag otherwise.
void parseValue(const std::string& flag, const std::string& value, long& out);
void parseValue(const std::string& flag, const std::string& value, double& out);
void parseValue(const std::string& flag, const std::string& value, uint64_t& out);
void parseValue(const std::string& flag, const std::string& value, std::string& out);
void parseValue(const std::string& flag, const std::string& value, bool& out);
std::string valueText(long v);
std::string valueText(double v);  ///< shortest text that reads back as v
std::string valueText(uint64_t v);
std::string valueText(const std::string& v);
std::string valueText(bool v);  ///< empty: a switch has no default value

/// A numeric flag's allowed values: finite, and at least (or, open, above) `low`.
struct Range {
  double low = 0;
  bool open = false;
};

struct Flag {
  std::string name, metavar, help;
  bool required = false;
  Kind kind = Kind::Auto;  ///< Auto: a Switch when metavar is empty, else a Value
  Binding binding{};
  /// Checked by Args::into with the value: UsageError "--flag must be at least 1, not '0'"
  /// ("non-negative" for 0, "positive" for above 0).
  std::optional<Range> range{};

  Flag atLeast(double low) const {
    Flag f = *this;
    f.range = Range{low, false};
    return f;
  }
  Flag above(double low) const {
    Flag f = *this;
    f.range = Range{low, true};
    return f;
  }

  Kind resolved() const { return kind != Kind::Auto ? kind : metavar.empty() ? Kind::Switch : Kind::Value; }
  /// This flag, its value written into `member` of O by Args::into.
  template <class O, class T>
  Flag to(T O::*member) const {
    Flag f = *this;
    f.binding.options = &typeid(O);
    f.binding.set = [member](void* o, const std::string& flag, const std::string& value) {
      parseValue(flag, value, static_cast<O*>(o)->*member);
    };
    f.binding.defaultValue = [member] { return valueText(O{}.*member); };
    return f;
  }
};

struct Command;

/// The parsed flags: name -> value ("1" for a switch), and the command they were parsed for.
struct Args : std::map<std::string, std::string> {
  const Command* command = nullptr;
  /// Every given flag of the command that is bound to a member of O (Flag::to), set in o;
  /// the others keep o's values. Returns o.
  template <class O>
  O& into(O& o) const;
  /// The options structs into() has filled (unreadFlag's record).
  mutable std::vector<std::type_index> read{};
};

/// UsageError unless value is a finite number in the range.
void checkRange(const std::string& flag, const std::string& value, const Range& range);

/// A given flag bound to an options struct that the command never passed to Args::into (so
/// its value was ignored), or empty: checked after every command (an internal error).
std::string unreadFlag(const Args& a);

struct Command {
  std::string name, summary, usage;
  std::vector<Flag> flags;
  std::function<void(const Args&)> run;
  /// This command's part of docs/CLI.md (Markdown, after the usage); empty: none.
  std::string doc{};
  /// The CLI.md section it belongs to (empty: its own, titled by name).
  std::string section{};
  /// Options-struct members that a flag of another name sets ({"scans", "--count"}), for
  /// ParameterError's {name}s; a member not listed is the flag --kebab-case-of-its-name.
  std::map<std::string, std::string> params{};
  /// Relations between flags, checked with the parse (before any work) and listed in CLI.md:
  /// needs {a, b}: a is given only with b ("--a goes with --b"); excludes {a, b}: not both.
  std::vector<std::pair<std::string, std::string>> needs{}, excludes{};
};

template <class O>
O& Args::into(O& o) const {
  read.emplace_back(typeid(O));
  for (const Flag& f : command->flags)
    if (f.binding.options && *f.binding.options == typeid(O))
      if (const auto it = find(f.name); it != end()) {
        if (f.range) checkRange(f.name, it->second, *f.range);
        f.binding.set(&o, f.name, it->second);
      }
  return o;
}

/// A command-line error: the same on every MPI rank, printed once.
struct UsageError : Error {
  using Error::Error;
};

/// Thrown by a command stopped by a signal (exit status 130).
struct Interrupted {};

/// Set by the first SIGINT/SIGTERM/SIGUSR1 after onInterrupt is installed; the
/// second SIGINT kills.
extern std::atomic<bool> gStop;
extern "C" void onInterrupt(int);

/// Flags every command takes (--threads).
const std::vector<Flag>& commonFlags();

long toLong(const Args& a, const std::string& k, long def);
double toDouble(const Args& a, const std::string& k, double def);
std::string get(const Args& a, const std::string& k);
/// A seed flag: a non-negative integer (default 0); UsageError otherwise.
uint64_t toSeed(const Args& a, const std::string& k = "--seed");

/// --hold-static and --static-threshold (decode, retarget): a threshold is positive and needs the flag.
void holdStaticOptions(const Args& a, bool& hold, double& threshold);

/// The flags of argv[first..argc) for the command. UsageError for an unknown
/// flag, a missing value, a value given to a switch, a flag given twice, a
/// required flag missing. Sets help when --help/-h is met (and stops there).
Args parseArgs(const Command& c, int argc, char** argv, int first, bool& help);

/// The library's ParameterError in the command's flags ("{steps} must be ..." -> "--steps must be ...").
std::string renderParameterError(const Command& c, const ParameterError& e);

/// Every output location (OutFile, OutPrefix, OutFolder) checked; IoError naming the first bad one.
void checkOutputs(const Command& c, const Args& args);

void printHelp(const Command& c);
void printMainHelp(const std::vector<Command>& commands);
/// docs/CLI.md.
std::string markdown(const std::vector<Command>& commands);

// The command groups, in the order of the help.
void addModelCommands(std::vector<Command>& c);
void addAppCommands(std::vector<Command>& c);
void addExportCommands(std::vector<Command>& c);
void addTrainCommands(std::vector<Command>& c);
void addEvalCommands(std::vector<Command>& c);
void addDataCommands(std::vector<Command>& c);

/// All commands.
std::vector<Command> commands();

}  // namespace st::cli
