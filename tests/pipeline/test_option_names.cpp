// The front ends' names of the library's options (pipeline/option_names.h).
#include "pipeline/option_names.h"

#include <gtest/gtest.h>

namespace st::pipeline {
namespace {

TEST(OptionNames, KebabCaseUnlessRenamed) {
  EXPECT_EQ(optionName("steps"), "steps");
  EXPECT_EQ(optionName("perSubject"), "per-subject");
  EXPECT_EQ(optionName("encoderSamples"), "encoder-samples");
  EXPECT_EQ(optionName("learningRate"), "lr");
  EXPECT_EQ(optionName("memoryLimitMiB"), "memory-limit");
}

TEST(OptionNames, ParameterErrorsInTheCommandLinesAndPythonsWords) {
  const ParameterError e("train: {learningRate} must be positive and {encoderSamples} at least 1");
  EXPECT_EQ(renderOptions(e, "--", '-'), "train: --lr must be positive and --encoder-samples at least 1");
  EXPECT_EQ(renderOptions(e, "", '_'), "train: lr must be positive and encoder_samples at least 1");
  EXPECT_EQ(renderOptions(e, "--", '-', {{"encoderSamples", "--samples"}}),
            "train: --lr must be positive and --samples at least 1");
}

}  // namespace
}  // namespace st::pipeline
