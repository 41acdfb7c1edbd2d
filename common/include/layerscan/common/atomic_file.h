// Atomic output: every file layerscan writes goes to a temporary sibling first and is renamed into place,
// so a crash or an error never leaves a half-written file behind and never destroys the previous version.
#pragma once

#include <filesystem>
#include <functional>
#include <string_view>

namespace layerscan {

// Writes `content` to `path` atomically (temp file in the same directory, fsync, rename). Throws FileError.
void write_file_atomically(const std::filesystem::path& path, std::string_view content);

// Calls `write_to(temp_path)` to produce the file (for writers that want a path, such as cv::imwrite), then
// renames the temp file onto `path`. The temp file keeps `path`'s extension so format detection still works.
// If `write_to` throws or returns false, the temp file is removed and FileError is thrown.
void write_file_atomically_via(const std::filesystem::path& path,
                               const std::function<bool(const std::filesystem::path& temp_path)>& write_to);

// Reads a whole file; throws FileError naming the file when it cannot.
std::string read_file(const std::filesystem::path& path);

}  // namespace layerscan
