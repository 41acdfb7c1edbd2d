// A fresh folder under the system temp directory, removed with its content when the object goes away.
#pragma once

#include <filesystem>
#include <string>

namespace layerscan::testing {

class TempFolder {
 public:
  explicit TempFolder(const std::string& prefix = "layerscan-test");
  ~TempFolder();
  TempFolder(const TempFolder&) = delete;
  TempFolder& operator=(const TempFolder&) = delete;

  const std::filesystem::path& path() const { return path_; }
  std::filesystem::path operator/(const std::string& name) const { return path_ / name; }

 private:
  std::filesystem::path path_;
};

// The shared data folder (../shared/data from the source tree), or empty when it is absent.
std::filesystem::path shared_data_dir();

// The path as one single-quoted shell word.
std::string shell_quoted(const std::filesystem::path& path);

// Runs a shell command, capturing stdout+stderr; returns the exit status.
int run_command(const std::string& command, std::string& output);

}  // namespace layerscan::testing
