// Whole-file input (read or memory-mapped) and atomic output.
//
// Atomic output: write to `<path>.tmp.<pid>`, then rename over `path` on
// commit(). A writer that throws (or is destroyed uncommitted) removes its
// temporary, so no command ever leaves a half-written file behind.
#pragma once
#include <cstdint>
#include <cstdio>
#include <string>
#include <string_view>

namespace st::io {

class AtomicFile {
 public:
  explicit AtomicFile(const std::string& path);
  ~AtomicFile();
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;

  void write(const void* data, size_t bytes);
  void write(const std::string& s) { write(s.data(), s.size()); }
  /// Position in the temporary (for writers that patch a table written earlier).
  uint64_t tell();
  void seek(uint64_t position);
  /// Flushes, closes and renames into place. Throws IoError naming the path.
  void commit();

 private:
  std::string path_, temp_;
  std::FILE* file_ = nullptr;
  bool committed_ = false;
};

/// Reads a whole regular file; throws IoError naming the path.
std::string readWholeFile(const std::string& path);

/// Byte ranges of a regular file, read as asked (pread): no copy of the whole file. Throws
/// IoError naming the path when it cannot be opened or read, or shrank since it was opened.
class FileReader {
 public:
  explicit FileReader(const std::string& path);
  ~FileReader();
  FileReader(const FileReader&) = delete;
  FileReader& operator=(const FileReader&) = delete;
  /// Its size when it was opened.
  uint64_t size() const { return size_; }
  void read(uint64_t offset, void* to, size_t bytes) const;

 private:
  std::string path_;
  int fd_ = -1;
  uint64_t size_ = 0;
};

/// A read-only memory mapping of a whole regular file (RAII).
class MappedFile {
 public:
  explicit MappedFile(const std::string& path);
  ~MappedFile();
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;
  std::string_view bytes() const { return {data_ ? data_ : "", size_}; }

 private:
  const char* data_ = nullptr;
  size_t size_ = 0;
};

/// A regular file open for positioned reads (pread): any thread may read any
/// range concurrently, and nothing stays resident beyond the caller's buffer
/// (the dataset store reads batches this way, so memory stays bounded).
class PositionalFile {
 public:
  explicit PositionalFile(const std::string& path);
  ~PositionalFile();
  PositionalFile(const PositionalFile&) = delete;
  PositionalFile& operator=(const PositionalFile&) = delete;
  size_t size() const { return size_; }
  const std::string& path() const { return path_; }
  /// Exactly `bytes` bytes from `offset` into dst; IoError naming the file otherwise.
  void read(uint64_t offset, size_t bytes, void* dst) const;

 private:
  std::string path_;
  int fd_ = -1;
  size_t size_ = 0;
};

}  // namespace st::io
