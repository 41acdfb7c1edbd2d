// `layerscan calibrate z-steps` on the virtual printer whose head is built unlike its profile says
// (virtual_printer.scanner.as_built), and what the calibration does for a tall object and for a print.
#include <catch2/catch.hpp>

#include <algorithm>
#include <nlohmann/json.hpp>

#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/daemon/service.h"
#include "layerscan/gcode/scan_plan.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/in_situ.h"
#include "layerscan/inspect/scanner_profile.h"
#include "layerscan/sim/laser_scene.h"
#include "layerscan/sim/virtual_rig.h"
#include "layerscan/sim/virtual_scanner.h"
#include "temp_folder.h"
// After Eigen: <resolv.h>, which httplib includes, defines _res, an Eigen parameter name.
#include <httplib.h>

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;
namespace inspect = layerscan::inspect;
namespace sim = layerscan::sim;

namespace {

const std::string kLayerscan = LAYERSCAN_BINARY_PATH;
const std::string kSource = LAYERSCAN_SOURCE_DIR;

// The shipped profile with the virtual head built as `as_built` says (null: as the profile says).
std::filesystem::path profile_with_head(const TempFolder& work, const nlohmann::json& as_built) {
  nlohmann::json profile = nlohmann::json::parse(layerscan::read_file(kSource + "/configs/ender3-virtual.json"));
  if (!as_built.is_null()) profile["virtual_printer"]["scanner"]["as_built"] = as_built;
  const auto path = work / (as_built.is_null() ? "nominal.json" : "as-built.json");
  layerscan::write_file_atomically(path, profile.dump(1));
  return path;
}

double median(std::vector<double> values) {
  REQUIRE_FALSE(values.empty());
  std::nth_element(values.begin(), values.begin() + values.size() / 2, values.end());
  return values[values.size() / 2];
}

// The height of a 20 mm block as one frame shows it, the camera held at the highest calibrated level (nozzle
// Z 17): the rows over the block against the rows over the bed beside it.
double block_height(const std::filesystem::path& profile_path, inspect::InSituScanner scanner,
                    double camera_above_nozzle_mm) {
  scanner.min_height_mm = -50.0;  // the uncalibrated geometry reads the bed 8 mm low: keep what it reads
  const layerscan::ConfigNode profile = layerscan::load_config(profile_path);
  const sim::VirtualScannerOptions head = sim::VirtualScannerOptions::from_config(profile);  // as built
  sim::HeightField block;
  block.height_mm = [](double x, double y) {
    return std::abs(x - 115.0) < 15.0 && std::abs(y - 110.0) < 6.0 ? 20.0 : 0.0;
  };
  block.max_height_mm = 20.0;
  sim::CameraPose truth{110.0, 110.0, 17.0 + head.camera_above_nozzle_mm};
  const cv::Mat frame = sim::render_laser_frame(block, truth, head.camera, head.appearance, 7);
  inspect::ScanPose pose;
  pose.camera_x_mm = 110.0;
  pose.camera_y_mm = 110.0;
  pose.camera_height_mm = 17.0 + camera_above_nozzle_mm;  // what the measurement believes
  std::vector<double> top, bed;
  for (const Eigen::Vector3d& point : inspect::frame_points(frame, pose, scanner).points_mm) {
    const double off_centre = std::abs(point.y() - 110.0);
    if (off_centre < 4.0) top.push_back(point.z());
    if (off_centre > 9.0) bed.push_back(point.z());
  }
  INFO("block rows " << top.size() << ", bed rows " << bed.size());
  return median(top) - median(bed);
}

struct Calibrated {
  nlohmann::json file;
  inspect::Calibration calibration;
};

Calibrated calibrate(const TempFolder& work, const std::filesystem::path& profile, const std::string& name) {
  std::string output;
  const auto path = work / name;
  REQUIRE(run_command(kLayerscan + " calibrate z-steps --virtual --config " + shell_quoted(profile) +
                          " --speedup 200 --from 2 --to 17 --levels 6 -o " + shell_quoted(path),
                      output) == 0);
  INFO(output);
  CHECK_THAT(output, Catch::Contains("beyond the calibrated range"));  // 20 mm and more: extrapolated, and said
  return {nlohmann::json::parse(layerscan::read_file(path)), inspect::load_calibration(path)};
}

// How far the 20 mm block reads from true with the profile's geometry and with the fitted one.
struct BlockErrors {
  double nominal_mm = 0.0;
  double fitted_mm = 0.0;
};

BlockErrors block_errors(const std::filesystem::path& profile, const inspect::Calibration& calibration) {
  const inspect::InSituScanner nominal = inspect::InSituScanner::from_profile(inspect::load_scanner_profile(profile));
  inspect::InSituScanner calibrated = nominal;
  calibrated.apply(calibration);
  REQUIRE(calibration.camera_above_nozzle_mm);
  return {std::abs(block_height(profile, nominal, 75.0) - 20.0),
          std::abs(block_height(profile, calibrated, *calibration.camera_above_nozzle_mm) - 20.0)};
}

double stated_two_sigma(const nlohmann::json& file, double height_mm) {
  for (const auto& row : file["provenance"]["height_uncertainty"]) {
    if (row["height_mm"].get<double>() == height_mm) return row["two_sigma_mm"].get<double>();
  }
  FAIL("no stated uncertainty at " << height_mm << " mm");
  return 0.0;
}

}  // namespace

TEST_CASE("calibrate z-steps finds a head built unlike its profile, and a 20 mm block outside its range reads true",
          "[cli][zsteps][virtual]") {
  TempFolder work;
  const auto profile =
      profile_with_head(work, {{"baseline_mm", 36.2}, {"laser_angle_deg", 64.2}, {"camera_above_nozzle_mm", 76.3}});
  const Calibrated fitted = calibrate(work, profile, "z-steps.json");
  const nlohmann::json& provenance = fitted.file["provenance"];
  CHECK(provenance["tool"] == "layerscan calibrate z-steps");
  REQUIRE(provenance["levels"].size() == 6);
  double worst_profile = 0.0;
  for (const auto& level : provenance["levels"]) {
    INFO("nozzle Z " << level["nozzle_z_mm"]);
    CHECK(level["fitted_height_mm"].get<double>() == Approx(level["known_height_mm"].get<double>()).margin(0.03));
    worst_profile = std::max(
        worst_profile, std::abs(level["profile_height_mm"].get<double>() - level["known_height_mm"].get<double>()));
  }
  CHECK(worst_profile > 0.5);  // the profile's geometry misreads this head by more than half a millimetre
  REQUIRE(fitted.calibration.camera_above_nozzle_mm);
  CHECK(*fitted.calibration.camera_above_nozzle_mm == Approx(76.3).margin(0.1));
  REQUIRE(fitted.calibration.laser_plane);

  const auto [nominal_error, fitted_error] = block_errors(profile, fitted.calibration);
  const double two_sigma = stated_two_sigma(fitted.file, 20.0);
  INFO("20 mm block: nominal error " << nominal_error << " mm, calibrated " << fitted_error << " mm, stated 2 sigma "
                                     << two_sigma << " mm");
  CHECK(nominal_error > 1.0);
  CHECK(fitted_error <= nominal_error);
  CHECK(fitted_error <= two_sigma);
}

TEST_CASE("calibrate z-steps on a head built as its profile says leaves a 20 mm block no further from true",
          "[cli][zsteps][virtual]") {
  TempFolder work;
  const auto profile = profile_with_head(work, nullptr);
  const Calibrated fitted = calibrate(work, profile, "z-steps.json");
  const auto [nominal_error, fitted_error] = block_errors(profile, fitted.calibration);
  INFO("nominal error " << nominal_error << " mm, calibrated " << fitted_error << " mm");
  CHECK(fitted_error <= nominal_error + 0.005);
  CHECK(fitted_error <= stated_two_sigma(fitted.file, 20.0));
}

TEST_CASE("a print on the mis-built head is clean with its z-step calibration", "[cli][zsteps][virtual]") {
  TempFolder work;
  const auto profile =
      profile_with_head(work, {{"baseline_mm", 36.2}, {"laser_angle_deg", 64.2}, {"camera_above_nozzle_mm", 76.3}});
  calibrate(work, profile, "z-steps.json");
  std::string output;
  REQUIRE(run_command(kLayerscan + " print " + kSource + "/daemon/demo/demo_step.gcode --model " + kSource +
                          "/daemon/demo/demo_step.stl --virtual --speedup 400 --scan 2 --config " +
                          shell_quoted(profile) + " --calibration " + shell_quoted(work / "z-steps.json") + " --out " +
                          shell_quoted(work / "job"),
                      output) == 0);
  INFO(output);
  CHECK_THAT(output, Catch::Contains("triangulation from calibration"));
  const auto report = nlohmann::json::parse(layerscan::read_file(work / "job" / "report.json"));
  CHECK(report["defect_count"] == 0);
  CHECK_THAT(report["profile"].get<std::string>(),
             Catch::Contains("triangulation from calibration") && Catch::Contains("z-steps.json"));
  int scanned = 0;
  for (const auto& layer : report["layers"]) {
    if (!layer["scanned"].get<bool>()) continue;
    ++scanned;
    CHECK(std::abs(layer["median_deviation_mm"].get<double>()) < 0.02);
  }
  CHECK(scanned >= 10);  // every other layer, and the last
}

TEST_CASE("print and serve refuse a calibration file without a triangulation, naming it", "[cli][zsteps][badarg]") {
  TempFolder work;
  layerscan::write_file_atomically(work / "empty.json",
                                   R"({"format": "layerscan-calibration", "version": 1, "provenance": {}})");
  std::string output;
  CHECK(run_command(kLayerscan + " print " + kSource + "/daemon/demo/demo_step.gcode --virtual --calibration " +
                        shell_quoted(work / "empty.json") + " --out " + shell_quoted(work / "job"),
                    output) != 0);
  CHECK_THAT(output, Catch::Contains("empty.json: neither laser_plane nor reverse_geometry"));
  CHECK(run_command(kLayerscan + " serve --virtual --http-port 0 --data " + shell_quoted(work / "data") +
                        " --calibration " + shell_quoted(work / "empty.json"),
                    output) != 0);
  CHECK_THAT(output, Catch::Contains("empty.json: neither laser_plane nor reverse_geometry"));
  CHECK(run_command(kLayerscan + " calibrate z-steps --virtual --from 5 --to 6", output) != 0);
  CHECK_THAT(output, Catch::Contains("must be at least 2 mm above the lowest (from, 5 mm)"));
}

namespace {

// The service on the mis-built virtual head: a fresh virtual printer for every session, as `serve --virtual`.
class VirtualSession : public layerscan::daemon::PrinterSession {
 public:
  VirtualSession(const layerscan::ConfigNode& profile, const sim::VirtualRigOptions& options)
      : rig_(profile, options) {}
  layerscan::printer::SerialPort& port() override { return rig_.port(); }
  layerscan::printer::Camera& camera() override { return rig_.camera(); }
  std::string describe() const override { return rig_.describe(); }

 private:
  sim::VirtualRig rig_;
};

nlohmann::json get_json(httplib::Client& http, const std::string& path) {
  const auto result = http.Get(path.c_str());
  REQUIRE(result);
  REQUIRE(result->status == 200);
  return nlohmann::json::parse(result->body);
}

}  // namespace

TEST_CASE("serve runs a z-step calibration on demand, and the next job measures with it", "[serve][zsteps][virtual]") {
  using namespace layerscan::daemon;
  TempFolder work;
  const auto profile_path =
      profile_with_head(work, {{"baseline_mm", 36.2}, {"laser_angle_deg", 64.2}, {"camera_above_nozzle_mm", 76.3}});
  const layerscan::ConfigNode profile = layerscan::load_config(profile_path);
  ServiceOptions options;
  options.data_folder = work / "data";
  options.http_port = 0;
  options.api_key = "zsteps-test-key-01";
  options.web_folder = std::filesystem::path(kSource) / "daemon/web";
  PrinterAccess access;
  access.open = [&profile]() -> std::unique_ptr<PrinterSession> {
    sim::VirtualRigOptions rig;
    rig.speedup = 400.0;
    return std::make_unique<VirtualSession>(profile, rig);
  };
  access.description = "virtual printer (mis-built head)";
  access.is_virtual = true;
  access.long_link_timeouts = true;
  Service service(options, profile, access);
  std::atomic<bool> stop{false};
  std::thread serving([&] { service.run(stop); });
  struct Stop {
    std::atomic<bool>& stop;
    std::thread& serving;
    ~Stop() {
      stop = true;
      serving.join();
    }
  } stopper{stop, serving};
  httplib::Client http("127.0.0.1", service.port());
  http.set_read_timeout(std::chrono::seconds(30));
  const httplib::Headers key{{"X-Api-Key", options.api_key}};

  // A plan the printer cannot run is refused before anything moves.
  const auto bad =
      http.Post("/api/layerscan/calibration/z-steps", key, R"({"from_mm": 5, "to_mm": 6})", "application/json");
  REQUIRE(bad);
  CHECK(bad->status == 400);
  CHECK_THAT(bad->body, Catch::Contains("at least 2 mm above the lowest"));

  const auto started = http.Post("/api/layerscan/calibration/z-steps", key,
                                 R"({"from_mm": 2, "to_mm": 17, "levels": 6})", "application/json");
  REQUIRE(started);
  REQUIRE(started->status == 202);
  nlohmann::json calibration;
  for (int i = 0; i < 600; ++i) {
    calibration = get_json(http, "/api/layerscan/calibration");
    if (calibration["z_steps"]["state"] != "running") break;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  INFO(calibration.dump(1));
  REQUIRE(calibration["z_steps"]["state"] == "done");
  for (const auto& level : calibration["z_steps"]["levels"]) {
    CHECK(level["fitted_height_mm"].get<double>() == Approx(level["known_height_mm"].get<double>()).margin(0.03));
  }
  const std::string file = calibration["z_steps"]["file"].get<std::string>();
  CHECK(std::filesystem::is_regular_file(file));
  CHECK(calibration["calibration_file"] == file);
  CHECK(calibration["scan"]["camera_above_nozzle_mm"].get<double>() == Approx(76.3).margin(0.1));

  // The next print uses it: on this head the profile's geometry reads the demo's layers millimetres off.
  std::filesystem::create_directories(work / "data" / "uploads");
  std::filesystem::copy_file(std::filesystem::path(kSource) / "daemon/demo/demo_step.gcode",
                             work / "data" / "uploads" / "demo_step.gcode");
  const auto job =
      http.Post("/api/layerscan/jobs", key, R"({"file": "demo_step.gcode", "scan": "4"})", "application/json");
  REQUIRE(job);
  REQUIRE(job->status == 201);
  const std::string id = nlohmann::json::parse(job->body)["id"].get<std::string>();
  nlohmann::json report;
  for (int i = 0; i < 1200; ++i) {
    const auto result = http.Get(("/api/layerscan/jobs/" + id).c_str());
    if (result && result->status == 200) {
      report = nlohmann::json::parse(result->body);
      const std::string state = report.value("state", "");
      if (state == "finished" || state == "stopped" || state == "failed") break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  INFO(report.dump(1).substr(0, 3000));
  REQUIRE(report.contains("layers_scanned"));
  CHECK(report["state"] == "finished");
  CHECK(report["defect_count"] == 0);
  for (const auto& layer : report["layers"]) {
    if (layer["scanned"].get<bool>()) CHECK(std::abs(layer["median_deviation_mm"].get<double>()) < 0.02);
  }
}
