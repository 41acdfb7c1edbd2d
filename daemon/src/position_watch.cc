#include "position_watch.h"

#include <cstdio>

namespace layerscan::daemon {

void PositionWatch::step(const std::optional<Eigen::Vector3d>& reported, const Eigen::Vector3d& planned) {
  if (reported) offsets_.push_back(*reported - planned);
}

bool PositionWatch::same(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const {
  return (a - b).cwiseAbs().maxCoeff() <= 2.0 * tolerance_mm_;
}

std::optional<std::string> PositionWatch::end_block(const ScanLayer& layer) {
  if (offsets_.empty()) return std::nullopt;  // nothing readable: says nothing either way
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& offset : offsets_) mean += offset;
  mean /= static_cast<double>(offsets_.size());
  bool consistent = mean.cwiseAbs().maxCoeff() > tolerance_mm_;
  for (const Eigen::Vector3d& offset : offsets_) consistent = consistent && same(offset, mean);
  offsets_.clear();
  if (!consistent) {
    last_.reset();
    if (mean.cwiseAbs().maxCoeff() <= tolerance_mm_) reported_.reset();  // on the plan again
    return std::nullopt;
  }
  std::optional<std::string> alert;
  if (last_ && same(last_->offset_mm, mean) && !(reported_ && same(*reported_, mean))) {
    const auto signed_mm = [](double value) {
      char text[32];
      std::snprintf(text, sizeof text, "%+.2f", value);
      return std::string(text);
    };
    alert = "position error: at every step of the scans of " + last_->layer.label() + " and " + layer.label() +
            " the head read (" + signed_mm(mean.x()) + ", " + signed_mm(mean.y()) + ", " + signed_mm(mean.z()) +
            ") mm off the plan (M114): the printer's coordinates no longer match the file's (an "
            "origin or offset moved where the job cannot see it, e.g. G92 or M206 from a host macro, or the "
            "position was reset); its scans are refused until the head reads where the plan says";
    reported_ = mean;
  }
  last_ = Offset{layer, mean};
  return alert;
}

}  // namespace layerscan::daemon
