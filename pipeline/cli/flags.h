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
#include <string>
#include <vector>

#include "model/errors.h"

namespace st::cli {

/// What a flag's value is. Outputs are checked before the command runs:
///   OutFile    its folder exists and is writable, and it is not a folder;
///   OutPrefix  PREFIX.* files: PREFIX's folder exists and is writable;
///   OutFolder  created by the command: not a file, and the nearest existing
///              folder on its path is writable.
enum class Kind { Auto, Switch, Value, OutFile, OutPrefix, OutFolder };

struct Flag {
  std::string name, metavar, help;
  bool required = false;
  Kind kind = Kind::Auto;  ///< Auto: a Switch when metavar is empty, else a Value

  Kind resolved() const { return kind != Kind::Auto ? kind : metavar.empty() ? Kind::Switch : Kind::Value; }
};

/// The parsed flags: name -> value ("1" for a switch).
using Args = std::map<std::string, std::string>;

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
