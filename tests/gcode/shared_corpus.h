// The shared slicer corpus (../shared/data/gcode), read in place; tests skip with a message when it is absent.
#pragma once

#include <algorithm>
#include <filesystem>
#include <string>
#include <vector>

namespace layerscan::gcode::testing {

inline std::filesystem::path corpus_directory() { return std::filesystem::path(LAYERSCAN_SHARED_DATA_DIR) / "gcode"; }

// Sorted paths of the corpus files; empty (and a WARN printed by the caller) when the data is absent.
inline std::vector<std::filesystem::path> corpus_files() {
  std::vector<std::filesystem::path> files;
  std::error_code error;
  if (!std::filesystem::is_directory(corpus_directory(), error)) return files;
  for (const auto& entry : std::filesystem::directory_iterator(corpus_directory(), error)) {
    if (entry.path().extension() == ".gcode") files.push_back(entry.path());
  }
  std::sort(files.begin(), files.end());
  return files;
}

}  // namespace layerscan::gcode::testing
