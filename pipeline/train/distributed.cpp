#include "pipeline/train/distributed.h"

#include <algorithm>
#include <bit>
#include <iterator>
#include <cstdlib>
#include <cstring>
#include <limits>

#include "model/errors.h"

#ifdef ST_HAVE_MPI
#include <mpi.h>
#endif

namespace st::pipeline::dist {

namespace {

const char* envOf(const char* name) {
  const char* v = std::getenv(name);
  return v && *v ? v : nullptr;
}

#ifdef ST_HAVE_MPI
bool gStarted = false;  // this process called MPI_Init_thread
int gRank = 0, gSize = 1;

void check(int rc, const char* what) {
  if (rc == MPI_SUCCESS) return;
  char text[MPI_MAX_ERROR_STRING];
  int len = 0;
  MPI_Error_string(rc, text, &len);
  throw IoError(std::string("MPI: ") + what + " failed: " + std::string(text, size_t(len)));
}

int asCount(size_t n, const char* what) {
  if (n > size_t(std::numeric_limits<int>::max()))
    throw ValueError(std::string("MPI: ") + what + ": more than 2^31 elements in one message");
  return int(n);
}
#endif

}  // namespace

bool launched() {
  return envOf("OMPI_COMM_WORLD_SIZE") || envOf("PMIX_RANK") || envOf("PMI_RANK") || envOf("PMI_SIZE");
}

int launchedSize() {
  for (const char* name : {"OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_NTASKS"})
    if (const char* v = envOf(name)) {
      const long n = std::strtol(v, nullptr, 10);
      if (n >= 1) return int(n);
    }
  return 1;
}

bool available() {
#ifdef ST_HAVE_MPI
  return true;
#else
  return false;
#endif
}

void init(int* argc, char*** argv) {
#ifdef ST_HAVE_MPI
  if (gStarted || !launched()) return;
  int provided = 0;
  check(MPI_Init_thread(argc, argv, MPI_THREAD_SERIALIZED, &provided), "MPI_Init_thread");
  gStarted = true;
  MPI_Comm_set_errhandler(MPI_COMM_WORLD, MPI_ERRORS_RETURN);
  MPI_Comm_rank(MPI_COMM_WORLD, &gRank);
  MPI_Comm_size(MPI_COMM_WORLD, &gSize);
  if (provided < MPI_THREAD_SERIALIZED)
    throw IoError("MPI: the library gives thread level " + std::to_string(provided) +
                  ", below MPI_THREAD_SERIALIZED, which training needs");
#else
  (void)argc;
  (void)argv;
  if (launched() && launchedSize() > 1)
    throw ValueError("started by an MPI launcher as one of " + std::to_string(launchedSize()) +
                     " ranks, but this build has no MPI (install libopenmpi-dev and rebuild)");
#endif
}

void finalize() {
#ifdef ST_HAVE_MPI
  if (!gStarted) return;
  int done = 0;
  MPI_Finalized(&done);
  if (!done) MPI_Finalize();
  gStarted = false;
  gRank = 0;
  gSize = 1;
#endif
}

bool initialised() {
#ifdef ST_HAVE_MPI
  return gStarted;
#else
  return false;
#endif
}

int rank() {
#ifdef ST_HAVE_MPI
  return gRank;
#else
  return 0;
#endif
}

int size() {
#ifdef ST_HAVE_MPI
  return gSize;
#else
  return 1;
#endif
}

void abort(int code) {
#ifdef ST_HAVE_MPI
  if (gStarted && gSize > 1) {
    std::fflush(stderr);
    MPI_Abort(MPI_COMM_WORLD, code);
  }
#endif
  std::exit(code);
}

std::vector<uint64_t> allgather(uint64_t value) {
  std::vector<uint64_t> all(size_t(size()), value);
#ifdef ST_HAVE_MPI
  if (gSize > 1)
    check(MPI_Allgather(&value, 1, MPI_UINT64_T, all.data(), 1, MPI_UINT64_T, MPI_COMM_WORLD), "MPI_Allgather");
#endif
  return all;
}

uint32_t anyBits(uint32_t bits) {
  uint32_t out = bits;
#ifdef ST_HAVE_MPI
  if (gSize > 1) check(MPI_Allreduce(&bits, &out, 1, MPI_UINT32_T, MPI_BOR, MPI_COMM_WORLD), "MPI_Allreduce");
#endif
  return out;
}

namespace {

template <class T>
std::vector<T> gatherAll(const std::vector<T>& mine) {
#ifdef ST_HAVE_MPI
  if (gSize > 1) {
    const MPI_Datatype type = sizeof(T) == 8 ? MPI_DOUBLE : MPI_FLOAT;
    const int n = asCount(mine.size(), "allgatherv");
    std::vector<int> counts(static_cast<size_t>(gSize)), displs(static_cast<size_t>(gSize));
    check(MPI_Allgather(&n, 1, MPI_INT, counts.data(), 1, MPI_INT, MPI_COMM_WORLD), "MPI_Allgather");
    size_t total = 0;
    for (int r = 0; r < gSize; ++r) {
      displs[size_t(r)] = asCount(total, "allgatherv");
      total += size_t(counts[size_t(r)]);
    }
    std::vector<T> all(total);
    check(MPI_Allgatherv(mine.data(), n, type, all.data(), counts.data(), displs.data(), type, MPI_COMM_WORLD),
          "MPI_Allgatherv");
    return all;
  }
#endif
  return mine;
}

}  // namespace

std::vector<double> allgatherv(const std::vector<double>& mine) { return gatherAll(mine); }
std::vector<float> allgatherv(const std::vector<float>& mine) { return gatherAll(mine); }

void barrier() {
#ifdef ST_HAVE_MPI
  if (gSize > 1) check(MPI_Barrier(MPI_COMM_WORLD), "MPI_Barrier");
#endif
}

Share shareOf(size_t n, int rank, int ranks) {
  return {n * size_t(rank) / size_t(ranks), n * size_t(rank + 1) / size_t(ranks)};
}

std::vector<long> shareSizes(size_t n) {
  std::vector<long> sizes;
  for (int r = 0; r < size(); ++r) {
    const Share s = shareOf(n, r, size());
    sizes.push_back(long(s.end - s.begin));
  }
  return sizes;
}

std::string rankPrefix() { return size() > 1 ? "rank " + std::to_string(rank()) + ": " : std::string(); }

namespace {
/// 1 where v is an infinity or a NaN (its exponent's bits all set), else 0.
inline uint32_t nonFinite(float v) { return uint32_t((std::bit_cast<uint32_t>(v) & 0x7f800000u) == 0x7f800000u); }

/// The fold for a group count known at compile time: the loop over groups unrolls and the
/// loop over elements vectorises (with a run-time count the compiler kept it scalar, 6
/// times slower, 4.8 % of the README ICT step in 4 groups).
template <size_t G>
bool addFixed(const float* const* groups, size_t begin, size_t end, float* __restrict out) {
  uint32_t bad = 0;
  for (size_t i = begin; i < end; ++i) {
    float s = groups[0][i];
    for (size_t g = 1; g < G; ++g) s += groups[g][i];
    out[i] = s;
    bad |= nonFinite(s);
  }
  return bad == 0;
}

/// Any group count: in runs of 512 elements, out = g0, then out += g1, ... (the same
/// additions in the same order), each a vectorised loop over a run that stays in cache.
bool addAny(const float* const* groups, size_t G, size_t begin, size_t end, float* __restrict out) {
  constexpr size_t kRun = 512;
  uint32_t bad = 0;
  for (size_t i0 = begin; i0 < end; i0 += kRun) {
    const size_t i1 = std::min(end, i0 + kRun);
    const float* __restrict first = groups[0];
    for (size_t i = i0; i < i1; ++i) out[i] = first[i];
    for (size_t g = 1; g < G; ++g) {
      const float* __restrict x = groups[g];
      for (size_t i = i0; i < i1; ++i) out[i] += x[i];
    }
    for (size_t i = i0; i < i1; ++i) bad |= nonFinite(out[i]);
  }
  return bad == 0;
}
}  // namespace

bool addGroupsInOrder(const std::vector<const float*>& groups, size_t begin, size_t end, float* out) {
  if (groups.empty()) throw ValueError("addGroupsInOrder: no groups");
  using Fold = bool (*)(const float* const*, size_t, size_t, float*);
  static constexpr Fold kFixed[] = {addFixed<1>, addFixed<2>, addFixed<3>, addFixed<4>,
                                    addFixed<5>, addFixed<6>, addFixed<7>, addFixed<8>};
  const size_t G = groups.size();
  return G <= std::size(kFixed) ? kFixed[G - 1](groups.data(), begin, end, out)
                                : addAny(groups.data(), G, begin, end, out);
}

bool allFinite(const float* data, size_t begin, size_t end) {
  uint32_t bad = 0;
  for (size_t i = begin; i < end; ++i) bad |= nonFinite(data[i]);
  return bad == 0;
}

Share foldInGroupOrder(const std::vector<const float*>& mine, size_t count, const std::vector<long>& groupsOf,
                       float* out) {
  const int N = size();
  if (groupsOf.size() != size_t(N) || size_t(groupsOf[size_t(rank())]) != mine.size())
    throw ValueError("foldInGroupOrder: the group counts do not match the ranks");
  long G = 0;
  for (long g : groupsOf) G += g;
  const Share own = shareOf(count, rank(), N);
  if (G == 0) {
    std::memset(out + own.begin, 0, (own.end - own.begin) * sizeof(float));
    return own;
  }
  if (N == 1) {  // the fold: out = (g0 + g1) + ...
    addGroupsInOrder(mine, 0, count, out);
    return own;
  }
#ifdef ST_HAVE_MPI
  const int me = rank();
  const size_t myLen = own.end - own.begin;
  // Rank s receives slice s of every group: one message per (group, rank), sent straight
  // from the group's buffer (no packing), tagged with the group. The receive buffer
  // persists between steps: freshly faulted-in pages cost more than the transfer.
  std::vector<long> firstOf(static_cast<size_t>(N) + 1, 0L);
  for (int s = 0; s < N; ++s) firstOf[size_t(s) + 1] = firstOf[size_t(s)] + groupsOf[size_t(s)];
  const long myFirst = firstOf[size_t(me)];
  static std::vector<float> recv;
  recv.resize(size_t(G) * myLen);
  std::vector<MPI_Request> requests;
  std::vector<const float*> from(static_cast<size_t>(G));  // my slice of each group, in group order
  for (int s = 0; s < N; ++s)
    for (long g = firstOf[size_t(s)]; g < firstOf[size_t(s) + 1]; ++g) {
      if (s == me) {
        from[size_t(g)] = mine[size_t(g - myFirst)] + own.begin;
        continue;
      }
      float* at = recv.data() + size_t(g) * myLen;
      from[size_t(g)] = at;
      requests.emplace_back();
      check(MPI_Irecv(at, asCount(myLen, "receive"), MPI_FLOAT, s, int(g), MPI_COMM_WORLD, &requests.back()),
            "MPI_Irecv");
    }
  for (int k = 1; k < N; ++k) {  // rank me + k first: every rank starts with another peer
    const int s = (me + k) % N;
    const Share sl = shareOf(count, s, N);
    for (size_t j = 0; j < mine.size(); ++j) {
      requests.emplace_back();
      check(MPI_Isend(mine[j] + sl.begin, asCount(sl.end - sl.begin, "send"), MPI_FLOAT, s, int(myFirst + long(j)),
                      MPI_COMM_WORLD, &requests.back()),
            "MPI_Isend");
    }
  }
  check(MPI_Waitall(int(requests.size()), requests.data(), MPI_STATUSES_IGNORE), "MPI_Waitall");
  // the fold of my slice over the groups in group order (my own groups' slices may alias `out`
  // only if the caller passes one of them: it does not)
  addGroupsInOrder(from, 0, myLen, out + own.begin);
  return own;
#else
  throw ValueError("foldInGroupOrder: several ranks in a build without MPI");
#endif
}

void allgatherSlices(float* data, size_t count) {
  const int N = size();
  if (N == 1) return;
#ifdef ST_HAVE_MPI
  std::vector<int> counts(static_cast<size_t>(N)), displs(static_cast<size_t>(N));
  for (int s = 0; s < N; ++s) {
    const Share sl = shareOf(count, s, N);
    counts[size_t(s)] = asCount(sl.end - sl.begin, "allgatherv");
    displs[size_t(s)] = asCount(sl.begin, "allgatherv");
  }
  check(MPI_Allgatherv(MPI_IN_PLACE, 0, MPI_FLOAT, data, counts.data(), displs.data(), MPI_FLOAT, MPI_COMM_WORLD),
        "MPI_Allgatherv");
#else
  (void)data;
  (void)count;
#endif
}

void sumInGroupOrder(const std::vector<const float*>& mine, size_t count, const std::vector<long>& groupsOf,
                     float* out) {
  foldInGroupOrder(mine, count, groupsOf, out);
  allgatherSlices(out, count);
}

}  // namespace st::pipeline::dist
