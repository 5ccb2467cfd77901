// What the run* functions of commands.cpp and app_commands.cpp share: option
// values turned into engine types.
#pragma once
#include <string>
#include <vector>

#include "model/network.h"

namespace st::pipeline {

/// --chunk and --memory-budget checked and turned into engine options (ValueError when out of range).
ChunkOptions chunkOptions(long chunk, double budgetMiB = 512);

/// One code per vertex ({"codes": {"0": [...], ..., "N-1": [...]}}, as fit --per-vertex writes them): a table of
/// `points` rows, vertex i taking row i. ShapeError when there are fewer codes, ValueError when one is missing,
/// both naming the file.
DecoderCodes<float> readPerVertexCodes(const std::string& path, int codeSize, Index points);

/// "a,b,c" -> {"a", "b", "c"} (a file list option).
std::vector<std::string> commaList(const std::string& text);

}  // namespace st::pipeline
