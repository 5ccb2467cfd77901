#include "pipeline/data/bundled.h"

#include <dlfcn.h>

#include <cstdlib>
#include <filesystem>

#include "model/errors.h"

// Defined in programs that link the installed package (ShapeTransformerConfig.cmake
// compiles a one-line source into them): the package's data folder, wherever the
// package was installed or moved to. Absent (null) everywhere else.
extern "C" const char* st_installed_data_dir() __attribute__((weak));

namespace st::pipeline {

namespace fs = std::filesystem;

namespace {
constexpr const char* kSubdir = "share/shape-transformer";

bool holdsData(const fs::path& dir) {
  std::error_code ec;
  return fs::is_regular_file(dir / "ict-face" / "ict-face-model.safetensors", ec);
}

/// The file of the executable or shared object that this function's code was loaded from.
fs::path thisBinary() {
  Dl_info info{};
  if (dladdr(reinterpret_cast<void*>(&thisBinary), &info) && info.dli_fname && *info.dli_fname) {
    std::error_code ec;
    const fs::path p = fs::canonical(info.dli_fname, ec);
    if (!ec) return p;
  }
  std::error_code ec;
  const fs::path self = fs::read_symlink("/proc/self/exe", ec);
  return ec ? fs::path() : self;
}
}  // namespace

std::vector<std::string> bundledDataCandidates() {
  std::vector<std::string> out;
  if (const char* env = std::getenv("ST_DATA_DIR"); env && *env) {
    out.emplace_back(env);
    return out;  // an explicit choice: nothing else is looked at
  }
  fs::path dir = thisBinary().parent_path();
  for (int up = 0; up <= 5 && !dir.empty(); ++up) {
    out.push_back((dir / kSubdir).string());
    if (dir == dir.root_path()) break;
    dir = dir.parent_path();
  }
  if (st_installed_data_dir) out.emplace_back(st_installed_data_dir());
#ifdef ST_INSTALL_DATADIR
  out.emplace_back(ST_INSTALL_DATADIR);
#endif
  return out;
}

std::string bundledDataDir() {
  const std::vector<std::string> candidates = bundledDataCandidates();
  for (const std::string& c : candidates)
    if (holdsData(c)) return c;
  if (const char* env = std::getenv("ST_DATA_DIR"); env && *env)
    throw IoError(std::string(env) + ": ST_DATA_DIR holds no ict-face/ict-face-model.safetensors");
  std::string where;
  for (const std::string& c : candidates) where += (where.empty() ? "" : ", ") + c;
  throw IoError("the bundled data (ict-face/) was not found in " + where +
                ": set ST_DATA_DIR to the folder that holds ict-face/, or reinstall");
}

std::string bundledFaceModel() { return bundledDataDir() + "/ict-face/ict-face-model.safetensors"; }

}  // namespace st::pipeline
