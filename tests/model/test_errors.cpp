// model/errors.h: ParameterError's {name} rendering.
#include <gtest/gtest.h>

#include <string>

#include "model/errors.h"

namespace st {
namespace {

TEST(ParameterError, WhatShowsTheMembersAndAFrontEndRendersItsOwnNames) {
  const ParameterError e("{perSubject} must be at least 1 with {count} " + std::to_string(3));
  EXPECT_EQ(std::string(e.what()), "perSubject must be at least 1 with count 3");
  EXPECT_EQ(e.text(), "{perSubject} must be at least 1 with {count} 3");
  const std::string cli =
      ParameterError::render(e.text(), [](const std::string& m) { return "--" + m + "!"; });
  EXPECT_EQ(cli, "--perSubject! must be at least 1 with --count! 3");
  // a ParameterError is a ValueError: code that catches those still does
  EXPECT_THROW(throw ParameterError("{x}"), ValueError);
}

TEST(ParameterError, OnlyBracedWordsAreNames) {
  auto upper = [](const std::string& m) { return "<" + m + ">"; };
  EXPECT_EQ(ParameterError::render("{} {a b} {x1} {unclosed", upper), "{} {a b} <x1> {unclosed");
  EXPECT_EQ(ParameterError::render("json {\"k\": 1} and {k}", upper), "json {\"k\": 1} and <k>");
  EXPECT_EQ(ParameterError("a {b}c}").what(), std::string("a bc}"));
}

}  // namespace
}  // namespace st
