// Atomic output (commit renames into place; an uncommitted or failed writer
// leaves neither its temporary nor a half-written target) and the readers.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <string>

#include "io/atomic_file.h"
#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

namespace fs = std::filesystem;

std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

size_t entries(const std::string& dir) {
  size_t n = 0;
  for (const auto& e : fs::directory_iterator(dir)) n += e.is_regular_file() ? 1 : 0;
  return n;
}

TEST(AtomicFile, CommitRenamesIntoPlaceAndPatchesBySeek) {
  test::TempDir dir;
  const std::string path = dir.file("out.bin");
  {
    AtomicFile f(path);
    f.write(std::string("0000abcd"));
    EXPECT_EQ(f.tell(), 8u);
    EXPECT_FALSE(fs::exists(path));  // nothing at the target before commit
    f.seek(0);
    f.write(std::string("wxyz"));
    f.commit();
  }
  EXPECT_EQ(slurp(path), "wxyzabcd");
  EXPECT_EQ(entries(dir.path()), 1u);  // no temporary left
}

TEST(AtomicFile, UncommittedWriterKeepsTheOldFileAndLeavesNoTemporary) {
  test::TempDir dir;
  const std::string path = dir.file("keep.txt");
  test::writeBytes(path, "old contents");
  try {
    AtomicFile f(path);
    f.write(std::string("half of the new"));
    throw ValueError("the writer failed midway");
  } catch (const ValueError&) {
  }
  EXPECT_EQ(slurp(path), "old contents");
  EXPECT_EQ(entries(dir.path()), 1u);
}

TEST(AtomicFile, ErrorsNameThePath) {
  test::TempDir dir;
  const std::string path = dir.file("no/such/folder/out.bin");
  try {
    AtomicFile f(path);
    FAIL() << "created a file in a missing folder";
  } catch (const IoError& e) {
    EXPECT_NE(std::string(e.what()).find(path), std::string::npos) << e.what();
  }
}

TEST(Readers, WholeFileMappedAndPositionalReadsAgree) {
  test::TempDir dir;
  const std::string path = dir.file("data.bin");
  std::string bytes;
  for (int i = 0; i < 100000; ++i) bytes.push_back(char(i * 7 + 3));
  test::writeBytes(path, bytes);
  EXPECT_EQ(readWholeFile(path), bytes);
  MappedFile mapped(path);
  EXPECT_EQ(mapped.bytes(), bytes);
  PositionalFile pf(path);
  EXPECT_EQ(pf.size(), bytes.size());
  std::string part(1000, '\0');
  pf.read(54321, part.size(), part.data());
  EXPECT_EQ(part, bytes.substr(54321, 1000));
  EXPECT_THROW(pf.read(bytes.size() - 10, 11, part.data()), IoError);  // past the end
  // an empty file maps to an empty view
  const std::string empty = dir.file("empty.bin");
  test::writeBytes(empty, "");
  EXPECT_TRUE(MappedFile(empty).bytes().empty());
  EXPECT_EQ(readWholeFile(empty), "");
}

TEST(Readers, MissingFilesAndFoldersAreErrorsNamingThePath) {
  test::TempDir dir;
  for (const std::string& path : {dir.file("missing.bin"), dir.path()}) {
    for (int kind = 0; kind < 3; ++kind) {
      try {
        if (kind == 0) readWholeFile(path);
        if (kind == 1) MappedFile m(path);
        if (kind == 2) PositionalFile p(path);
        FAIL() << "read " << path;
      } catch (const IoError& e) {
        EXPECT_NE(std::string(e.what()).find(path), std::string::npos) << e.what();
      }
    }
  }
}

}  // namespace
}  // namespace st::io
