// `layerscan extract`: the sub-pixel laser line of single frames, per image row, as text or JSON, with an
// optional overlay of the trace.
#include <spdlog/spdlog.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/frames.h"
#include "layerscan/inspect/laser_line.h"
#include "layerscan/inspect/scanner_profile.h"

namespace layerscan::daemon {
namespace {

struct ExtractArguments {
  std::vector<std::string> images;
  std::string method;   // empty: from the profile (default seed)
  std::string channel;  // empty: from the profile (default luminosity)
  std::string laser_off;
  std::string config;
  std::string overlay;
  bool json = false;
};

// The frame readers' checks (size from the header before decoding, truncation, corrupt JPEG data named by file),
// then colour as cv::imread(IMREAD_COLOR) gave it before.
cv::Mat read_image(const std::string& path) {
  const cv::Mat frame = inspect::load_frame(path);
  if (frame.channels() == 3) return frame;
  cv::Mat colour;
  cv::cvtColor(frame, colour, cv::COLOR_GRAY2BGR);
  return colour;
}

// Where the overlay of image `index` (of `count`) goes: OUT itself for one image, else OUT's stem with a 1-based
// index ("trace.png" -> "trace_001.png", "trace_002.png", ...) in the order the images were given.
std::filesystem::path overlay_path(const std::filesystem::path& out, std::size_t index, std::size_t count) {
  if (count == 1) return out;
  char suffix[32];
  std::snprintf(suffix, sizeof(suffix), "_%03zu", index + 1);
  std::filesystem::path path = out;
  path.replace_filename(out.stem().string() + suffix + out.extension().string());
  return path;
}

inspect::LineExtractionOptions make_options(const ExtractArguments& arguments) {
  inspect::LineExtractionOptions options;
  if (!arguments.config.empty()) {
    const inspect::ScannerProfile profile = inspect::load_scanner_profile(arguments.config);
    log_profile_warnings(profile);
    options = profile.extraction;
  }
  if (!arguments.method.empty()) {
    const auto method = inspect::parse_line_method(arguments.method);
    if (!method) throw ConfigError("--method: unknown method \"" + arguments.method + "\" (seed, centroid, gauss)");
    options.method = *method;
  }
  if (!arguments.channel.empty()) {
    const auto channel = inspect::parse_laser_channel(arguments.channel);
    if (!channel) {
      throw ConfigError("--channel: unknown channel \"" + arguments.channel + "\" (luminosity, red, red-minus-other)");
    }
    options.channel = *channel;
  }
  if (const std::string error = options.check(); !error.empty()) {
    throw ConfigError((arguments.config.empty() ? std::string("extraction options") : arguments.config) +
                      ": extraction: " + error);
  }
  return options;
}

void print_listing(const std::string& image, const inspect::LaserLine& line,
                   const inspect::LineExtractionOptions& options) {
  std::printf("%s: method %s, channel %s, %d of %zu rows valid (%.1f %%)\n", image.c_str(),
              inspect::to_string(line.method).c_str(), inspect::to_string(options.channel).c_str(), line.valid_count(),
              line.rows.size(), 100.0 * line.valid_fraction());
  std::printf("  row  column_px  amplitude  width_px  flags\n");
  for (std::size_t y = 0; y < line.rows.size(); ++y) {
    const inspect::RowMeasurement& row = line.rows[y];
    if (!row.valid) {
      std::printf("%5zu          -  %9.1f         -  no line\n", y, row.amplitude);
      continue;
    }
    std::string flags;
    if (row.saturated) flags += "saturated ";
    if (row.ambiguous) flags += "ambiguous";
    std::printf("%5zu  %9.3f  %9.1f  %8.2f  %s\n", y, row.column_px, row.amplitude, row.width_px, flags.c_str());
  }
}

void run(const ExtractArguments& arguments) {
  // Every named file must exist before any work is done (decoding failures are reported as they are met).
  for (const std::string& image : arguments.images) {
    std::error_code error;
    if (!std::filesystem::is_regular_file(image, error)) throw ImageError(image + ": no such image file");
  }
  const inspect::LineExtractionOptions options = make_options(arguments);
  std::optional<cv::Mat> laser_off;
  if (!arguments.laser_off.empty()) laser_off = read_image(arguments.laser_off);

  for (std::size_t i = 0; i < arguments.images.size(); ++i) {
    const std::string& image = arguments.images[i];
    const cv::Mat frame = read_image(image);
    if (laser_off && laser_off->size() != frame.size()) {
      throw ImageError(arguments.laser_off + ": " + std::to_string(laser_off->cols) + "x" +
                       std::to_string(laser_off->rows) + " does not match " + image + " (" +
                       std::to_string(frame.cols) + "x" + std::to_string(frame.rows) + ")");
    }
    const inspect::LaserLine line = inspect::extract_laser_line(frame, options, laser_off ? &*laser_off : nullptr);

    if (arguments.json) {
      nlohmann::json columns = nlohmann::json::array();
      for (const auto& column : line.columns()) {
        columns.push_back(column ? nlohmann::json(*column) : nlohmann::json(nullptr));
      }
      const nlohmann::ordered_json record = {{"image", image},
                                             {"method", inspect::to_string(line.method)},
                                             {"channel", inspect::to_string(options.channel)},
                                             {"valid_rows", line.valid_count()},
                                             {"columns_px", columns}};
      std::cout << record.dump() << "\n";
    } else {
      print_listing(image, line, options);
    }

    if (!arguments.overlay.empty()) {
      const std::filesystem::path out = overlay_path(arguments.overlay, i, arguments.images.size());
      const cv::Mat overlay = inspect::draw_line_overlay(frame, line);
      write_image_file(out, overlay);
      spdlog::info("{}: overlay written to {}", image, out.string());
    }
  }
  std::cout.flush();
}

}  // namespace

void add_extract_command(CLI::App& app) {
  auto arguments = std::make_shared<ExtractArguments>();
  CLI::App* command = app.add_subcommand(
      "extract",
      "Extract the sub-pixel laser line of each image row: a per-row listing, or with --json one JSON object per "
      "image per line {\"image\", \"method\", \"columns_px\": [x or null per row], ...}");
  command->add_option("images", arguments->images, "Image files (colour or grey; JPEG, PNG, ...)")->required();
  command->add_option("--method", arguments->method, "Estimator (default: the profile's, else seed)")
      ->check(CLI::IsMember({"seed", "centroid", "gauss"}));
  command
      ->add_option("--channel", arguments->channel,
                   "How colour becomes intensity (default: the profile's, else luminosity)")
      ->check(CLI::IsMember({"luminosity", "red", "red-minus-other"}));
  command->add_option("--laser-off", arguments->laser_off,
                      "A laser-off frame of the same scene, subtracted before extraction");
  command->add_option("--config", arguments->config,
                      "Scanner profile (JSON) whose \"extraction\" section sets the options; --method and --channel "
                      "override it");
  command->add_option("--overlay", arguments->overlay,
                      "Write the trace drawn on the image to this PNG (green: valid, yellow: saturated, magenta: "
                      "ambiguous). With several images, the images get OUT's name with _001, _002, ... before the "
                      "extension, in the order given");
  command->add_flag("--json", arguments->json, "One JSON object per image per line on stdout");
  command->callback([arguments] { run(*arguments); });
}

}  // namespace layerscan::daemon
