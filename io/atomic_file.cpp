#include "io/atomic_file.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "model/errors.h"

namespace st::io {

AtomicFile::AtomicFile(const std::string& path) : path_(path), temp_(path + ".tmp." + std::to_string(::getpid())) {
  file_ = std::fopen(temp_.c_str(), "wb");
  if (!file_) throw IoError(path_ + ": cannot create file (" + std::strerror(errno) + ")");
}

AtomicFile::~AtomicFile() {
  if (file_) std::fclose(file_);
  if (!committed_) std::remove(temp_.c_str());
}

void AtomicFile::write(const void* data, size_t bytes) {
  if (bytes && std::fwrite(data, 1, bytes, file_) != bytes)
    throw IoError(path_ + ": write failed (" + std::strerror(errno) + ")");
}

uint64_t AtomicFile::tell() {
  const off_t p = ::ftello(file_);
  if (p < 0) throw IoError(path_ + ": cannot tell the write position (" + std::strerror(errno) + ")");
  return uint64_t(p);
}

void AtomicFile::seek(uint64_t position) {
  if (::fseeko(file_, off_t(position), SEEK_SET) != 0)
    throw IoError(path_ + ": cannot seek (" + std::strerror(errno) + ")");
}

void AtomicFile::commit() {
  const bool ok = std::fflush(file_) == 0;
  const bool closed = std::fclose(file_) == 0;
  file_ = nullptr;
  if (!ok || !closed) throw IoError(path_ + ": write failed (" + std::strerror(errno) + ")");
  if (std::rename(temp_.c_str(), path_.c_str()) != 0)
    throw IoError(path_ + ": cannot rename into place (" + std::strerror(errno) + ")");
  committed_ = true;
}

namespace {
/// Opens a regular file for reading; returns the descriptor and sets size.
int openRegular(const std::string& path, size_t& size) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) throw IoError(path + ": cannot open file (" + std::strerror(errno) + ")");
  struct stat st;
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    throw IoError(path + ": not a regular file");
  }
  size = size_t(st.st_size);
  return fd;
}
}  // namespace

FileReader::FileReader(const std::string& path) : path_(path) {
  size_t size = 0;
  fd_ = openRegular(path, size);
  size_ = size;
}

FileReader::~FileReader() {
  if (fd_ >= 0) ::close(fd_);
}

void FileReader::read(uint64_t offset, void* to, size_t bytes) const {
  size_t got = 0;
  while (got < bytes) {
    const ssize_t r = ::pread(fd_, static_cast<char*>(to) + got, bytes - got, off_t(offset + got));
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0)
      throw IoError(path_ + ": read failed (" + (r < 0 ? std::strerror(errno) : "file shrank while reading") + ")");
    got += size_t(r);
  }
}

std::string readWholeFile(const std::string& path) {
  const FileReader in(path);
  std::string out(size_t(in.size()), '\0');
  in.read(0, out.data(), out.size());
  return out;
}

MappedFile::MappedFile(const std::string& path) {
  const int fd = openRegular(path, size_);
  if (size_ > 0) {
    void* p = ::mmap(nullptr, size_, PROT_READ, MAP_PRIVATE | MAP_POPULATE, fd, 0);
    if (p == MAP_FAILED) {
      ::close(fd);
      throw IoError(path + ": cannot map file (" + std::strerror(errno) + ")");
    }
    data_ = static_cast<const char*>(p);
  }
  ::close(fd);
}

MappedFile::~MappedFile() {
  if (data_) ::munmap(const_cast<char*>(data_), size_);
}

PositionalFile::PositionalFile(const std::string& path) : path_(path) { fd_ = openRegular(path, size_); }

PositionalFile::~PositionalFile() {
  if (fd_ >= 0) ::close(fd_);
}

void PositionalFile::read(uint64_t offset, size_t bytes, void* dst) const {
  if (offset > size_ || bytes > size_ - offset)
    throw IoError(path_ + ": read of " + std::to_string(bytes) + " bytes at " + std::to_string(offset) +
                  " runs past the end (" + std::to_string(size_) + " bytes)");
  char* p = static_cast<char*>(dst);
  while (bytes) {
    const ssize_t r = ::pread(fd_, p, bytes, off_t(offset));
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0)
      throw IoError(path_ + ": read failed at byte " + std::to_string(offset) + " (" +
                    (r < 0 ? std::strerror(errno) : "file shrank while reading") + ")");
    p += r;
    bytes -= size_t(r);
    offset += uint64_t(r);
  }
}

}  // namespace st::io
