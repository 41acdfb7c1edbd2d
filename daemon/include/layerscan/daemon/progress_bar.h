// A one-line progress bar on stderr, drawn only when stderr is a terminal (logs and CI stay clean).
#pragma once

#include <cstddef>
#include <string>

namespace layerscan::daemon {

class ProgressBar {
 public:
  explicit ProgressBar(std::string label);
  ~ProgressBar();
  ProgressBar(const ProgressBar&) = delete;
  ProgressBar& operator=(const ProgressBar&) = delete;

  void update(std::size_t done, std::size_t total);
  void finish();  // ends the line (idempotent)

 private:
  std::string label_;
  bool enabled_;
  bool drawn_ = false;
  int last_permille_ = -1;
};

}  // namespace layerscan::daemon
