// What the scans add to a print, measured on the virtual firmware instead of the injector's kinematic estimate
// (issue 17, acceptance 1: "the same ratio measured on the virtual printer ... within 10 % of the estimate").
//
// Each file of ../shared/data/gcode and the demo part is streamed, as it is and with the scans injected, into the
// virtual Marlin firmware in-process: one numbered line at a time, each waiting for its ok, the serial link's
// transfer time charged at the profile's baud rate, simulated time jumping to the firmware's next event. Where the
// job synchronises (each snapshot and each end of a sweep pass) the host sends M400 and two M114s, as
// MarlinClient does; a snapshot also costs the profile's snapshot_time_s of host time. Heating is instant here
// (the estimate leaves heating waits out too). Two independent models of the same motion, then:
//   - the estimate: gcode/time_estimate.cc, a planner with Marlin's junction deviation between moves;
//   - the firmware: sim/virtual_printer.cc, every move from rest to rest (no junction speed carried over), so its
//     print times are longer where a slicer writes many short segments (curves), and the same scans are a smaller
//     share of them. The seconds the scans add are what both must agree on; the table shows both shares.
//
//   bench_scan_time [--config P] [--scan SPEC] [--method M] [--data DIR] [--only NAME] [--json]
#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/time_estimate.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/printer/marlin_reply.h"
#include "layerscan/sim/virtual_printer.h"

namespace {

using namespace layerscan;

// A host streaming to the firmware in simulated time: one line in flight, like a careful host.
class SimulatedHost {
 public:
  SimulatedHost(const sim::VirtualFirmware::Options& options, int baud)
      : firmware_(options), seconds_per_byte_(10.0 / baud) {
    firmware_.boot();
    firmware_.take_output();
    send("M110 N0", 0);
  }

  // Streams `text`; an `@layerscan` marker that synchronises is run as the job runs it.
  void stream(std::string_view text, double snapshot_time_s) {
    std::size_t start = 0;
    while (start < text.size()) {
      std::size_t end = text.find('\n', start);
      if (end == std::string_view::npos) end = text.size();
      const std::string_view line = text.substr(start, end - start);
      start = end + 1;
      if (line.rfind("@layerscan ", 0) == 0) {
        marker(line.substr(11), snapshot_time_s);
        continue;
      }
      const std::string command = printer::strip_gcode_comment(line);
      if (!command.empty() && command.front() != '@') send(command);
    }
    send("M400");  // the end of the print is when the last move has run
  }

  double now_s() const { return now_; }

 private:
  void marker(std::string_view arguments, double snapshot_time_s) {
    const bool snapshot = arguments.rfind("snapshot", 0) == 0;
    if (!snapshot && arguments.rfind("sweep", 0) != 0) return;  // begin/end: no synchronisation of their own
    send("M400");
    send("M114");
    send("M114");
    if (snapshot) now_ += snapshot_time_s;
  }

  void send(const std::string& command) { send(command, ++number_); }

  void send(const std::string& command, long long number) {
    const std::string framed = printer::frame_marlin_line(number, command) + "\n";
    now_ += seconds_per_byte_ * static_cast<double>(framed.size());
    firmware_.receive(framed);
    for (int guard = 0; guard < 10000000; ++guard) {
      firmware_.advance(now_);
      for (const std::string& reply : splitter_.feed(firmware_.take_output())) {
        now_ += seconds_per_byte_ * static_cast<double>(reply.size() + 1);
        if (reply.rfind("Error", 0) == 0) throw Error("firmware: " + reply + " for " + command);
        if (reply.rfind("ok", 0) == 0) return;
      }
      const double next = firmware_.next_event_s();
      now_ = std::isfinite(next) ? std::max(now_, next) : now_ + 0.01;
    }
    throw Error("no ok for " + command);
  }

  sim::VirtualFirmware firmware_;
  printer::LineSplitter splitter_;
  double seconds_per_byte_;
  double now_ = 0.0;
  long long number_ = 0;
};

struct Row {
  std::string name;
  std::size_t layers = 0, scans = 0;
  double estimate_print_s = 0, estimate_scan_s = 0;
  double firmware_print_s = 0, firmware_scanned_s = 0;

  double estimate_percent() const { return 100.0 * estimate_scan_s / estimate_print_s; }
  double firmware_added_s() const { return firmware_scanned_s - firmware_print_s; }
  double firmware_percent() const { return 100.0 * firmware_added_s() / firmware_print_s; }
};

Row measure(const std::filesystem::path& path, const ConfigNode& root, const std::string& scan,
            const std::string& method) {
  const gcode::MachineProfile profile = gcode::MachineProfile::from_config(root["machine"]);
  gcode::InjectionOptions options;
  options.plan = gcode::ScanPlanOptions::from_config(root["scan_plan"]);
  daemon::apply_scan_schedule(scan, options.plan.schedule);
  daemon::apply_scan_method(method, options.plan);
  const std::string text = read_file(path);
  const gcode::InjectionResult injected = gcode::inject_scans(text, profile, options);

  Row row;
  row.name = path.filename().string();
  row.layers = injected.analysis.layers.size();
  row.scans = injected.scans.size();
  const double snapshot_s = options.plan.snapshot_time_s;
  row.estimate_print_s = gcode::estimate_print_time(text, profile, snapshot_s).total_s;
  row.estimate_scan_s = gcode::estimate_print_time(injected.output, profile, snapshot_s).scan_s;

  sim::VirtualFirmware::Options firmware = sim::virtual_firmware_options_from_config(root);
  firmware.hotend_heating_c_per_s = firmware.bed_heating_c_per_s = 1e6;  // heating is not what is measured
  firmware.faults = {};
  const int baud = static_cast<int>(root["serial"].integer_or("baud", 115200));
  SimulatedHost plain(firmware, baud);
  plain.stream(text, snapshot_s);
  row.firmware_print_s = plain.now_s();
  SimulatedHost scanned(firmware, baud);
  scanned.stream(injected.output, snapshot_s);
  row.firmware_scanned_s = scanned.now_s();
  return row;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"What the scans add to a print: the kinematic estimate beside the virtual firmware's simulated time"};
  std::string config = daemon::shipped_profile_path();
  std::string data = LAYERSCAN_SHARED_DATA_DIR;
  std::string scan = "profile", method = "profile", only;
  bool json = false;
  app.add_option("--config", config, "Profile (default: the shipped configs/ender3-virtual.json)");
  app.add_option("--data", data, "Shared data folder (its gcode/ is measured, with the demo part)");
  app.add_option("--scan", scan, "Schedule: profile (the budget), every, N, budget[:P%], ...");
  app.add_option("--method", method, "stepped, sweep or profile");
  app.add_option("--only", only, "Only files whose name contains this");
  app.add_flag("--json", json, "Print the rows as JSON");
  CLI11_PARSE(app, argc, argv);

  std::vector<std::filesystem::path> paths;
  std::error_code error;
  if (std::filesystem::is_directory(std::filesystem::path(data) / "gcode", error)) {
    for (const auto& entry : std::filesystem::directory_iterator(std::filesystem::path(data) / "gcode")) {
      if (entry.path().extension() == ".gcode") paths.push_back(entry.path());
    }
  } else {
    std::fprintf(stderr, "bench_scan_time: %s/gcode not found; measuring the demo part only\n", data.c_str());
  }
  std::sort(paths.begin(), paths.end());
  paths.push_back(daemon::data_dir() / "daemon" / "demo" / "demo_step.gcode");

  nlohmann::json rows = nlohmann::json::array();
  if (!json) {
    std::printf("%-32s %6s %5s | %9s %8s %7s | %9s %8s %7s | %s\n", "file", "layers", "scans", "est print", "est scan",
                "est %", "fw print", "fw added", "fw %", "added fw/est");
  }
  try {
    const ConfigNode root = load_config(config);
    for (const auto& path : paths) {
      if (!only.empty() && path.filename().string().find(only) == std::string::npos) continue;
      const Row row = measure(path, root, scan, method);
      const double agreement = row.firmware_added_s() / row.estimate_scan_s;
      if (json) {
        rows.push_back({{"file", row.name},
                        {"layers", row.layers},
                        {"scans", row.scans},
                        {"estimate_print_s", row.estimate_print_s},
                        {"estimate_scan_s", row.estimate_scan_s},
                        {"firmware_print_s", row.firmware_print_s},
                        {"firmware_added_s", row.firmware_added_s()}});
        continue;
      }
      std::printf("%-32s %6zu %5zu | %9.0f %8.1f %6.1f%% | %9.0f %8.1f %6.1f%% | %.3f\n", row.name.c_str(), row.layers,
                  row.scans, row.estimate_print_s, row.estimate_scan_s, row.estimate_percent(), row.firmware_print_s,
                  row.firmware_added_s(), row.firmware_percent(), agreement);
      std::fflush(stdout);
    }
  } catch (const layerscan::Error& failure) {
    std::fprintf(stderr, "bench_scan_time: %s\n", failure.what());
    return 1;
  }
  if (json) std::printf("%s\n", rows.dump(2).c_str());
  return 0;
}
