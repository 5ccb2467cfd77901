// Running across processes with MPI (`mpirun -np N shape-transformer train ...`).
//
// The binary is the same with or without an MPI launcher: MPI is initialised only
// when the environment says that a launcher started the process (Open MPI's
// OMPI_COMM_WORLD_SIZE, PMIx's PMIX_RANK, MPICH/Hydra's PMI_RANK, srun's
// PMI_RANK/PMIX_RANK). Otherwise, and in a build without MPI, this is one
// process of rank 0 of 1 and every call below is a local no-op.
//
// Threads: MPI_THREAD_SERIALIZED. The collectives are called from the main
// thread before and after a flow graph, and inside it only from its serial
// trainer node, so never by two threads at once.
//
// The collectives here are the few that training and batch decoding need, each
// with a fixed order of arithmetic, so that a result does not depend on the rank
// count (see sumInGroupOrder).
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace st::pipeline::dist {

/// Whether a launcher (mpirun, srun) started this process, from its environment.
bool launched();
/// The launcher's rank count from the environment (1 when not launched).
int launchedSize();
/// MPI_Init_thread when launched and built with MPI (idempotent). A process that a launcher
/// started as one of several ranks in a build without MPI throws: it would otherwise run as
/// an independent single process and write the same outputs as its siblings.
void init(int* argc, char*** argv);
/// MPI_Finalize when init started MPI.
void finalize();
/// Whether MPI was initialised (also for a single rank under mpirun).
bool initialised();
int rank();  ///< 0 without MPI
int size();  ///< 1 without MPI
/// Whether this build can run across ranks.
bool available();
/// Ends every rank of the job (MPI_Abort) with `code`; std::exit(code) without MPI.
[[noreturn]] void abort(int code);

/// The range [begin, end) of `n` items, split in consecutive runs by rank: rank r takes
/// [r n / N, (r + 1) n / N).
struct Share {
  size_t begin = 0, end = 0;
};
Share shareOf(size_t n, int rank, int ranks);
inline Share myShare(size_t n) { return shareOf(n, rank(), size()); }
/// The size of every rank's share of `n` items, in rank order.
std::vector<long> shareSizes(size_t n);

/// Every rank's value, in rank order.
std::vector<uint64_t> allgather(uint64_t value);
/// The bitwise OR over the ranks.
uint32_t anyBits(uint32_t bits);
/// The concatenation, in rank order, of every rank's `mine` (of any lengths).
std::vector<double> allgatherv(const std::vector<double>& mine);
std::vector<float> allgatherv(const std::vector<float>& mine);
void barrier();

/// The sum over a step's gradient groups g0 + g1 + ... + g(G-1), element by element
/// and always in group order (((g0 + g1) + g2) + ...), the same on every rank. This
/// rank holds the consecutive groups `mine` (each `count` floats), the ranks hold
/// consecutive runs of groups in rank order, `groupsOf[r]` of them on rank r.
/// The parameters are split into one slice per rank; every rank sends each of its
/// groups' slice s to rank s (one nonblocking message per group and rank, straight
/// from the group's buffer), rank s folds its slice over all G groups in order, and
/// the folded slices are gathered on every rank (MPI_Allgatherv). Because every
/// element is folded in the same order whatever the split, the sum is bit for bit
/// that of one process folding the G groups. Sends (G_r + 1) (N - 1) / N x count
/// floats from rank r (G_r: its groups), against 2 (N - 1) / N x count for a ring
/// allreduce, whose order of additions depends on N.
void sumInGroupOrder(const std::vector<const float*>& mine, size_t count, const std::vector<long>& groupsOf,
                     float* out);
/// One process's fold of its gradient groups over elements [begin, end): out[i] =
/// ((groups[0][i] + groups[1][i]) + ...) + groups[G-1][i], the order sumInGroupOrder
/// keeps. Returns whether every sum is finite. The loop vectorises: the finite test is
/// on the exponent's bits (a std::isfinite in a short-circuit chain kept it scalar), and
/// 1 to 8 groups have loops of their own (over a run-time group count the compiler kept
/// it scalar too; more groups are added a run of elements at a time).
bool addGroupsInOrder(const std::vector<const float*>& groups, size_t begin, size_t end, float* out);
/// Whether data[begin, end) holds no infinity or NaN (the same test).
bool allFinite(const float* data, size_t begin, size_t end);
/// The first half of sumInGroupOrder: this rank's slice of the sum (returned) written into
/// `out` at its place; the rest of `out` is left as it was.
Share foldInGroupOrder(const std::vector<const float*>& mine, size_t count, const std::vector<long>& groupsOf,
                       float* out);
/// The second half: every rank's slice of `data` (count floats) from that rank, in place.
void allgatherSlices(float* data, size_t count);


/// "rank R: " under mpirun with several ranks, else empty (error message prefix).
std::string rankPrefix();

}  // namespace st::pipeline::dist
