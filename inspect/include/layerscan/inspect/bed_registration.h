// Drift compensation: the head/bed relation changes between a reference scan and a later scan (the shared
// data shows an apparent -2 to -3 mm that grows along the scan). Each frame's reference line is re-registered
// on the rows that see the bare bed: a robust offset (optionally a tilt along the rows) of the displacement.
//
// Heights displace the line towards smaller columns, so with displacement = reference - measured the bed is
// the lowest well-populated cluster of displacements in a frame; everything printed lies above it.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include "layerscan/inspect/scanner_profile.h"

namespace layerscan::inspect {

struct BedRegistration {
  enum class Source {
    kMeasured,      // from this frame's own bed rows
    kInterpolated,  // the frame saw too little bed (or an implausible jump): from neighbouring frames
    kDisabled,      // drift compensation is off: offset 0
    kUnavailable    // no frame of the scan saw enough bed: offset 0, reported as a warning
  };
  Source source = Source::kDisabled;
  double offset_px = 0.0;        // displacement of the bare bed in this frame
  double tilt_px_per_row = 0.0;  // with DriftOptions::fit_tilt
  int bed_rows = 0;              // rows used for the estimate
  double residual_px = 0.0;      // robust spread of the bed rows about the fit

  // Displacement of the bed at `row` (offset + tilt * (row - centre_row)).
  double bed_displacement_px(int row, int centre_row) const { return offset_px + tilt_px_per_row * (row - centre_row); }
};

std::string to_string(BedRegistration::Source source);

// One frame: `displacement_px` has one entry per image row (nullopt where either line is missing).
// Returns Source::kMeasured when enough bed rows were found, else Source::kUnavailable (the caller interpolates).
BedRegistration register_frame_on_bed(const std::vector<std::optional<double>>& displacement_px,
                                      const DriftOptions& options);

// All frames of a scan, in step order: per-frame estimates, then frames whose estimate jumps away from its
// neighbours' trend by more than `max_jump_px` (a frame filled by an object top, say) and frames without
// enough bed are interpolated from the nearest measured frames.
std::vector<BedRegistration> register_scan_on_bed(
    const std::vector<std::vector<std::optional<double>>>& displacement_px_per_frame, const DriftOptions& options,
    double max_jump_px = 2.0);

}  // namespace layerscan::inspect
