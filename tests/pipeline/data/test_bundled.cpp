// pipeline/data/bundled.h: where the bundled data is found at run time.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <string>

#include "model/errors.h"
#include "pipeline/data/bundled.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

/// Sets an environment variable for the scope, restoring it afterwards.
class ScopedEnv {
 public:
  ScopedEnv(const char* name, const char* value) : name_(name) {
    if (const char* old = std::getenv(name)) old_ = old, had_ = true;
    if (value)
      setenv(name, value, 1);
    else
      unsetenv(name);
  }
  ~ScopedEnv() {
    if (had_)
      setenv(name_.c_str(), old_.c_str(), 1);
    else
      unsetenv(name_.c_str());
  }

 private:
  std::string name_, old_;
  bool had_ = false;
};

TEST(Bundled, FoundBesideTheBuildTreesBinariesNotInTheSourceTree) {
  ScopedEnv env("ST_DATA_DIR", nullptr);
  namespace fs = std::filesystem;
  const fs::path dir = bundledDataDir();
  EXPECT_EQ(dir.filename(), "shape-transformer");
  EXPECT_EQ(dir.parent_path().filename(), "share");
  // the copy the build made, not data/ of the source tree
  EXPECT_NE(fs::canonical(dir), fs::canonical(fs::path(ST_SOURCE_DIR) / "data"));
  EXPECT_TRUE(fs::is_regular_file(bundledFaceModel()));
  EXPECT_EQ(fs::file_size(bundledFaceModel()),
            fs::file_size(fs::path(ST_SOURCE_DIR) / "data/ict-face/ict-face-model.safetensors"));
  // the candidates start beside this test binary and end with the install prefix's folder
  const std::vector<std::string> c = bundledDataCandidates();
  ASSERT_GE(c.size(), 2u);
  EXPECT_EQ(fs::path(c.front()).parent_path().parent_path(), fs::canonical("/proc/self/exe").parent_path());
}

TEST(Bundled, TheEnvironmentVariableOverridesAndIsChecked) {
  test::TempDir tmp;
  namespace fs = std::filesystem;
  {
    ScopedEnv env("ST_DATA_DIR", tmp.path().c_str());
    EXPECT_EQ(bundledDataCandidates(), std::vector<std::string>{tmp.path()});
    test::expectThrowContaining<IoError>([] { bundledDataDir(); }, "ST_DATA_DIR holds no ict-face");
    fs::create_directories(tmp.path() + "/ict-face");
    fs::copy_file(fs::path(ST_SOURCE_DIR) / "data/ict-face/ict-face-model.safetensors",
                  tmp.path() + "/ict-face/ict-face-model.safetensors");
    EXPECT_EQ(bundledDataDir(), tmp.path());
  }
  EXPECT_NE(bundledDataDir(), tmp.path());
}

}  // namespace
}  // namespace st::pipeline
