#include "pipeline/report.h"

#include <unistd.h>

#include <atomic>
#include <cstdarg>
#include <cstdio>
#include <memory>
#include <vector>

namespace st::pipeline {

namespace {
std::string vformat(const char* fmt, va_list args) {
  va_list copy;
  va_copy(copy, args);
  const int n = std::vsnprintf(nullptr, 0, fmt, copy);
  va_end(copy);
  if (n <= 0) return {};
  std::vector<char> buf(size_t(n) + 1);
  std::vsnprintf(buf.data(), buf.size(), fmt, args);
  return std::string(buf.data(), size_t(n));
}
}  // namespace

std::string format(const char* fmt, ...) {
  va_list args;
  va_start(args, fmt);
  std::string s = vformat(fmt, args);
  va_end(args);
  return s;
}

void Report::say(const char* fmt, ...) const {
  if (!line) return;
  va_list args;
  va_start(args, fmt);
  const std::string s = vformat(fmt, args);
  va_end(args);
  line(s);
}

void Report::show(bool keep, const char* fmt, ...) const {
  if (!status && !line) return;
  va_list args;
  va_start(args, fmt);
  const std::string s = vformat(fmt, args);
  va_end(args);
  if (status)
    status(s, keep);
  else
    line(s);
}

Report stderrReport() {
  Report r;
  r.live = ::isatty(2) != 0;
  // a status line redrawn in place stays open until a line or a kept status ends it
  auto open = std::make_shared<std::atomic<bool>>(false);
  r.line = [open](const std::string& s) { std::fprintf(stderr, "%s%s\n", open->exchange(false) ? "\n" : "", s.c_str()); };
  if (r.live)
    r.status = [open](const std::string& s, bool keep) {
      open->store(!keep);
      std::fprintf(stderr, "\r\033[K%s%s", s.c_str(), keep ? "\n" : "");
    };
  else
    r.status = [](const std::string& s, bool) { std::fprintf(stderr, "%s\n", s.c_str()); };
  return r;
}

Report stdoutReport() {
  Report r;
  r.line = [](const std::string& s) { std::fprintf(stdout, "%s\n", s.c_str()); };
  return r;
}

}  // namespace st::pipeline
