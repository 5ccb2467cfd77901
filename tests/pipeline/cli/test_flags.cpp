// The command line's flag table (pipeline/cli/flags.h): parsing, values bound to an
// options struct, and every command's help defaults against its struct's defaults.
#include "pipeline/cli/flags.h"

#include <gtest/gtest.h>

#include <cstdlib>
#include <regex>
#include <string>
#include <vector>

#include "tests/common/temp_dir.h"

namespace st::cli {
namespace {

struct Options {
  long count = 3;
  double rate = 0.5;
  uint64_t seed = 0;
  std::string name = "first";
  bool loud = false;
};

Command testCommand() {
  Command c;
  c.name = "test";
  c.flags = {Flag{"--count", "N", "how many (default 3)"}.to(&Options::count),
             Flag{"--rate", "R", "how fast (default 0.5)"}.to(&Options::rate),
             Flag{"--seed", "S", "seed (default 0)"}.to(&Options::seed),
             Flag{"--name", "TEXT", "what (default first)"}.to(&Options::name),
             Flag{"--loud", "", "say more"}.to(&Options::loud),
             {"--other", "X", "read by the command itself"}};
  return c;
}

Args parse(const Command& c, std::vector<std::string> words) {
  std::vector<char*> argv;
  for (std::string& w : words) argv.push_back(w.data());
  bool help = false;
  return parseArgs(c, int(argv.size()), argv.data(), 0, help);
}

TEST(Flags, BoundFlagsSetTheirMembersByTypeAndTheOthersKeepTheirDefaults) {
  const Command c = testCommand();
  Options o;
  parse(c, {"--count", "12", "--loud", "--name=second", "--other", "7"}).into(o);
  EXPECT_EQ(o.count, 12);
  EXPECT_TRUE(o.loud);
  EXPECT_EQ(o.name, "second");
  EXPECT_EQ(o.rate, 0.5);  // not given
  EXPECT_EQ(o.seed, 0u);
  parse(c, {"--rate", "2.5e-3", "--seed", "9"}).into(o);
  EXPECT_EQ(o.rate, 2.5e-3);
  EXPECT_EQ(o.seed, 9u);
  EXPECT_EQ(o.count, 12);  // kept from before: into() only writes what was given
  // an unbound flag is the command's to read
  const Args a = parse(c, {"--other", "7"});
  EXPECT_EQ(get(a, "--other"), "7");
}

struct Extra {
  long more = 1;
};

TEST(Flags, AGivenFlagWhoseOptionsWereNeverReadIsNamed) {
  Command c = testCommand();
  c.flags.push_back(Flag{"--more", "N", "read into another struct"}.to(&Extra::more));
  Options o;
  Extra x;
  // what is given is read: nothing to report
  const Args a = parse(c, {"--count", "2", "--other", "7"});
  EXPECT_EQ(unreadFlag(a), "--count");  // before into()
  a.into(o);
  EXPECT_EQ(unreadFlag(a), "");
  // a flag bound to a struct the command never reads would be silently ignored
  const Args b = parse(c, {"--count", "2", "--more", "5"});
  b.into(o);
  EXPECT_EQ(unreadFlag(b), "--more");
  b.into(x);
  EXPECT_EQ(unreadFlag(b), "");
  EXPECT_EQ(x.more, 5);
  // bound flags that were not given do not count
  const Args d = parse(c, {"--name", "n"});
  d.into(o);
  EXPECT_EQ(unreadFlag(d), "");
}

TEST(Flags, ARangeIsCheckedWithTheValueAndNamesFlagAndValue) {
  Command c;
  c.name = "test";
  c.flags = {Flag{"--count", "N", "how many"}.to(&Options::count).atLeast(1),
             Flag{"--rate", "R", "how fast"}.to(&Options::rate).above(0),
             Flag{"--seed", "S", "seed"}.to(&Options::seed).atLeast(0)};
  Options o;
  parse(c, {"--count", "1", "--rate", "1e-9"}).into(o);
  EXPECT_EQ(o.count, 1);
  EXPECT_EQ(o.rate, 1e-9);
  auto message = [&](std::vector<std::string> words) {
    try {
      Options p;
      parse(c, std::move(words)).into(p);
    } catch (const UsageError& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_EQ(message({"--count", "0"}), "--count must be at least 1, not '0'");
  EXPECT_EQ(message({"--rate", "0"}), "--rate must be positive, not '0'");
  EXPECT_EQ(message({"--rate", "inf"}), "--rate must be positive, not 'inf'");
  EXPECT_EQ(message({"--rate", "nan"}), "--rate must be positive, not 'nan'");
  EXPECT_NE(message({"--count", "x"}).find("--count"), std::string::npos);  // not a number: the parser's error
  Range nonNegative{0, false};
  EXPECT_NO_THROW(checkRange("--w", "0", nonNegative));
  EXPECT_THROW(checkRange("--w", "-1e-300", nonNegative), UsageError);
}

TEST(Flags, ABoundValueThatDoesNotParseNamesTheFlag) {
  const Command c = testCommand();
  Options o;
  test::expectThrowContaining<UsageError>([&] { parse(c, {"--count", "1.5"}).into(o); },
                                          "--count: not an integer: '1.5'");
  test::expectThrowContaining<UsageError>([&] { parse(c, {"--rate", "fast"}).into(o); },
                                          "--rate: not a number: 'fast'");
  test::expectThrowContaining<UsageError>([&] { parse(c, {"--seed", "-1"}).into(o); },
                                          "--seed must be non-negative");
  test::expectThrowContaining<UsageError>([&] { parse(c, {"--loud=1"}).into(o); }, "--loud takes no value");
  test::expectThrowContaining<UsageError>([&] { parse(c, {"--count", "1", "--count", "2"}); },
                                          "--count given twice");
}

TEST(Flags, DefaultValuesAreTheStructsAsShortestText) {
  const Command c = testCommand();
  EXPECT_EQ(c.flags[0].binding.defaultValue(), "3");
  EXPECT_EQ(c.flags[1].binding.defaultValue(), "0.5");
  EXPECT_EQ(c.flags[2].binding.defaultValue(), "0");
  EXPECT_EQ(c.flags[3].binding.defaultValue(), "first");
  EXPECT_EQ(c.flags[4].binding.defaultValue(), "");
  EXPECT_EQ(valueText(3e-4), "0.0003");
  EXPECT_EQ(valueText(0.1), "0.1");
  EXPECT_EQ(valueText(1.0 / 3), "0.3333333333333333");
  EXPECT_FALSE(c.flags[5].binding.options);
}

// Every help text that gives a number as the default ("(default 256)", "(default 3e-4; ...)")
// names the default of the member the flag is bound to: the help and the code cannot drift.
TEST(Flags, EveryCommandsHelpDefaultsAreItsOptionsDefaults) {
  const std::regex number(R"(\(default (-?[0-9][0-9.e+-]*)[;,)])");
  size_t checked = 0;
  for (const Command& c : commands())
    for (const Flag& f : c.flags) {
      std::smatch m;
      if (!f.binding.options || !std::regex_search(f.help, m, number)) continue;
      const double help = std::strtod(m[1].str().c_str(), nullptr);
      const double code = std::strtod(f.binding.defaultValue().c_str(), nullptr);
      EXPECT_EQ(help, code) << c.name << " " << f.name << ": the help says " << m[1] << ", the options struct "
                            << f.binding.defaultValue();
      ++checked;
    }
  EXPECT_GT(checked, 60u);
}

}  // namespace
}  // namespace st::cli
