// Internal invariants: conditions the code itself guarantees (a caller's contract, a result's shape). A failed
// check is a bug in layerscan, not bad input, so it is not a layerscan::Error: the command line reports it as an
// internal error (exit status 2) with the file and line of the check. Bad input keeps its Error types
// (error.h), with messages that name the file and field.
//
//   LAYERSCAN_CHECK(grid.cell_mm > 0, "grid lattice: cell_mm must be > 0");
#pragma once

#include <stdexcept>
#include <string>

namespace layerscan {

class InternalError : public std::logic_error {
 public:
  using std::logic_error::logic_error;
};

[[noreturn]] void fail_check(const char* condition, const std::string& message, const char* file, int line);

}  // namespace layerscan

#define LAYERSCAN_CHECK(condition, message)                                               \
  do {                                                                                    \
    if (!(condition)) ::layerscan::fail_check(#condition, (message), __FILE__, __LINE__); \
  } while (false)
