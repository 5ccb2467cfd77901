// PNG images (8-bit RGB), for pictures people look at: error-map renders.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace st::io {

/// rgb: width x height x 3 bytes, row 0 at the top. Written atomically; `text`
/// goes into tEXt chunks (e.g. the colour scale). ValueError for a size mismatch.
void writePng(const std::string& path, int width, int height, const std::vector<uint8_t>& rgb,
              const std::vector<std::pair<std::string, std::string>>& text = {});

}  // namespace st::io
