// shape-transformer: the command-line tool. Finds the command, parses its flags
// (flags.h), checks its outputs, runs it, and turns errors into one line and
// exit status 2. The commands and their flags: group_*.cpp.
#include <tbb/global_control.h>

#include <cstdio>
#include <memory>
#include <string>
#include <vector>

#include "model/errors.h"
#include "pipeline/cli/flags.h"
#include "pipeline/train/distributed.h"
#include "pipeline/version.h"

namespace {

using namespace st;

/// Set when the error is one every rank meets alike (the command line): the ranks then
/// end together, rank 0 printing it, instead of aborting the job.
bool gSameOnEveryRank = false;

int runMain(int argc, char** argv) {
  const std::vector<cli::Command> cs = cli::commands();
  const std::string first = argc >= 2 ? argv[1] : "";
  if (argc >= 3 && first == "help" && std::string(argv[2]) == "--markdown") {
    std::fputs(cli::markdown(cs).c_str(), stdout);
    return 0;
  }
  if (argc < 2 || first == "--help" || first == "-h" || first == "help") {
    cli::printMainHelp(cs);
    return argc < 2 ? 2 : 0;
  }
  if (first == "--version") {
    std::printf("shape-transformer %s\n", pipeline::version());
    return 0;
  }
  std::string name = first;
  int at = 2;  // the first option's index
  if ((name == "synth" || name == "baseline") && argc >= 3 && argv[2][0] != '-') {
    name += std::string(" ") + argv[2];
    at = 3;
  }
  const cli::Command* cmd = nullptr;
  for (const cli::Command& c : cs)
    if (c.name == name) cmd = &c;
  if (!cmd) {
    std::fprintf(stderr, "shape-transformer: error: unknown command '%s' (see shape-transformer --help)\n",
                 name.c_str());
    return 2;
  }
  const std::string who = "shape-transformer " + pipeline::dist::rankPrefix() + name;
  try {
    if (pipeline::dist::size() > 1 && name != "train" && name != "decode-batch" && name != "sample" &&
        name != "interpolate")
      throw cli::UsageError(
          "runs in one process: under mpirun only train, decode-batch, sample and interpolate "
          "share their work between ranks");
    bool help = false;
    const cli::Args args = cli::parseArgs(*cmd, argc, argv, at, help);
    if (help) {
      cli::printHelp(*cmd);
      return 0;
    }
    std::unique_ptr<tbb::global_control> threads;
    if (args.count("--threads")) {
      const long n = cli::toLong(args, "--threads", 0);
      if (n < 1 || n > 4096) throw cli::UsageError("--threads must be in 1..4096");
      threads = std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism, size_t(n));
    }
    // under mpirun, train's outputs are rank 0's (the other ranks' nodes need not have the folders)
    if (pipeline::dist::rank() == 0 || name != "train") cli::checkOutputs(*cmd, args);
    cmd->run(args);
    if (const std::string f = cli::unreadFlag(args); !f.empty()) {  // a flag table bug, caught by the tests
      std::fprintf(stderr, "%s: internal error: %s was given but its options were never read\n", who.c_str(),
                   f.c_str());
      return 1;
    }
    return 0;
  } catch (const cli::Interrupted&) {
    return 130;
  } catch (const cli::UsageError& e) {
    gSameOnEveryRank = true;
    if (pipeline::dist::rank() == 0) std::fprintf(stderr, "shape-transformer %s: error: %s\n", name.c_str(), e.what());
    return 2;
  } catch (const st::ParameterError& e) {
    std::fprintf(stderr, "%s: error: %s\n", who.c_str(), cli::renderParameterError(*cmd, e).c_str());
    return 2;
  } catch (const st::Error& e) {
    std::fprintf(stderr, "%s: error: %s\n", who.c_str(), e.what());
    return 2;
  } catch (const std::bad_alloc&) {
    std::fprintf(stderr, "%s: error: out of memory\n", who.c_str());
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: internal error: %s\n", who.c_str(), e.what());
    return 1;
  }
}

}  // namespace

// Under an MPI launcher (docs/CLUSTER.md): MPI is started before the command and
// finished after it. An error on any rank ends every rank of the job (MPI_Abort):
// the others would otherwise wait for it in the next collective.
int main(int argc, char** argv) {
  try {
    st::pipeline::dist::init(&argc, &argv);
  } catch (const st::Error& e) {
    std::fprintf(stderr, "shape-transformer: error: %s\n", e.what());
    return 2;
  }
  const int code = runMain(argc, argv);
  if (code != 0 && code != 130 && !gSameOnEveryRank && st::pipeline::dist::size() > 1) st::pipeline::dist::abort(code);
  st::pipeline::dist::finalize();
  return code;
}
