// Laser-line extraction speed on the shared real scans (640x480 colour JPEG), one thread.
//
//   bench_line_speed [--json] [--seconds S] [--method seed|centroid|gauss] [--dir DIRECTORY]...
//
// JPEG decoding is timed on its own and excluded from the extraction rate, which includes the colour-to-intensity
// conversion (luminosity) as extract_laser_line() does it. Rates are per second of wall time and per second of the
// thread's CPU time (the fair single-core number on a shared machine). "seed (no model refinement)" is seed with
// seed_model_refinement = false, the study's lobe mean alone.
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <iomanip>
#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

#include "layerscan/common/natural_sort.h"
#include "layerscan/inspect/laser_line.h"

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) { return std::chrono::duration<double>(Clock::now() - start).count(); }

}  // namespace

int main(int argc, char** argv) {
  bool json = false;
  double budget_s = 2.0;
  std::vector<std::filesystem::path> directories;
  std::vector<layerscan::inspect::LineMethod> method_list = {layerscan::inspect::LineMethod::kSeed,
                                                             layerscan::inspect::LineMethod::kCentroid,
                                                             layerscan::inspect::LineMethod::kGauss};
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--method") == 0 && i + 1 < argc) {
      const auto method = layerscan::inspect::parse_line_method(argv[++i]);
      if (!method) {
        std::cerr << "bench_line_speed: unknown method " << argv[i] << "\n";
        return 1;
      }
      method_list = {*method};
    } else if (std::strcmp(argv[i], "--json") == 0) {
      json = true;
    } else if (std::strcmp(argv[i], "--seconds") == 0 && i + 1 < argc) {
      budget_s = std::max(0.1, std::atof(argv[++i]));
    } else if (std::strcmp(argv[i], "--dir") == 0 && i + 1 < argc) {
      directories.emplace_back(argv[++i]);
    } else {
      std::cerr
          << "usage: bench_line_speed [--json] [--seconds S] [--method seed|centroid|gauss] [--dir DIRECTORY]...\n";
      return 1;
    }
  }
  if (directories.empty()) {
    const std::filesystem::path scans = std::filesystem::path(LAYERSCAN_SHARED_DATA_DIR) / "scans/seed-report-0508";
    if (!std::filesystem::is_directory(scans)) {
      std::cerr << "bench_line_speed: " << scans << " not found (no shared data); pass --dir\n";
      return 1;
    }
    for (const auto& entry : std::filesystem::directory_iterator(scans)) {
      if (entry.is_directory()) directories.push_back(entry.path());
    }
  }

  cv::setNumThreads(1);  // one core: no OpenCV worker threads

  std::vector<std::filesystem::path> files;
  for (const auto& directory : directories) {
    for (const auto& file : layerscan::list_files_naturally(directory, {".jpg", ".jpeg", ".png"}))
      files.push_back(file);
  }
  std::vector<cv::Mat> frames;
  const auto decode_start = Clock::now();
  for (const auto& file : files) {
    cv::Mat frame = cv::imread(file.string(), cv::IMREAD_COLOR);
    if (frame.empty()) {
      std::cerr << "bench_line_speed: cannot read " << file << "\n";
      return 1;
    }
    frames.push_back(std::move(frame));
  }
  const double decode_s = seconds_since(decode_start);
  if (frames.empty()) {
    std::cerr << "bench_line_speed: no frames\n";
    return 1;
  }

  nlohmann::json report;
  report["frames"] = frames.size();
  report["width_px"] = frames.front().cols;
  report["height_px"] = frames.front().rows;
  report["threads"] = 1;
  report["decode_ms_per_frame"] = 1e3 * decode_s / frames.size();
  report["decode_frames_per_s"] = frames.size() / decode_s;

  // Frames per second of wall time, and per second of this thread's CPU time (the rate on one core when the
  // machine is shared: time spent waiting for the CPU does not count).
  struct Rate {
    double wall = 0.0;
    double cpu = 0.0;
  };
  auto thread_cpu_s = [] {
    timespec now{};
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &now);
    return now.tv_sec + 1e-9 * now.tv_nsec;
  };
  auto measure = [&](auto&& work) {
    long count = 0;
    const auto start = Clock::now();
    const double cpu_start = thread_cpu_s();
    do {
      for (const cv::Mat& frame : frames) {
        work(frame);
        ++count;
      }
    } while (seconds_since(start) < budget_s);
    return Rate{count / seconds_since(start), count / (thread_cpu_s() - cpu_start)};
  };

  // The intensity conversion alone, for reference.
  const Rate intensity_rate = measure([](const cv::Mat& frame) {
    volatile int sink = layerscan::inspect::laser_intensity(frame, layerscan::inspect::LaserChannel::kLuminosity).rows;
    (void)sink;
  });
  report["intensity_only_frames_per_s"] = intensity_rate.wall;
  report["intensity_only_frames_per_cpu_s"] = intensity_rate.cpu;

  // The default seed, and seed without its model refinement (the study's lobe mean alone), for comparison.
  struct Variant {
    layerscan::inspect::LineMethod method;
    bool refine;
  };
  std::vector<Variant> variants;
  for (auto method : method_list) {
    variants.push_back({method, true});
    if (method == layerscan::inspect::LineMethod::kSeed) variants.push_back({method, false});
  }
  nlohmann::json methods = nlohmann::json::array();
  for (const Variant& variant : variants) {
    layerscan::inspect::LineExtractionOptions options;
    options.method = variant.method;
    options.seed_model_refinement = variant.refine;
    const std::string name =
        layerscan::inspect::to_string(variant.method) + (variant.refine ? "" : " (no model refinement)");
    long valid_rows = 0;
    long rows = 0;
    for (const cv::Mat& frame : frames) {
      const auto line = layerscan::inspect::extract_laser_line(frame, options);
      valid_rows += line.valid_count();
      rows += static_cast<long>(line.rows.size());
    }
    const Rate rate = measure([&](const cv::Mat& frame) {
      volatile int sink = layerscan::inspect::extract_laser_line(frame, options).valid_count();
      (void)sink;
    });
    methods.push_back({{"method", name},
                       {"frames_per_s", rate.wall},
                       {"frames_per_cpu_s", rate.cpu},
                       {"cpu_ms_per_frame", 1e3 / rate.cpu},
                       {"valid_row_fraction", static_cast<double>(valid_rows) / rows}});
  }
  report["methods"] = methods;

  if (json) {
    std::cout << report.dump(2) << "\n";
    return 0;
  }
  std::cout << frames.size() << " frames " << frames.front().cols << "x" << frames.front().rows << ", 1 thread\n";
  std::cout << std::fixed << std::setprecision(3)
            << "JPEG decode (excluded below): " << report["decode_ms_per_frame"].get<double>() << " ms/frame ("
            << std::setprecision(0) << report["decode_frames_per_s"].get<double>() << " frames/s)\n";
  std::cout << "intensity conversion only: " << intensity_rate.wall << " frames/s wall, " << intensity_rate.cpu
            << " frames/s CPU\n";
  std::cout << "method                          frames/s(wall)  frames/s(CPU)  CPU ms/frame  valid rows\n";
  for (const auto& m : methods) {
    std::cout << std::left << std::setw(32) << m["method"].get<std::string>() << std::right << std::setprecision(0)
              << std::setw(14) << m["frames_per_s"].get<double>() << std::setw(15)
              << m["frames_per_cpu_s"].get<double>() << std::setprecision(4) << std::setw(14)
              << m["cpu_ms_per_frame"].get<double>() << std::setprecision(3) << std::setw(12)
              << m["valid_row_fraction"].get<double>() << "\n";
  }
  return 0;
}
