// Large buffers written once: backed by transparent huge pages where the kernel allows.
#pragma once
#include <sys/mman.h>

#include <cstddef>
#include <cstdint>

namespace st {

/// Asks the kernel (Linux) to back the 2 MiB-aligned interior of [data, data + bytes) with
/// transparent huge pages, for a large buffer about to be written for the first time: one
/// page fault per 2 MiB instead of one per 4 KiB page (a dense actor's 548 MB basis is 134k
/// faults, over a second in a virtual machine). Best effort (the system's THP setting
/// decides); nothing below 8 MiB. The contents are untouched.
inline void adviseHugePages(void* data, size_t bytes) {
#ifdef MADV_HUGEPAGE
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  if (bytes < 4 * kHuge) return;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(data) + kHuge - 1) & ~(kHuge - 1),
                  end = (reinterpret_cast<uintptr_t>(data) + bytes) & ~(kHuge - 1);
  if (end > begin) ::madvise(reinterpret_cast<void*>(begin), size_t(end - begin), MADV_HUGEPAGE);
#else
  (void)data;
  (void)bytes;
#endif
}

}  // namespace st
