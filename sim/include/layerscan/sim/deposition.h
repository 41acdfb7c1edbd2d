// What the virtual printer leaves on its bed: a height field (the top surface of the plastic, bed mm) built
// from the firmware's planned moves, with seeded print defects. It is what the virtual scanner head looks at.
//
// The bead model (one extruding move from a to b at nozzle height z, E increasing by dE, XY length L > 0):
//  * The move carries A = dE * pi * (filament_diameter / 2)^2 / L mm^2 of plastic per mm of path (times an
//    ExtrusionFactor defect), laid in stations of at most `station_mm` that tile the path.
//  * A cell is in contact when its surface is at most `contact_gap_mm` below the nozzle. A station with a cell
//    in contact within bead_width / 2 of its path is squeezed: the nozzle presses the bead into the gap g below
//    it (g = z - surface at the cell nearest the path), so the bead is A / g wide (at most spread_factor *
//    bead_width). The cells in contact within A / (2 g) of the path rise to z (never lowered); cells beyond an
//    edge are not filled (a bead does not flow into the air). This is why a clean print's top lands exactly at
//    the layer's Z: slicers size E so that A / layer height is the line spacing (PrusaSlicer's rounded-rectangle
//    flow, Cura's rectangle), so neighbouring beads tile each layer. Lines end where the slicer ends them (no
//    round caps beyond a move's ends, except for pieces of path too short to cover a cell centre).
//  * Volume the band has no room for (over-extrusion, overlapping perimeters in a narrow wall, a line over a
//    full layer, a blob in the way), beyond half a cell row along the path (what whole cells make the band's
//    room differ from its width), first runs over the edges within reach (cells not in contact: into a hole,
//    down a wall, nearest first), then piles evenly on the bead's cells in contact, at most max_pile_mm above
//    z; the nozzle wipes off the rest (Statistics::wiped_volume_mm3).
//  * A station without contact bridges while it is within `max_bridge_mm` of extruded path after the last
//    contact (no travel in between): the strand hangs at the nozzle, its cells within bead_width / 2 rise to z
//    (the height field keeps the top, not the void below). Otherwise the bead falls (spaghetti): its volume
//    piles on the cells within bead_width / 2, whatever the nozzle height.
//  * Moves without XY motion (retract, unretract), with E decreasing (wipe), and homing moves deposit nothing.
//  * The bed is flat at 0, optionally tilted and warped (bed_tilt_mm, bed_warp_mm; both 0 by default).
//  Piles and falls conserve volume; squeezed beads conserve it to the cell discretisation (about 1 %).
//
// Defects (parse_print_defects):
//  * skip: no plastic leaves the nozzle on path inside the region while the nozzle Z is in [from_z, to_z].
//  * factor: the volume on path inside the region is scaled by `factor` in that Z range.
//  * shift: from the first move with commanded Z >= from_z on, the head's true position is commanded + shift
//    (lost steps: it stays, whatever Z does later); beads land there and head_position() reports it. With a range
//    z=A-B it fires at the first move whose commanded Z lies in [A, B] (a move to a scan height or a travel above
//    the print does not fire it). A homing move (G28) finds the true position again and clears every shift that
//    has fired.
//  * blob: once, when the nozzle first extrudes at Z >= from_z, a dome of `diameter_mm` rising `height_mm`
//    above the surface at its centre is added at centre_mm (bed coordinates).
//  * detach: when the nozzle first extrudes at Z >= from_z, everything inside the region is gone (heights back
//    to the bed); later beads there find nothing to touch and fall unless they bridge from outside.
#pragma once

#include <array>
#include <cstdint>
#include <functional>
#include <mutex>
#include <opencv2/core.hpp>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/sim/laser_scene.h"
#include "layerscan/sim/virtual_printer.h"

namespace layerscan::sim {

struct DepositionOptions {
  std::array<double, 2> bed_size_mm{220.0, 220.0};
  double cell_mm = 0.1;  // height-field resolution (<= 0.1)
  double filament_diameter_mm = 1.75;
  double bead_width_mm = 0.45;  // nominal extrusion width used to turn E into bead height
  double contact_gap_mm = 0.6;  // a surface this close below the nozzle is squeezed (about 2-3 layers)
  double max_bridge_mm = 10.0;  // extruded path a strand spans at nozzle height after its last contact
  double spread_factor = 1.2;   // a squeezed bead reaches at most spread_factor * bead_width wide
  double station_mm = 0.5;      // volume is placed per piece of path this long at most
  double max_pile_mm = 0.02;    // surplus plastic stands at most this far above the nozzle (which irons it)
  std::array<double, 2> bed_tilt_mm{0.0, 0.0};  // bed height rise across its full X and Y size
  double bed_warp_mm = 0.0;                     // bed centre above its corners (paraboloid)
  // Texture of real printed surfaces (pillowing, bead ridges, speckle), as the scanner sees it, not the truth the
  // benchmarks compare with: a smooth random relief of this robust spread over the plastic (0: none), varying over
  // surface_texture_scale_mm. The shared real staircase's flat levels read a spread of 0.046-0.061 mm.
  double surface_texture_mm = 0.0;
  double surface_texture_scale_mm = 0.6;

  std::string check() const;
  // "machine.bed_size_mm", "machine.filament_diameter_mm", "virtual_printer.deposition.{cell_mm,bead_width_mm,
  // contact_gap_mm,max_bridge_mm,spread_factor,station_mm,max_pile_mm,bed_tilt_mm,bed_warp_mm,surface_texture_mm,
  // surface_texture_scale_mm}"; errors name file and field.
  static DepositionOptions from_config(const ConfigNode& root);
};

enum class PrintDefectType { kSkippedExtrusion, kExtrusionFactor, kLayerShift, kBlob, kDetachedPart };
std::string to_string(PrintDefectType type);  // "skip", "factor", "shift", "blob", "detach"

struct PrintDefect {
  PrintDefectType type = PrintDefectType::kSkippedExtrusion;
  double from_z_mm = 0.0;  // active for extrusion at nozzle Z in [from_z_mm, to_z_mm]
  double to_z_mm = 1e9;
  std::array<double, 4> region_mm{-1e9, -1e9, 1e9, 1e9};  // xmin, ymin, xmax, ymax (bed mm) where it applies
  double factor = 1.0;                                    // ExtrusionFactor: 0.7 = 30 % under-extrusion, 1.3 = over
  std::array<double, 2> shift_mm{0, 0};   // LayerShift: the head's true position is off by this from from_z on
  std::array<double, 2> centre_mm{0, 0};  // Blob: where; DetachedPart: ignored (uses region)
  double diameter_mm = 1.0;               // Blob
  double height_mm = 1.0;                 // Blob: height above the surface

  bool in_region(double x_mm, double y_mm) const {
    return x_mm >= region_mm[0] && x_mm <= region_mm[2] && y_mm >= region_mm[1] && y_mm <= region_mm[3];
  }
};

// "skip:z=2.0-2.6,box=100/100/104/104;factor:factor=0.7,z=1-3,box=...;shift:z=3,dx=0.5,dy=0;
//  blob:z=2.4,at=110/110,d=1,h=1;detach:z=4,box=..."
// Entries are separated by ';', fields by ','. z=A-B is a range, z=A means from A on. Throws ConfigError naming
// the bad entry and field.
std::vector<PrintDefect> parse_print_defects(std::string_view spec);

class DepositionModel : public FirmwareObserver {
 public:
  explicit DepositionModel(DepositionOptions options, std::vector<PrintDefect> defects = {});

  void on_move(const PlannedMove& move) override;  // lays a bead when E increases with XY motion
  void on_reset() override;  // the firmware rebooted: the plastic stays, the head's position is the firmware's 0

  // All thread-safe (the firmware thread calls on_move while the job thread renders).
  double height_at(double x_mm, double y_mm) const;  // surface height; 0 off the part / off the bed
  cv::Mat1f heights() const;                         // copy; cell (r,c) centre = ((c+0.5)*cell, (r+0.5)*cell)
  double max_height_mm() const;
  AxesPosition head_position() const;            // TRUE nozzle position (machine coords + any LayerShift offset)
  std::array<double, 2> head_offset_mm() const;  // current LayerShift offset
  // Runs f with a surface reading the field (bilinear between cell centres) while holding the lock, for
  // rendering without copying the field. f must not call back into this model.
  void with_surface(const std::function<void(const HeightField&)>& f) const;
  const DepositionOptions& options() const;

  // Counters for reports and tests.
  struct Statistics {
    std::uint64_t moves = 0;                     // on_move calls
    std::uint64_t extruding_moves = 0;           // moves that laid plastic (or would have, for skipped ones)
    double extruded_volume_mm3 = 0.0;            // plastic that left the nozzle (after defects)
    double fallen_volume_mm3 = 0.0;              // of which fell (spaghetti)
    double wiped_volume_mm3 = 0.0;               // surplus the nozzle wiped off (no room, pile at max_pile_mm)
    std::vector<PrintDefectType> defects_fired;  // one-shot defects (shift, blob, detach) in firing order
  };
  Statistics statistics() const;

 private:
  struct Span {  // a piece of one move's path, with its defect state
    double t0, t1;
    double factor;  // 0: skipped
  };
  void deposit_locked(double ax, double ay, double bx, double by, double z, double area_mm2);
  void deposit_station_locked(double ax, double ay, double bx, double by, double z, double volume_mm3,
                              bool first_station, bool last_station);
  void fire_one_shot_locked(double z_mm, bool extruding);
  void add_blob_locked(const PrintDefect& blob);
  void detach_locked(const PrintDefect& detach);
  double bed_height(double x_mm, double y_mm) const;
  double sample_locked(double x_mm, double y_mm) const;  // bilinear
  double texture_at(double x_mm, double y_mm) const;     // DepositionOptions::surface_texture_mm's relief
  void recompute_max_locked();

  DepositionOptions options_;
  std::vector<PrintDefect> defects_;
  std::vector<bool> fired_;  // per defect, for the one-shot ones

  mutable std::mutex mutex_;
  cv::Mat1f field_;  // surface height per cell
  double max_height_mm_ = 0.0;
  AxesPosition commanded_;  // the firmware's machine position after the last move
  std::array<double, 2> offset_mm_{0.0, 0.0};
  bool anchored_ = false;        // the current extrusion path has touched the surface
  double free_length_mm_ = 0.0;  // extruded path since it last touched
  Statistics statistics_;
  std::vector<std::pair<float, int>> scratch_;  // (distance, cell index) of a station's reachable cells
};

// Several observers behind the firmware's one observer pointer (e.g. a clean twin for ground truth).
class FanoutObserver : public FirmwareObserver {
 public:
  void add(FirmwareObserver* observer);  // not owned; must outlive this
  void on_command_executed(const ExecutedCommand& command) override;
  void on_move(const PlannedMove& move) override;
  void on_reset() override;

 private:
  std::vector<FirmwareObserver*> observers_;
};

}  // namespace layerscan::sim
