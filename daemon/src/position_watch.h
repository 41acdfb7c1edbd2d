// Refused snapshots that say the printer's frame moved, not that a scan was unlucky.
//
// A snapshot is refused when M114 puts the head off the plan (position_problem). One such block is noise or a
// glitch; two scanned blocks in a row with every step off by the same offset mean the firmware's coordinates no
// longer match the file's: an origin moved where the job cannot see it (G92 or M206 in a host macro, a workspace
// offset) or the firmware's position was reset. Marlin's M114 reports the commanded position, so lost steps of an
// open-loop stepper do not show here (its Count is counted from the step pulses sent: stepper.cpp); the scans see
// those as a layer shift. The job reports the offset as a position error and treats it as a defect (its on_defect
// policy), rather than finishing with layers quietly unscanned.
#pragma once

#include <Eigen/Core>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/common/scan_layer.h"

namespace layerscan::daemon {

class PositionWatch {
 public:
  explicit PositionWatch(double tolerance_mm) : tolerance_mm_(tolerance_mm) {}
  // One snapshot step of the block under way: where M114 put the head (none: unreadable) and the plan.
  void step(const std::optional<Eigen::Vector3d>& reported, const Eigen::Vector3d& planned);
  // The block of `layer` has ended. The position error, once per offset, when this block and the last one with
  // readable steps both had every step off the plan by one offset (within the tolerance, the same in both).
  std::optional<std::string> end_block(const ScanLayer& layer);

 private:
  struct Offset {
    ScanLayer layer;
    Eigen::Vector3d offset_mm;
  };
  bool same(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const;

  double tolerance_mm_;
  std::vector<Eigen::Vector3d> offsets_;     // this block's readable steps: reported - planned
  std::optional<Offset> last_;               // the last block with readable steps, when all were off by one offset
  std::optional<Eigen::Vector3d> reported_;  // the offset last reported
};

}  // namespace layerscan::daemon
