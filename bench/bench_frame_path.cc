// The frame path on one core: what a 640x480 colour JPEG snapshot costs from its bytes to bed points, by stage,
// and how long `layerscan --help` takes to start (the process, its shared libraries, the command line).
//
//   bench_frame_path [--json] [--dir FRAMES] [--config PROFILE] [--layerscan BINARY] [--rounds N]
//
// Decoders compared on the same bytes: OpenCV's imdecode (BGR), layerscan's libjpeg decoder (BGR, what
// load_frame and the cameras use) and TurboJPEG straight to grey (JPEG's luma is the study's luminosity,
// 0.299 R + 0.587 G + 0.114 B, so the line extractor reads the same intensities without a colour conversion).
// Extraction + triangulation is `frame_points` with the profile's scanner (the shared study's, by default), on
// the BGR frame and on the grey one. Times are CPU time of this thread per frame (median over the rounds), so
// other load on the machine moves them less than wall time would.
#include <fcntl.h>
#include <spawn.h>
#include <sys/wait.h>
#include <turbojpeg.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <filesystem>
#include <functional>
#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/image_file.h"
#include "layerscan/common/natural_sort.h"
#include "layerscan/inspect/in_situ.h"
#include "layerscan/inspect/scanner_profile.h"

extern char** environ;

namespace {

double thread_cpu_s() {
  timespec now{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &now);
  return static_cast<double>(now.tv_sec) + 1e-9 * static_cast<double>(now.tv_nsec);
}

double median(std::vector<double> values) {
  if (values.empty()) return 0.0;
  std::sort(values.begin(), values.end());
  return values[values.size() / 2];
}

// CPU ms per frame of `work(frame_index)` over all frames, median of `rounds` rounds.
double ms_per_frame(std::size_t frames, int rounds, const std::function<void(std::size_t)>& work) {
  std::vector<double> per_round;
  for (int round = 0; round < rounds; ++round) {
    const double start = thread_cpu_s();
    for (std::size_t i = 0; i < frames; ++i) work(i);
    per_round.push_back(1000.0 * (thread_cpu_s() - start) / static_cast<double>(frames));
  }
  return median(per_round);
}

cv::Mat decode_with_libjpeg(const std::string& bytes) {
  cv::Mat image;
  layerscan::decode_jpeg(bytes, "frame", [&](int width, int height, int channels) {
    image.create(height, width, channels == 1 ? CV_8UC1 : CV_8UC3);
    return image.data;
  });
  return image;
}

cv::Mat decode_with_turbojpeg_grey(tjhandle handle, const std::string& bytes) {
  int width = 0, height = 0, subsampling = 0, colourspace = 0;
  const auto* data = reinterpret_cast<const unsigned char*>(bytes.data());
  if (tjDecompressHeader3(handle, data, bytes.size(), &width, &height, &subsampling, &colourspace) != 0) {
    throw std::runtime_error(std::string("TurboJPEG: ") + tjGetErrorStr2(handle));
  }
  cv::Mat grey(height, width, CV_8UC1);
  if (tjDecompress2(handle, data, bytes.size(), grey.data, width, 0, height, TJPF_GRAY, TJFLAG_ACCURATEDCT) != 0) {
    throw std::runtime_error(std::string("TurboJPEG: ") + tjGetErrorStr2(handle));
  }
  return grey;
}

// Wall-clock ms of `binary --help` from spawn to exit, median of `runs`.
double startup_ms(const std::string& binary, int runs) {
  std::vector<double> times;
  for (int run = 0; run < runs; ++run) {
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_addopen(&actions, 1, "/dev/null", O_WRONLY, 0);
    posix_spawn_file_actions_addopen(&actions, 2, "/dev/null", O_WRONLY, 0);
    std::vector<char*> argv{const_cast<char*>(binary.c_str()), const_cast<char*>("--help"), nullptr};
    const auto start = std::chrono::steady_clock::now();
    pid_t pid = 0;
    if (posix_spawn(&pid, binary.c_str(), &actions, nullptr, argv.data(), environ) != 0) return -1;
    int status = 0;
    waitpid(pid, &status, 0);
    times.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count());
    posix_spawn_file_actions_destroy(&actions);
  }
  return median(times);
}

}  // namespace

int main(int argc, char** argv) {
  std::filesystem::path frames_dir =
      std::filesystem::path(LAYERSCAN_SHARED_DATA_DIR) / "scans" / "seed-report-0508" / "1mmscan_stairs";
  std::filesystem::path config = std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "configs" / "seed-report.json";
  std::string layerscan = LAYERSCAN_BINARY;
  int rounds = 5;
  bool json = false;
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) throw std::runtime_error(arg + " needs a value");
      return argv[++i];
    };
    if (arg == "--dir") {
      frames_dir = value();
    } else if (arg == "--config") {
      config = value();
    } else if (arg == "--layerscan") {
      layerscan = value();
    } else if (arg == "--rounds") {
      rounds = std::max(1, std::stoi(value()));
    } else if (arg == "--json") {
      json = true;
    } else {
      std::cerr << "usage: bench_frame_path [--json] [--dir FRAMES] [--config PROFILE] [--layerscan BINARY] "
                   "[--rounds N]\n";
      return 2;
    }
  }
  if (!std::filesystem::is_directory(frames_dir)) {
    std::cerr << frames_dir << " is absent (../shared/data): no frames to time\n";
    return 1;
  }
  const std::vector<std::filesystem::path> files = layerscan::list_files_naturally(frames_dir, {".jpg", ".jpeg"});
  std::vector<std::string> bytes;
  for (const auto& file : files) bytes.push_back(layerscan::read_file(file));
  const std::size_t n = bytes.size();

  const layerscan::inspect::InSituScanner scanner =
      layerscan::inspect::InSituScanner::from_profile(layerscan::inspect::load_scanner_profile(config));
  const layerscan::inspect::ScanPose pose;
  tjhandle turbo = tjInitDecompress();

  std::vector<cv::Mat> bgr(n), grey(n);
  for (std::size_t i = 0; i < n; ++i) {
    bgr[i] = decode_with_libjpeg(bytes[i]);
    grey[i] = decode_with_turbojpeg_grey(turbo, bytes[i]);
  }
  // The grey decode must see the line where the colour path does: as many points, at the same heights (each
  // frame's median height; the points carry no row, and a row found in one may be dropped in the other).
  std::size_t rows_bgr = 0, rows_grey = 0;
  double largest_difference_mm = 0.0;
  auto median_height = [](const layerscan::inspect::FramePoints& points) {
    std::vector<double> heights;
    for (const auto& point : points.points_mm) heights.push_back(point.z());
    return median(heights);
  };
  for (std::size_t i = 0; i < n; ++i) {
    const auto a = layerscan::inspect::frame_points(bgr[i], pose, scanner);
    const auto b = layerscan::inspect::frame_points(grey[i], pose, scanner);
    rows_bgr += a.points_mm.size();
    rows_grey += b.points_mm.size();
    largest_difference_mm = std::max(largest_difference_mm, std::abs(median_height(a) - median_height(b)));
  }

  volatile std::size_t sink = 0;
  const double opencv_ms = ms_per_frame(n, rounds, [&](std::size_t i) {
    sink = sink + cv::imdecode(std::vector<unsigned char>(bytes[i].begin(), bytes[i].end()), cv::IMREAD_COLOR).cols;
  });
  const double libjpeg_ms =
      ms_per_frame(n, rounds, [&](std::size_t i) { sink = sink + decode_with_libjpeg(bytes[i]).cols; });
  const double turbo_grey_ms =
      ms_per_frame(n, rounds, [&](std::size_t i) { sink = sink + decode_with_turbojpeg_grey(turbo, bytes[i]).cols; });
  const double points_bgr_ms = ms_per_frame(n, rounds, [&](std::size_t i) {
    sink = sink + layerscan::inspect::frame_points(bgr[i], pose, scanner).points_mm.size();
  });
  const double points_grey_ms = ms_per_frame(n, rounds, [&](std::size_t i) {
    sink = sink + layerscan::inspect::frame_points(grey[i], pose, scanner).points_mm.size();
  });
  tjDestroy(turbo);
  const double help_ms = startup_ms(layerscan, 20);

  const double path_today = libjpeg_ms + points_bgr_ms;
  const double path_grey = turbo_grey_ms + points_grey_ms;
  if (json) {
    nlohmann::json out{
        {"frames", n},
        {"frame_size", {bgr.empty() ? 0 : bgr[0].cols, bgr.empty() ? 0 : bgr[0].rows}},
        {"decode_ms", {{"opencv_bgr", opencv_ms}, {"libjpeg_bgr", libjpeg_ms}, {"turbojpeg_grey", turbo_grey_ms}}},
        {"frame_points_ms", {{"bgr", points_bgr_ms}, {"grey", points_grey_ms}}},
        {"path_ms", {{"libjpeg_bgr", path_today}, {"turbojpeg_grey", path_grey}}},
        {"points", {{"bgr", rows_bgr}, {"grey", rows_grey}}},
        {"largest_point_difference_mm", largest_difference_mm},
        {"startup_ms", help_ms}};
    std::cout << out.dump(2) << "\n";
    return 0;
  }
  std::printf("%zu frames %dx%d from %s, CPU ms per frame (median of %d rounds)\n", n, bgr.empty() ? 0 : bgr[0].cols,
              bgr.empty() ? 0 : bgr[0].rows, frames_dir.c_str(), rounds);
  std::printf("  decode   OpenCV imdecode BGR      %6.2f\n", opencv_ms);
  std::printf("  decode   libjpeg BGR (load_frame) %6.2f\n", libjpeg_ms);
  std::printf("  decode   TurboJPEG grey           %6.2f\n", turbo_grey_ms);
  std::printf("  points   frame_points on BGR      %6.2f\n", points_bgr_ms);
  std::printf("  points   frame_points on grey     %6.2f\n", points_grey_ms);
  std::printf("  path     libjpeg BGR + points     %6.2f\n", path_today);
  std::printf("  path     TurboJPEG grey + points  %6.2f\n", path_grey);
  std::printf("  points found: %zu (BGR) / %zu (grey); frame median heights at most %.4f mm apart\n", rows_bgr,
              rows_grey, largest_difference_mm);
  std::printf("start-up  %s --help: %.1f ms wall (median of 20)\n", layerscan.c_str(), help_ms);
  return 0;
}
