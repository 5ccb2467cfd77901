// What a stage has to say while it works. The library never prints: a stage
// hands its lines to the Report in its options, and the command line's Report
// (stderrReport) writes them to stderr. A program that links the library hears
// nothing unless it sets one.
#pragma once
#include <functional>
#include <string>

namespace st::pipeline {

struct Report {
  /// A finished line, without its newline ("train: resuming from ...").
  std::function<void(const std::string&)> line;
  /// A status line (a progress bar) that the next one replaces; keep: leave it standing (a milestone).
  std::function<void(const std::string&, bool keep)> status;
  /// True when status lines are redrawn in place (a terminal), so they may come often.
  bool live = false;

  /// line(printf-style text), when a sink is set.
  void say(const char* format, ...) const __attribute__((format(printf, 2, 3)));
  /// status(printf-style text, keep); without a status sink, line() for kept ones or when not live.
  void show(bool keep, const char* format, ...) const __attribute__((format(printf, 3, 4)));
  explicit operator bool() const { return bool(line); }
};

/// printf-style formatting into a string.
std::string format(const char* format, ...) __attribute__((format(printf, 1, 2)));

/// Lines to stderr; status lines redrawn in place when stderr is a terminal.
Report stderrReport();
/// Lines to stdout (a command's results).
Report stdoutReport();

}  // namespace st::pipeline
