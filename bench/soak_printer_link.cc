// Soak test of the printer link: every shared slicer file is printed over a real pty on the virtual printer
// with protocol faults in both directions, and each run must come out exactly: the firmware executed the
// intended commands once each, in order, and the head ends where the G-code says. Prints a table of the
// faults injected and survived (and JSON with --json). Exit status 1 when any run is not exact.
//
// By default every file first gets its scan blocks injected (gcode/ injector, configs/ender3-virtual.json), and
// each "@layerscan snapshot" marker is a motion sync (M400 + M114) whose position must match the G-code's.
#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <thread>

#include "expected_position.h"
#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/common/natural_sort.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/sim/virtual_printer.h"

using namespace layerscan;
using namespace layerscan::printer;
using namespace layerscan::sim;

namespace {

struct RunReport {
  std::string file;
  std::size_t commands = 0;
  std::size_t snapshots = 0;          // motion syncs at scan markers
  std::size_t snapshots_matched = 0;  // ... whose M114 position was the G-code's
  std::string injection;              // summary, or why the injector refused the file
  std::string first_mismatch;         // the first snapshot whose position was not the G-code's
  std::string stream_difference;      // where the executed stream first parts from the sent one
  VirtualFirmware::Statistics firmware;
  MarlinClientStatistics client;
  bool stream_exact = false;
  bool position_matches = false;
  std::string error;
  double seconds = 0.0;
  double clean_seconds = -1.0;  // the same file over a clean link (--compare-clean), else negative
  bool clean_exact = false;
  long long stall_timeout_ms = 0;  // the client's stall timeout at the end of the run
  bool ok() const { return error.empty() && stream_exact && position_matches; }
};

struct Injection {
  gcode::MachineProfile machine;
  gcode::InjectionOptions options;
};

bool near(double a, double b) { return std::abs(a - b) <= 0.006; }  // M114 prints two decimals

bool same_position(const PositionReport& reported, const layerscan::testing::ExpectedPosition& expected) {
  return near(reported.x_mm, expected.x_mm) && near(reported.y_mm, expected.y_mm) &&
         near(reported.z_mm, expected.z_mm) && near(reported.e_mm, expected.e_mm);
}

struct LinkTimeouts {
  std::chrono::milliseconds reply{10000};  // the stall timeout's ceiling (the client's default)
  std::chrono::milliseconds floor{2};      // and its floor: at this speed-up a round trip takes well under 1 ms
  double round_trip_factor = 4.0;
};

RunReport soak_file(const std::filesystem::path& file, const FaultOptions& faults, double speedup,
                    const LinkTimeouts& timeouts, const std::optional<Injection>& injection) {
  RunReport report;
  report.file = file.filename().string();
  std::string text = read_file(file);
  if (injection) {
    try {
      const gcode::InjectionResult injected = gcode::inject_scans(text, injection->machine, injection->options);
      text = injected.output;
      report.injection = injected.summary();
    } catch (const GcodeError& error) {
      report.injection = std::string("not injected: ") + error.what();
    }
  }
  std::vector<std::string> lines;
  for (std::size_t start = 0; start < text.size();) {
    std::size_t end = text.find('\n', start);
    if (end == std::string::npos) end = text.size();
    lines.emplace_back(text, start, end - start);
    start = end + 1;
  }
  // Segments end at snapshot markers: the host syncs motion there, as the scanning job will.
  std::vector<std::vector<std::string>> segments(1);
  std::vector<std::string> intended;
  for (auto& line : lines) {
    std::string command = strip_gcode_comment(line);
    const bool snapshot = command.rfind("@layerscan snapshot", 0) == 0;
    if (!command.empty() && command.front() != '@') intended.push_back(std::move(command));
    segments.back().push_back(std::move(line));
    if (snapshot) segments.emplace_back();
  }
  report.commands = intended.size();

  VirtualPrinterRunner::Options options;
  options.firmware.faults = faults;
  options.speedup = speedup;
  VirtualPrinterRunner printer(options);
  const auto port = open_serial_port(printer.slave_path(), 115200);
  MarlinClient::Options client_options;
  client_options.reply_timeout = timeouts.reply;
  client_options.min_reply_timeout = timeouts.floor;
  client_options.round_trip_factor = timeouts.round_trip_factor;
  // At this speed-up even G28 or M109 take milliseconds of real time.
  client_options.long_command_timeout = std::max(timeouts.reply, std::chrono::milliseconds(250));
  client_options.probe_timeout = std::max(timeouts.reply / 4, std::chrono::milliseconds(300));
  client_options.probe_attempts = 6;  // a loaded machine may starve the printer thread for a while
  client_options.resend_ok_grace = std::chrono::milliseconds(5);
  MarlinClient client(*port, client_options);
  const auto started = std::chrono::steady_clock::now();
  std::optional<PositionReport> final_position;
  layerscan::testing::ExpectedPosition expected_at_sync;  // a model of its own, not the firmware's
  try {
    client.connect();
    for (std::size_t i = 0; i < segments.size(); ++i) {
      final_position = client.stream(segments[i]).final_position;
      for (const auto& line : segments[i]) {
        const std::string command = strip_gcode_comment(line);
        if (!command.empty() && command.front() != '@') expected_at_sync.apply(command);
      }
      if (i + 1 < segments.size()) {
        ++report.snapshots;
        if (final_position && same_position(*final_position, expected_at_sync)) {
          ++report.snapshots_matched;
        } else if (report.first_mismatch.empty()) {
          const layerscan::testing::ExpectedPosition& want = expected_at_sync;
          char text[256];
          std::snprintf(text, sizeof text, "snapshot %zu: M114 X%.3f Y%.3f Z%.3f E%.3f, G-code X%.3f Y%.3f Z%.3f E%.3f",
                        report.snapshots, final_position ? final_position->x_mm : NAN,
                        final_position ? final_position->y_mm : NAN, final_position ? final_position->z_mm : NAN,
                        final_position ? final_position->e_mm : NAN, want.x_mm, want.y_mm, want.z_mm, want.e_mm);
          report.first_mismatch = text;
        }
      }
    }
  } catch (const Error& error) {
    report.error = error.what();
    report.error += " [virtual printer: " + printer.describe_state() + "]";
  }
  report.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
  if (const std::string failure = printer.failure(); !failure.empty()) {
    report.error += report.error.empty() ? "" : "; ";
    report.error += "the virtual printer stopped: " + failure;
  }
  printer.stop();
  report.firmware = printer.statistics();
  report.client = client.statistics();
  report.stall_timeout_ms = client.stall_timeout().count();

  // Exactly once: the firmware's numbered executions are the client's numbered lines, and the job's share of
  // them is the file's command stream.
  std::vector<std::pair<long long, std::string>> executed;
  bool unnumbered = false;
  for (const auto& command : printer.executed()) {
    if (!command.line_number && !unnumbered) {
      report.stream_difference =
          "an unnumbered line was executed (#" + std::to_string(command.index) + "): \"" + command.command + "\"; ";
    }
    if (!command.line_number) unnumbered = true;
    if (command.line_number && *command.line_number >= 1) executed.emplace_back(*command.line_number, command.command);
  }
  std::vector<std::pair<long long, std::string>> sent;
  std::vector<std::string> job;
  for (const auto& record : client.log()) {
    if (record.line_number) sent.emplace_back(*record.line_number, record.command);
    if (record.origin == CommandOrigin::kJob && record.state == CommandRecord::State::kAcknowledged) {
      job.push_back(record.command);
    }
  }
  std::sort(sent.begin(), sent.end());
  report.stream_exact = !unnumbered && executed == sent && job == intended;
  if (executed != sent) {
    std::size_t at = 0;
    while (at < executed.size() && at < sent.size() && executed[at] == sent[at]) ++at;
    auto show = [](const std::vector<std::pair<long long, std::string>>& entries, std::size_t i) {
      return i < entries.size() ? "N" + std::to_string(entries[i].first) + " " + entries[i].second : std::string("-");
    };
    report.stream_difference += "executed/sent part at entry " + std::to_string(at) + " of " +
                                std::to_string(executed.size()) + "/" + std::to_string(sent.size()) + ":";
    for (std::size_t i = at >= 2 ? at - 2 : 0; i < at + 3; ++i) {
      report.stream_difference += " [" + show(executed, i) + " | " + show(sent, i) + "]";
    }
  } else if (job != intended) {
    report.stream_difference += "the acknowledged job commands are not the file's (" + std::to_string(job.size()) +
                                " of " + std::to_string(intended.size()) + ")";
  }

  layerscan::testing::ExpectedPosition expected;
  for (const auto& command : intended) expected.apply(command);
  const AxesPosition firmware_position = printer.logical_position();
  report.position_matches = final_position && same_position(*final_position, expected) &&
                            report.snapshots_matched == report.snapshots &&
                            std::abs(firmware_position.x_mm - expected.x_mm) < 1e-9 &&
                            std::abs(firmware_position.e_mm - expected.e_mm) < 1e-6;
  return report;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Soak test of the printer link: shared G-code over a faulty pty to the virtual printer"};
  std::string data_dir = LAYERSCAN_SHARED_DATA_DIR;
  std::string fault_spec =
      "corrupt_in=0.01,corrupt_out=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=0.5,busy_storm=0.002,"
      "busy_storm_lines=40,slow_read=0.0005,slow_read_ms=20";
  std::uint64_t seed = 1;
  double speedup = 100000.0;
  LinkTimeouts timeouts;
  int timeout_ms = static_cast<int>(timeouts.reply.count());
  int floor_ms = static_cast<int>(timeouts.floor.count());
  bool compare_clean = false;
  std::string only;
  bool json = false;
  bool verbose = false;
  bool no_injection = false;
  std::string profile_path = std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json";
  app.add_option("--data", data_dir, "Shared data folder (its gcode/ is streamed)");
  app.add_option("--faults", fault_spec, "Fault spec for the virtual printer");
  app.add_option("--seed", seed, "Base seed (file i uses seed + i)");
  app.add_option("--speedup", speedup, "Simulated seconds per real second");
  app.add_option("--timeout-ms", timeout_ms, "Longest silence before an M105 probe (the stall timeout's ceiling)");
  app.add_option("--min-timeout-ms", floor_ms, "Shortest stall timeout (its floor; the ceiling makes it fixed)");
  app.add_option("--round-trip-factor", timeouts.round_trip_factor,
                 "Stall timeout = factor x the 99th percentile of the link's silences");
  app.add_flag("--compare-clean", compare_clean, "Also print each file over a clean link, and compare the times");
  app.add_option("--only", only, "Only files whose name contains this");
  app.add_flag("--json", json, "Print the results as JSON");
  app.add_flag("--no-injection", no_injection, "Stream the files as they are, without scan blocks");
  app.add_option("--profile", profile_path, "Profile for the scan injector (machine and scan_plan sections)");
  app.add_flag("-v,--verbose", verbose, "Log every resend and stall as it happens");
  CLI11_PARSE(app, argc, argv);
  timeouts.reply = std::chrono::milliseconds(timeout_ms);
  timeouts.floor = std::chrono::milliseconds(floor_ms);
  spdlog::set_level(verbose ? spdlog::level::warn : spdlog::level::err);

  const std::filesystem::path folder = std::filesystem::path(data_dir) / "gcode";
  if (!std::filesystem::is_directory(folder)) {
    std::printf("skipped: %s is absent (the shared data is not next to this checkout)\n", folder.c_str());
    return 0;
  }
  try {
    const FaultOptions base = parse_fault_spec(fault_spec);
    std::optional<Injection> injection;
    if (!no_injection) {
      const ConfigNode profile = load_config(profile_path);
      injection = Injection{gcode::MachineProfile::from_config(profile["machine"]), {}};
      injection->options.plan = gcode::ScanPlanOptions::from_config(profile["scan_plan"]);
    }
    std::vector<RunReport> reports;
    std::uint64_t index = 0;
    for (const auto& file : list_files_naturally(folder, {".gcode"})) {
      if (!only.empty() && file.filename().string().find(only) == std::string::npos) continue;
      FaultOptions faults = base;
      faults.seed = seed + index++;
      reports.push_back(soak_file(file, faults, speedup, timeouts, injection));
      if (compare_clean) {
        FaultOptions clean;
        clean.seed = faults.seed;
        const RunReport clean_run = soak_file(file, clean, speedup, timeouts, injection);
        reports.back().clean_seconds = clean_run.seconds;
        reports.back().clean_exact = clean_run.ok();
      }
      if (!json)
        std::fprintf(stderr, "%s: %s\n", reports.back().file.c_str(), reports.back().ok() ? "exact" : "FAILED");
    }
    bool all_ok = true;
    for (const auto& report : reports) all_ok = all_ok && report.ok() && (!compare_clean || report.clean_exact);
    if (json) {
      nlohmann::json out = nlohmann::json::array();
      for (const auto& r : reports) {
        out.push_back({{"file", r.file},
                       {"commands", r.commands},
                       {"ok", r.ok()},
                       {"stream_exact", r.stream_exact},
                       {"position_matches", r.position_matches},
                       {"injection", r.injection},
                       {"snapshots", r.snapshots},
                       {"snapshots_matched", r.snapshots_matched},
                       {"first_mismatch", r.first_mismatch},
                       {"error", r.error},
                       {"seconds", r.seconds},
                       {"clean_seconds", r.clean_seconds},
                       {"clean_exact", r.clean_exact},
                       {"stall_timeout_ms", r.stall_timeout_ms},
                       {"injected",
                        {{"corrupted_to_printer", r.firmware.received_lines_corrupted},
                         {"corrupted_to_host", r.firmware.sent_lines_corrupted},
                         {"oks_dropped", r.firmware.oks_dropped},
                         {"oks_duplicated", r.firmware.oks_duplicated},
                         {"resends_without_ok", r.firmware.resends_without_ok},
                         {"busy_storms", r.firmware.busy_storms},
                         {"slow_reads", r.firmware.slow_reads}}},
                       {"survived",
                        {{"resends_requested", r.firmware.resends_requested},
                         {"resends_honoured", r.client.resends_honoured},
                         {"duplicate_resends_ignored", r.client.duplicate_resends_ignored},
                         {"corrupted_resends_ignored", r.client.corrupted_resends_ignored},
                         {"unexpected_oks", r.client.unexpected_oks},
                         {"garbage_lines", r.client.garbage_lines},
                         {"stalls", r.client.stalls},
                         {"probes", r.client.probes_sent}}}});
      }
      std::cout << out.dump(2) << "\n";
      return all_ok ? 0 : 1;
    }
    std::printf("faults: %s (seed %llu, speed-up %.0f)\n", fault_spec.c_str(), static_cast<unsigned long long>(seed),
                speedup);
    std::printf("%-30s %7s | %6s %6s %5s %5s %5s %5s %4s | %6s %5s %5s %6s %6s | %-5s %6s\n", "file", "cmds", "cor>fw",
                "cor>h", "drop", "dup", "rs-ok", "storm", "slow", "resend", "dupRS", "stall", "extraOK", "garb",
                "exact", "sec");
    VirtualFirmware::Statistics total_firmware;
    MarlinClientStatistics total_client;
    std::size_t total_commands = 0;
    double total_seconds = 0.0;
    for (const auto& r : reports) {
      std::printf(
          "%-30s %7zu | %6llu %6llu %5llu %5llu %5llu %5llu %4llu | %6llu %5llu %5llu %6llu %6llu | %-5s %6.1f\n",
          r.file.c_str(), r.commands, (unsigned long long)r.firmware.received_lines_corrupted,
          (unsigned long long)r.firmware.sent_lines_corrupted, (unsigned long long)r.firmware.oks_dropped,
          (unsigned long long)r.firmware.oks_duplicated, (unsigned long long)r.firmware.resends_without_ok,
          (unsigned long long)r.firmware.busy_storms, (unsigned long long)r.firmware.slow_reads,
          (unsigned long long)r.client.resends_honoured, (unsigned long long)r.client.duplicate_resends_ignored,
          (unsigned long long)r.client.stalls, (unsigned long long)r.client.unexpected_oks,
          (unsigned long long)r.client.garbage_lines, r.ok() ? "yes" : "NO", r.seconds);
      std::printf("    %s; %zu snapshot syncs, %zu at the G-code's position\n",
                  r.injection.empty() ? "no injection" : r.injection.c_str(), r.snapshots, r.snapshots_matched);
      if (!r.error.empty()) std::printf("    error: %s\n", r.error.c_str());
      if (!r.first_mismatch.empty()) std::printf("    position: %s\n", r.first_mismatch.c_str());
      if (r.error.empty() && !r.ok()) {
        std::printf("    stream exact: %s, final position matches: %s\n", r.stream_exact ? "yes" : "no",
                    r.position_matches ? "yes" : "no");
      }
      if (!r.stream_difference.empty()) std::printf("    stream: %s\n", r.stream_difference.c_str());
      total_commands += r.commands;
      total_seconds += r.seconds;
      total_firmware.received_lines_corrupted += r.firmware.received_lines_corrupted;
      total_firmware.sent_lines_corrupted += r.firmware.sent_lines_corrupted;
      total_firmware.oks_dropped += r.firmware.oks_dropped;
      total_firmware.oks_duplicated += r.firmware.oks_duplicated;
      total_firmware.resends_without_ok += r.firmware.resends_without_ok;
      total_firmware.busy_storms += r.firmware.busy_storms;
      total_firmware.slow_reads += r.firmware.slow_reads;
      total_client.resends_honoured += r.client.resends_honoured;
      total_client.duplicate_resends_ignored += r.client.duplicate_resends_ignored;
      total_client.stalls += r.client.stalls;
      total_client.unexpected_oks += r.client.unexpected_oks;
      total_client.garbage_lines += r.client.garbage_lines;
    }
    std::printf("%-30s %7zu | %6llu %6llu %5llu %5llu %5llu %5llu %4llu | %6llu %5llu %5llu %6llu %6llu | %-5s %6.1f\n",
                "total", total_commands, (unsigned long long)total_firmware.received_lines_corrupted,
                (unsigned long long)total_firmware.sent_lines_corrupted, (unsigned long long)total_firmware.oks_dropped,
                (unsigned long long)total_firmware.oks_duplicated,
                (unsigned long long)total_firmware.resends_without_ok, (unsigned long long)total_firmware.busy_storms,
                (unsigned long long)total_firmware.slow_reads, (unsigned long long)total_client.resends_honoured,
                (unsigned long long)total_client.duplicate_resends_ignored, (unsigned long long)total_client.stalls,
                (unsigned long long)total_client.unexpected_oks, (unsigned long long)total_client.garbage_lines,
                all_ok ? "yes" : "NO", total_seconds);
    if (compare_clean) {
      std::printf("\n%-30s %7s | %8s %8s %8s | %6s %7s | %-11s\n", "file", "cmds", "clean s", "faulty s", "extra",
                  "stalls", "stallTO", "exact c/f");
      double clean_total = 0.0;
      for (const auto& r : reports) {
        clean_total += r.clean_seconds;
        std::printf("%-30s %7zu | %8.1f %8.1f %+7.1f%% | %6llu %5lldms | %-3s / %-3s\n", r.file.c_str(), r.commands,
                    r.clean_seconds, r.seconds, 100.0 * (r.seconds - r.clean_seconds) / r.clean_seconds,
                    (unsigned long long)r.client.stalls, r.stall_timeout_ms, r.clean_exact ? "yes" : "NO",
                    r.ok() ? "yes" : "NO");
      }
      std::printf("%-30s %7zu | %8.1f %8.1f %+7.1f%% | %6llu\n", "total", total_commands, clean_total, total_seconds,
                  100.0 * (total_seconds - clean_total) / clean_total, (unsigned long long)total_client.stalls);
      std::printf(
          "clean s / faulty s = wall time over a clean link / with the faults, stallTO = the stall timeout the\n"
          "client had learnt at the end of the faulty run.\n");
    }
    std::printf(
        "injected: cor>fw/cor>h = lines corrupted towards firmware/host, drop/dup = oks dropped/duplicated,\n"
        "rs-ok = Resends without ok, storm = busy storms, slow = slow reads; survived: resend = Resends\n"
        "honoured, dupRS = repeated requests ignored, stall = M105 probes after silence, extraOK = oks with\n"
        "nothing in flight, garb = unreadable replies. exact = executed log == intended stream and final\n"
        "position (M114 at every snapshot sync and at the end, and firmware) == the G-code's.\n");
    return all_ok ? 0 : 1;
  } catch (const Error& error) {
    std::fprintf(stderr, "soak_printer_link: %s\n", error.what());
    return 2;
  }
}
