#include "layerscan/inspect/job_report.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <map>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/common/text.h"
#include "layerscan/inspect/height_map.h"

namespace layerscan::inspect {

std::string layer_folder_name(const ScanLayer& layer) {
  if (layer.is_reference()) return "reference";
  char name[32];
  std::snprintf(name, sizeof(name), "%04d", layer.index());
  return name;
}

namespace {

constexpr const char* kMeasuredPng = "measured.png";
constexpr const char* kExpectedPng = "expected.png";
constexpr const char* kDeviationPng = "deviation.png";
constexpr const char* kMeasuredTiff = "measured.tiff";
constexpr const char* kExpectedTiff = "expected.tiff";
constexpr const char* kDeviationTiff = "deviation.tiff";

std::string relative_layer_folder(const ScanLayer& layer) {
  std::string path = "layers/";
  path += layer_folder_name(layer);
  return path;
}

nlohmann::json vector_json(const Eigen::Vector2d& value) { return {value.x(), value.y()}; }

nlohmann::json defect_json(const Defect& defect) {
  nlohmann::json json = {{"type", to_string(defect.type)},
                         {"bbox_mm", {defect.bbox_mm[0], defect.bbox_mm[1], defect.bbox_mm[2], defect.bbox_mm[3]}},
                         {"area_mm2", defect.area_mm2},
                         {"max_deviation_mm", defect.max_deviation_mm},
                         {"mean_deviation_mm", defect.mean_deviation_mm},
                         {"centroid_mm", vector_json(defect.centroid_mm)}};
  if (defect.type == DefectType::kLayerShift) json["shift_mm"] = vector_json(defect.shift_mm);
  if (defect.track_id > 0) json["track"] = defect.track_id;  // the id of its entry in "defect_tracks"
  return json;
}

bool has_maps(const LayerResult& layer) { return layer.scanned && !layer.map_size().empty(); }

void write_image(const std::filesystem::path& path, const cv::Mat& image) { write_image_file(path, image); }

void create_folder(const std::filesystem::path& folder, const char* what) {
  std::error_code error;
  std::filesystem::create_directories(folder, error);
  if (error || !std::filesystem::is_directory(folder, error)) {
    std::string message = folder.string();
    message += ": cannot create the ";
    message += what;
    message += ": ";
    message += error ? error.message() : "not a directory";
    throw FileError(message);
  }
}

// Whole-pixel magnification so the longer side of a map is about 480 px (nearest neighbour: no invented detail).
int magnification(const cv::Size& cells) {
  const int longer = std::max({cells.width, cells.height, 1});
  return std::clamp(480 / longer, 1, 40);
}

// Blue (low) through white (0) to red (high), BGR; t in [-1, 1].
cv::Vec3b diverging_colour(double t) {
  t = std::clamp(t, -1.0, 1.0);
  const cv::Vec3d white(255, 255, 255);
  const cv::Vec3d blue(170, 60, 20);
  const cv::Vec3d red(30, 30, 190);
  const cv::Vec3d colour = t < 0 ? white + (blue - white) * (-t) : white + (red - white) * t;
  return cv::Vec3b(static_cast<std::uint8_t>(std::lround(colour[0])), static_cast<std::uint8_t>(std::lround(colour[1])),
                   static_cast<std::uint8_t>(std::lround(colour[2])));
}

const cv::Vec3b kUnmeasured(150, 150, 150);
const cv::Vec3b kUnchecked(45, 45, 45);
const cv::Vec3b kHatchLine(90, 90, 90);
const cv::Vec3b kHatchGround(200, 200, 200);

// Symmetric range of the deviation colour scale: the 99th percentile of |deviation|, at least 1 mm, rounded up
// to half a millimetre so pictures of neighbouring layers usually share it.
double deviation_limit(const cv::Mat1f& deviation) {
  std::vector<float> magnitudes;
  for (const float value : deviation) {
    if (std::isfinite(value)) magnitudes.push_back(std::abs(value));
  }
  if (magnitudes.empty()) return 1.0;
  const auto p99 = magnitudes.begin() + static_cast<std::ptrdiff_t>(magnitudes.size() * 99 / 100);
  std::nth_element(magnitudes.begin(), p99, magnitudes.end());
  return std::max(1.0, std::ceil(*p99 * 2.0) / 2.0);
}

void put_label(cv::Mat& canvas, const std::string& text, cv::Point origin, double scale) {
  int baseline = 0;
  const cv::Size size = cv::getTextSize(text, cv::FONT_HERSHEY_SIMPLEX, scale, 1, &baseline);
  origin.x = std::clamp(origin.x, 0, std::max(0, canvas.cols - size.width - 2));
  origin.y = std::clamp(origin.y, size.height + 2, canvas.rows - baseline - 1);
  cv::rectangle(canvas, cv::Point(origin.x - 1, origin.y - size.height - 2),
                cv::Point(origin.x + size.width + 1, origin.y + baseline), cv::Scalar(255, 255, 255), cv::FILLED);
  cv::putText(canvas, text, origin, cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
}

// deviation.png: diverging map with a symmetric scale bar, the cell states, and each defect outlined and named.
cv::Mat render_deviation_image(const LayerResult& layer, int zoom) {
  const LayerComparison& comparison = layer.comparison;
  const cv::Mat1f& deviation = comparison.deviation_mm;
  const double limit = deviation_limit(deviation);
  const int width = deviation.cols * zoom;
  const int height = deviation.rows * zoom;
  cv::Mat3b body(height, width);
  for (int y = 0; y < height; ++y) {
    const int row = y / zoom;
    for (int x = 0; x < width; ++x) {
      const int column = x / zoom;
      cv::Vec3b colour;
      if (!layer.not_judged.empty() && layer.not_judged(row, column) != 0) {
        colour = ((x + y) % 6 < 2) ? kHatchLine : kHatchGround;
      } else if (!comparison.checked.empty() && comparison.checked(row, column) == 0) {
        colour = kUnchecked;
      } else if (!std::isfinite(deviation(row, column))) {
        colour = kUnmeasured;
      } else {
        colour = diverging_colour(deviation(row, column) / limit);
      }
      body(y, x) = colour;
    }
  }

  constexpr int kMargin = 10;
  constexpr int kTitleHeight = 28;
  constexpr int kBarWidth = 18;
  constexpr int kLabelWidth = 72;
  constexpr int kLegendHeight = 22;
  const int bar_height = std::max(height, 160);
  const int canvas_width = std::max(kMargin + width + 2 * kMargin + kBarWidth + kLabelWidth, 420);
  const int canvas_height = kTitleHeight + bar_height + kMargin + kLegendHeight;
  cv::Mat canvas(canvas_height, canvas_width, CV_8UC3, cv::Scalar(255, 255, 255));
  body.copyTo(canvas(cv::Rect(kMargin, kTitleHeight, width, height)));

  std::string title = "deviation (mm), ";
  title += layer.id.label();
  title += ", z ";
  title += format_number(layer.z_mm, 2);
  title += " mm; x right, y down";
  cv::putText(canvas, title, cv::Point(kMargin, 19), cv::FONT_HERSHEY_SIMPLEX, 0.45, cv::Scalar(0, 0, 0), 1,
              cv::LINE_AA);

  // Defects: bbox_mm runs from the low edge of the first cell to the high edge of the last.
  const Eigen::Vector2d corner = layer.grid.origin_mm - Eigen::Vector2d::Constant(layer.grid.cell_mm / 2);
  const double pixels_per_mm = zoom / layer.grid.cell_mm;
  for (std::size_t i = 0; i < comparison.defects.size(); ++i) {
    const Defect& defect = comparison.defects[i];
    const cv::Point low(kMargin + static_cast<int>(std::lround((defect.bbox_mm[0] - corner.x()) * pixels_per_mm)),
                        kTitleHeight + static_cast<int>(std::lround((defect.bbox_mm[1] - corner.y()) * pixels_per_mm)));
    const cv::Point high(
        kMargin + static_cast<int>(std::lround((defect.bbox_mm[2] - corner.x()) * pixels_per_mm)),
        kTitleHeight + static_cast<int>(std::lround((defect.bbox_mm[3] - corner.y()) * pixels_per_mm)));
    cv::rectangle(canvas, low, high - cv::Point(1, 1), cv::Scalar(0, 0, 0), 2);
    cv::rectangle(canvas, low + cv::Point(2, 2), high - cv::Point(3, 3), cv::Scalar(0, 220, 255), 1);
    std::string label = std::to_string(i + 1);
    label += " ";
    label += to_string(defect.type);
    put_label(canvas, label, cv::Point(low.x, low.y > kTitleHeight + 14 ? low.y - 4 : high.y + 14), 0.4);
  }

  // Scale bar: +limit at the top, -limit at the bottom.
  const int bar_left = kMargin + width + 2 * kMargin;
  for (int y = 0; y < bar_height; ++y) {
    const double t = 1.0 - 2.0 * y / std::max(1, bar_height - 1);
    canvas(cv::Rect(bar_left, kTitleHeight + y, kBarWidth, 1)).setTo(cv::Scalar(diverging_colour(t)));
  }
  cv::rectangle(canvas, cv::Rect(bar_left, kTitleHeight, kBarWidth, bar_height), cv::Scalar(0, 0, 0), 1);
  constexpr int kTicks = 5;
  for (int tick = 0; tick < kTicks; ++tick) {
    const double t = 1.0 - 2.0 * tick / (kTicks - 1);
    const int y = kTitleHeight + static_cast<int>(std::lround((1.0 - t) / 2.0 * (bar_height - 1)));
    cv::line(canvas, cv::Point(bar_left + kBarWidth, y), cv::Point(bar_left + kBarWidth + 4, y), cv::Scalar(0, 0, 0));
    std::string text = t * limit > 0 ? "+" : "";
    text += format_number(t * limit, 2);
    text += " mm";
    cv::putText(canvas, text, cv::Point(bar_left + kBarWidth + 6, y + 4), cv::FONT_HERSHEY_SIMPLEX, 0.35,
                cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  }

  // Legend of the cell states.
  const int legend_y = canvas_height - kLegendHeight + 4;
  int x = kMargin;
  const auto legend = [&](const char* text, cv::Vec3b colour, bool hatched) {
    cv::Mat swatch = canvas(cv::Rect(x, legend_y, 12, 10));
    swatch.setTo(cv::Scalar(colour));
    if (hatched) {
      for (int sy = 0; sy < swatch.rows; ++sy) {
        for (int sx = 0; sx < swatch.cols; ++sx)
          swatch.at<cv::Vec3b>(sy, sx) = (sx + sy) % 6 < 2 ? kHatchLine : kHatchGround;
      }
    }
    cv::rectangle(canvas, cv::Rect(x, legend_y, 12, 10), cv::Scalar(0, 0, 0), 1);
    cv::putText(canvas, text, cv::Point(x + 16, legend_y + 9), cv::FONT_HERSHEY_SIMPLEX, 0.35, cv::Scalar(0, 0, 0), 1,
                cv::LINE_AA);
    int baseline = 0;
    x += 16 + cv::getTextSize(text, cv::FONT_HERSHEY_SIMPLEX, 0.35, 1, &baseline).width + 14;
  };
  legend("no measurement", kUnmeasured, false);
  legend("not checked", kUnchecked, false);
  legend("not judged", kHatchGround, true);
  return canvas;
}

// One colour scale for measured and expected, so the two pictures compare at a glance.
ColourScale shared_scale(const cv::Mat1f& measured, const cv::Mat1f& expected) {
  cv::Mat1f both;
  if (expected.empty() || expected.size() != measured.size()) {
    both = measured;
  } else {
    cv::vconcat(measured, expected, both);
  }
  return robust_colour_scale(both);
}

std::string title_of(const char* what, const LayerResult& layer) {
  std::string title = what;
  title += ", ";
  title += layer.id.label();
  title += ", z ";
  title += format_number(layer.z_mm, 2);
  title += " mm";
  return title;
}

std::string html_escape(const std::string& text) {
  std::string escaped;
  escaped.reserve(text.size());
  for (const char c : text) {
    switch (c) {
      case '&':
        escaped += "&amp;";
        break;
      case '<':
        escaped += "&lt;";
        break;
      case '>':
        escaped += "&gt;";
        break;
      case '"':
        escaped += "&quot;";
        break;
      case '\'':
        escaped += "&#39;";
        break;
      default:
        escaped += c;
    }
  }
  return escaped;
}

// Median |deviation| and coverage versus layer index, defect layers marked.
std::string svg_plot(const std::vector<LayerResult>& layers) {
  std::vector<const LayerResult*> scanned;
  for (const auto& layer : layers) {
    if (has_maps(layer) && !layer.id.is_reference()) scanned.push_back(&layer);
  }
  std::ostringstream svg;
  constexpr double kWidth = 760, kHeight = 280, kLeft = 60, kRight = 60, kTop = 20, kBottom = 40;
  const double plot_width = kWidth - kLeft - kRight;
  const double plot_height = kHeight - kTop - kBottom;
  svg << "<svg width=\"" << kWidth << "\" height=\"" << kHeight << "\" viewBox=\"0 0 " << kWidth << " " << kHeight
      << "\" role=\"img\" aria-label=\"median deviation and "
      << "coverage per layer\">\n";
  svg << "<rect x=\"" << kLeft << "\" y=\"" << kTop << "\" width=\"" << plot_width << "\" height=\"" << plot_height
      << "\" fill=\"#fafafa\" stroke=\"#888\"/>\n";
  if (scanned.empty()) {
    svg << "<text x=\"" << kWidth / 2 << "\" y=\"" << kHeight / 2 << "\" text-anchor=\"middle\">no layer scanned yet"
        << "</text>\n</svg>\n";
    return svg.str();
  }
  const int first = scanned.front()->id.index();
  const int last = std::max(scanned.back()->id.index(), first + 1);
  double max_deviation = 0.2;
  for (const auto* layer : scanned) max_deviation = std::max(max_deviation, layer->comparison.median_abs_deviation_mm);
  max_deviation = std::ceil(max_deviation * 1.1 * 10.0) / 10.0;
  const auto x_of = [&](int index) { return kLeft + plot_width * (index - first) / static_cast<double>(last - first); };
  const auto y_deviation = [&](double mm) { return kTop + plot_height * (1.0 - mm / max_deviation); };
  const auto y_coverage = [&](double fraction) { return kTop + plot_height * (1.0 - fraction); };

  // Axes and ticks.
  for (int tick = 0; tick <= 4; ++tick) {
    const double t = tick / 4.0;
    const double y = kTop + plot_height * (1.0 - t);
    svg << "<line x1=\"" << kLeft << "\" y1=\"" << y << "\" x2=\"" << kLeft + plot_width << "\" y2=\"" << y
        << "\" stroke=\"#ddd\"/>\n";
    svg << "<text x=\"" << kLeft - 6 << "\" y=\"" << y + 4 << "\" text-anchor=\"end\" fill=\"#1f5fbf\">"
        << format_number(t * max_deviation, 2) << "</text>\n";
    svg << "<text x=\"" << kLeft + plot_width + 6 << "\" y=\"" << y + 4 << "\" fill=\"#2a8a2a\">"
        << static_cast<int>(std::lround(t * 100)) << "%</text>\n";
  }
  const int index_step = std::max(1, (last - first) / 10);
  for (int index = first; index <= last; index += index_step) {
    svg << "<text x=\"" << x_of(index) << "\" y=\"" << kTop + plot_height + 16 << "\" text-anchor=\"middle\">" << index
        << "</text>\n";
  }
  svg << "<text x=\"" << kLeft + plot_width / 2 << "\" y=\"" << kHeight - 6
      << "\" text-anchor=\"middle\">layer</text>\n";
  svg << "<text x=\"14\" y=\"" << kTop + plot_height / 2 << "\" transform=\"rotate(-90 14 " << kTop + plot_height / 2
      << ")\" text-anchor=\"middle\" fill=\"#1f5fbf\">median |deviation| (mm)</text>\n";
  svg << "<text x=\"" << kWidth - 8 << "\" y=\"" << kTop + plot_height / 2 << "\" transform=\"rotate(90 " << kWidth - 8
      << " " << kTop + plot_height / 2 << ")\" text-anchor=\"middle\" fill=\"#2a8a2a\">coverage</text>\n";

  // Defect layers: a red band and a marker on top.
  for (const auto* layer : scanned) {
    if (layer->comparison.defects.empty()) continue;
    const double x = x_of(layer->id.index());
    svg << "<line class=\"defect-layer\" x1=\"" << x << "\" y1=\"" << kTop << "\" x2=\"" << x << "\" y2=\""
        << kTop + plot_height << "\" stroke=\"#e33\" stroke-opacity=\"0.35\" stroke-width=\"3\"><title>layer "
        << layer->id.index() << ": " << layer->comparison.defects.size() << " defect(s)</title></line>\n";
    svg << "<path d=\"M " << x - 5 << " " << kTop - 10 << " L " << x + 5 << " " << kTop - 10 << " L " << x << " "
        << kTop - 2 << " Z\" fill=\"#e33\"/>\n";
  }
  std::ostringstream deviation_points, coverage_points;
  for (const auto* layer : scanned) {
    deviation_points << x_of(layer->id.index()) << "," << y_deviation(layer->comparison.median_abs_deviation_mm) << " ";
    coverage_points << x_of(layer->id.index()) << "," << y_coverage(layer->comparison.coverage) << " ";
  }
  svg << "<polyline points=\"" << deviation_points.str()
      << "\" fill=\"none\" stroke=\"#1f5fbf\" stroke-width=\"2\"/>\n";
  svg << "<polyline points=\"" << coverage_points.str()
      << "\" fill=\"none\" stroke=\"#2a8a2a\" stroke-width=\"2\" stroke-dasharray=\"5 3\"/>\n";
  for (const auto* layer : scanned) {
    svg << "<circle cx=\"" << x_of(layer->id.index()) << "\" cy=\""
        << y_deviation(layer->comparison.median_abs_deviation_mm) << "\" r=\"3\" fill=\"#1f5fbf\"><title>layer "
        << layer->id.index() << ": median |deviation| " << format_number(layer->comparison.median_abs_deviation_mm, 3)
        << " mm, coverage " << format_number(100.0 * layer->comparison.coverage, 1) << " %</title></circle>\n";
  }
  svg << "</svg>\n";
  return svg.str();
}

// The defects section: each physical defect once (its layers, largest area and extent, worst deviation), with
// the deviation map of the layer where it was largest.
void html_defects(std::ostringstream& html, const std::vector<LayerResult>& layers,
                  const std::vector<DefectTrack>& tracks) {
  html << "<h2>Defects</h2>\n";
  if (tracks.empty()) {
    html << "<p class=\"none\">No defects found.</p>\n";
    return;
  }
  html << "<table class=\"defects\">\n<tr><th>#</th><th>type</th><th>layers</th><th>seen on</th>"
       << "<th>position (mm)</th><th>extent (mm)</th><th>largest area (mm&sup2;)</th><th>worst deviation (mm)</th>"
       << "<th>deviation map</th></tr>\n";
  for (const DefectTrack& track : tracks) {
    std::string seen;
    for (const int layer : track.seen_on) seen += (seen.empty() ? "" : ", ") + std::to_string(layer);
    const auto largest = std::find_if(layers.begin(), layers.end(), [&](const LayerResult& layer) {
      return !layer.id.is_reference() && layer.id.index() == track.largest_on;
    });
    html << "<tr class=\"defect\"><td class=\"num\">" << track.id << "</td><td>" << html_escape(track.type)
         << "</td><td class=\"num\"><a href=\"#layer-" << track.first_layer << "\">" << track.first_layer << "</a>"
         << (track.last_layer != track.first_layer ? "&ndash;" + std::to_string(track.last_layer) : std::string())
         << " (z " << format_number(track.first_z_mm, 2) << ")</td><td class=\"num\">" << seen
         << "</td><td class=\"num\">" << format_number(track.centroid_mm.x(), 1) << ", "
         << format_number(track.centroid_mm.y(), 1) << "</td><td class=\"num\">"
         << format_number(track.extent_mm[2] - track.extent_mm[0], 1) << " x "
         << format_number(track.extent_mm[3] - track.extent_mm[1], 1) << "</td><td class=\"num\">"
         << format_number(track.max_area_mm2, 1) << "</td><td class=\"num\">"
         << (track.worst_deviation_mm > 0 ? "+" : "") << format_number(track.worst_deviation_mm, 2) << "</td><td>";
    if (largest != layers.end() && has_maps(*largest)) {
      const std::string folder = relative_layer_folder(largest->id);
      html << "<a href=\"" << folder << "/" << kDeviationPng << "\"><img class=\"thumb\" src=\"" << folder << "/"
           << kDeviationPng << "\" alt=\"deviation map of " << largest->id.label() << "\"></a>";
    }
    html << "</td></tr>\n";
  }
  html << "</table>\n";
}

std::string html_report(const JobInfo& info, const std::vector<LayerResult>& layers, const JobSummary& summary,
                        double track_radius_mm) {
  std::ostringstream html;
  html << "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>layerscan: "
       << html_escape(info.job) << "</title>\n<style>\n"
       << "body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1600px}\n"
       << "h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em}\n"
       << "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;"
       << "vertical-align:middle}\n"
       << "th{background:#eee}.info th{width:12em}.num{text-align:right;font-variant-numeric:tabular-nums}\n"
       << ".state-running{color:#b70}.state-finished{color:#272}.state-failed,.state-stopped{color:#c22}\n"
       << ".layer{border-top:1px solid #ccc;margin-top:1em}.images img{max-width:100%;margin:4px;"
       << "image-rendering:pixelated}\n"
       << ".thumb{height:90px;image-rendering:pixelated}.note{color:#555}.none{color:#272}\n"
       << "</style>\n</head>\n<body>\n";
  html << "<h1>layerscan inspection: " << html_escape(info.job) << "</h1>\n";

  int defect_count = 0;
  int scanned_count = 0;
  for (const auto& layer : layers) {
    defect_count += static_cast<int>(layer.comparison.defects.size());
    if (layer.scanned) ++scanned_count;
  }
  const auto row = [&](const char* name, const std::string& value) {
    html << "<tr><th>" << name << "</th><td>" << html_escape(value) << "</td></tr>\n";
  };
  html << "<table class=\"info\">\n";
  html << "<tr><th>state</th><td class=\"state-" << html_escape(summary.state) << "\">" << html_escape(summary.state)
       << (summary.message.empty() ? "" : ": ") << html_escape(summary.message) << "</td></tr>\n";
  if (!info.gcode_file.empty()) row("G-code", info.gcode_file);
  row("model", info.model_file);
  if (!info.model_summary.empty()) row("model check", info.model_summary);
  std::string placement = "centre (";
  placement += format_number(info.model_placement_mm.x(), 2);
  placement += ", ";
  placement += format_number(info.model_placement_mm.y(), 2);
  placement += ", ";
  placement += format_number(info.model_placement_mm.z(), 2);
  placement += ") mm, rotation ";
  placement += format_number(info.model_rotation_deg, 2);
  placement += " deg";
  if (!info.placement_source.empty()) {
    placement += " (";
    placement += info.placement_source;
    placement += ")";
  }
  row("placement", placement);
  row("profile", info.profile);
  row("camera", info.camera);
  row("printer", info.printer);
  row("started", info.started_at);
  std::string layer_text = std::to_string(scanned_count);
  layer_text += " scanned of ";
  layer_text += std::to_string(layers.size());
  layer_text += " inspected";
  if (info.layer_count > 0) {
    layer_text += "; the G-code has ";
    layer_text += std::to_string(info.layer_count);
  }
  row("layers", layer_text);
  for (const UnscannedGroup& group : unscanned_by_reason(layers)) row("not scanned", group.describe());
  for (const std::string& alert : summary.alerts) row("alert", alert);
  std::string print_time = format_number(summary.print_time_s, 1);
  print_time += " s";
  row("print time", print_time);
  std::string overhead = format_number(summary.scan_overhead_s, 1);
  overhead += " s";
  if (summary.print_time_s > 0) {
    overhead += " (";
    overhead += format_number(100.0 * summary.scan_overhead_s / summary.print_time_s, 1);
    overhead += " % of the print time)";
  }
  row("scan overhead", overhead);
  const std::vector<DefectTrack> tracks = defect_tracks(layers, track_radius_mm);
  row("defects",
      std::to_string(tracks.size()) + (defect_count > static_cast<int>(tracks.size())
                                           ? " (" + std::to_string(defect_count) + " sightings over the layers)"
                                           : std::string()));
  html << "</table>\n";

  html << "<h2>Deviation and coverage per layer</h2>\n" << svg_plot(layers);
  html << "<p class=\"note\">Blue: median |measured - expected| on the part (left axis); green, dashed: share of the "
          "checked cells that were measured (right axis); red: layers with defects.</p>\n";

  html_defects(html, layers, tracks);

  html << "<h2>Layers</h2>\n";
  for (const auto& layer : layers) {
    const std::string folder = relative_layer_folder(layer.id);
    html << "<section class=\"layer\" id=\"layer-" << layer.id.marker_value() << "\">\n<h3>";
    if (layer.id.is_reference()) {
      html << "reference";
    } else {
      html << "layer " << layer.id.index();
    }
    html << ", z " << format_number(layer.z_mm, 2) << " mm</h3>\n";
    if (!layer.scanned) {
      html << "<p>not scanned: " << html_escape(layer.unscanned_reason) << "</p>\n";
    } else {
      html << "<p>" << layer.frames << " frames (" << layer.frames_failed << " failed), scan "
           << format_number(layer.scan_seconds, 1) << " s"
           << (layer.estimated_scan_seconds > 0
                   ? " (estimated " + format_number(layer.estimated_scan_seconds, 1) + " s on the real machine)"
                   : std::string())
           << ", coverage " << format_number(100.0 * layer.comparison.coverage, 1) << " %, median deviation "
           << format_number(layer.comparison.median_deviation_mm, 3) << " mm, median |deviation| "
           << format_number(layer.comparison.median_abs_deviation_mm, 3) << " mm, " << layer.comparison.defects.size()
           << " defect(s)</p>\n";
    }
    if (!layer.setup_error.empty())
      html << "<p class=\"note\">setup error: " << html_escape(layer.setup_error) << "</p>\n";
    if (!layer.notes.empty()) {
      html << "<ul class=\"note\">\n";
      for (const auto& note : layer.notes) html << "<li>" << html_escape(note) << "</li>\n";
      html << "</ul>\n";
    }
    if (has_maps(layer)) {
      html << "<div class=\"images\">";
      for (const char* image : {kMeasuredPng, kExpectedPng, kDeviationPng}) {
        html << "<a href=\"" << folder << "/" << image << "\"><img src=\"" << folder << "/" << image << "\" alt=\""
             << image << " of " << layer.id.label() << "\" loading=\"lazy\"></a>";
      }
      html << "</div>\n";
    }
    html << "</section>\n";
  }
  html << "<p class=\"note\">Numbers: <a href=\"report.json\">report.json</a>; per layer: layers/NNNN/layer.json and "
          "float32 TIFF maps (mm, NaN where unmeasured).</p>\n</body>\n</html>\n";
  return html.str();
}

// Binary PLY of the surface's measured cells, coloured by height with the height pictures' colour map.
std::string surface_ply(const GridGeometry& grid, const cv::Mat1f& surface) {
  const ColourScale scale = robust_colour_scale(surface);
  cv::Mat1b ramp(256, 1);
  for (int i = 0; i < 256; ++i) ramp(i, 0) = static_cast<std::uint8_t>(i);
  cv::Mat3b lut;
  cv::applyColorMap(ramp, lut, cv::COLORMAP_TURBO);
  const double span = std::max(1e-9, scale.max_mm - scale.min_mm);

  std::size_t count = 0;
  for (const float value : surface) count += std::isfinite(value) ? 1 : 0;
  std::string ply = "ply\nformat binary_little_endian 1.0\ncomment layerscan cumulative measured surface, mm\n";
  ply += "element vertex ";
  ply += std::to_string(count);
  ply +=
      "\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
      "property uchar blue\nend_header\n";
  static_assert(sizeof(float) == 4);
  ply.reserve(ply.size() + count * 15);
  for (int row = 0; row < surface.rows; ++row) {
    for (int column = 0; column < surface.cols; ++column) {
      const float z = surface(row, column);
      if (!std::isfinite(z)) continue;
      const Eigen::Vector2d xy = grid.centre_of(row, column);
      const float xyz[3] = {static_cast<float>(xy.x()), static_cast<float>(xy.y()), z};
      char bytes[15];
      std::memcpy(bytes, xyz, 12);  // little-endian hosts only (x86-64, arm64)
      const int level = static_cast<int>(std::lround(std::clamp((z - scale.min_mm) / span, 0.0, 1.0) * 255.0));
      const cv::Vec3b bgr = lut(level, 0);
      bytes[12] = static_cast<char>(bgr[2]);
      bytes[13] = static_cast<char>(bgr[1]);
      bytes[14] = static_cast<char>(bgr[0]);
      ply.append(bytes, sizeof(bytes));
    }
  }
  return ply;
}

}  // namespace

std::string JobReportOptions::check() const {
  if (flush_every < 1) return "job report: flush_every must be >= 1";
  if (!(track_radius_mm >= 0)) return "job report: track_radius_mm must be >= 0";
  if (surface_file.empty() || surface_file.find('/') != std::string::npos) {
    return "job report: surface_file must be a plain file name";
  }
  return {};
}

nlohmann::json layer_json(const LayerResult& layer) {
  const cv::Size size = layer.map_size();
  nlohmann::json defects = nlohmann::json::array();
  for (const auto& defect : layer.comparison.defects) defects.push_back(defect_json(defect));
  int not_judged = 0;
  if (!layer.not_judged.empty()) not_judged = cv::countNonZero(layer.not_judged);
  nlohmann::json json = {
      {"index", layer.id.json_index()},
      {"z_mm", layer.z_mm},
      {"scanned", layer.scanned},
      {"unscanned_reason", layer.unscanned_reason},
      {"frames", layer.frames},
      {"frames_failed", layer.frames_failed},
      {"scan_seconds", layer.scan_seconds},
      {"estimated_scan_seconds", layer.estimated_scan_seconds},
      {"grid",
       {{"origin_mm", vector_json(layer.grid.origin_mm)},
        {"cell_mm", layer.grid.cell_mm},
        {"rows", size.height},
        {"cols", size.width}}},
      {"coverage", layer.comparison.coverage},
      {"median_deviation_mm", layer.comparison.median_deviation_mm},
      {"median_abs_deviation_mm", layer.comparison.median_abs_deviation_mm},
      {"surface_median_abs_deviation_mm", layer.comparison.surface_median_abs_deviation_mm},
      {"surface_median_deviation_mm", layer.comparison.surface_median_deviation_mm},
      {"surface_area_mm2", layer.comparison.surface_area_mm2},
      {"shift_mm", vector_json(layer.comparison.shift_mm)},
      {"defects", defects},
      {"notes", layer.notes},
      {"folder", relative_layer_folder(layer.id)},
  };
  if (!layer.setup_error.empty()) json["setup_error"] = layer.setup_error;
  if (!layer.not_judged.empty()) json["not_judged_cells"] = not_judged;
  if (has_maps(layer)) {
    json["images"] = {{"measured", kMeasuredPng},      {"expected", kExpectedPng},
                      {"deviation", kDeviationPng},    {"measured_raw", kMeasuredTiff},
                      {"expected_raw", kExpectedTiff}, {"deviation_raw", kDeviationTiff}};
  } else {
    json["images"] = nlohmann::json::object();
  }
  return json;
}

std::vector<DefectTrack> defect_tracks(const std::vector<LayerResult>& layers, double track_radius_mm) {
  std::vector<const LayerResult*> ordered;
  for (const LayerResult& layer : layers) {
    if (!layer.id.is_reference()) ordered.push_back(&layer);
  }
  std::stable_sort(ordered.begin(), ordered.end(),
                   [](const LayerResult* a, const LayerResult* b) { return a->id.index() < b->id.index(); });
  DefectTracker tracker(track_radius_mm);
  for (const LayerResult* layer : ordered) tracker.add(*layer);
  return tracker.tracks();
}

nlohmann::json report_json(const JobInfo& info, const std::vector<LayerResult>& layers, const JobSummary& summary,
                           double track_radius_mm) {
  nlohmann::json layer_entries = nlohmann::json::array();
  std::map<std::string, int> by_type;
  for (const DefectType type :
       {DefectType::kMissingMaterial, DefectType::kUnderExtrusion, DefectType::kExcess, DefectType::kLayerShift,
        DefectType::kWarping, DefectType::kDetachedPart, DefectType::kHeightDrift}) {
    by_type[to_string(type)] = 0;
  }
  int defect_count = 0;
  int scanned = 0;
  double layer_scan_seconds = 0.0;
  double estimated_scan_seconds = 0.0;
  for (const auto& layer : layers) {
    estimated_scan_seconds += layer.estimated_scan_seconds;
    layer_entries.push_back(layer_json(layer));
    for (const auto& defect : layer.comparison.defects) ++by_type[to_string(defect.type)];
    defect_count += static_cast<int>(layer.comparison.defects.size());
    if (layer.scanned) ++scanned;
    layer_scan_seconds += layer.scan_seconds;
  }
  nlohmann::json tracks = nlohmann::json::array();
  for (const DefectTrack& track : defect_tracks(layers, track_radius_mm)) {
    tracks.push_back({{"id", track.id},
                      {"type", track.type},
                      {"first_layer", track.first_layer},
                      {"last_layer", track.last_layer},
                      {"first_z_mm", track.first_z_mm},
                      {"seen_on", track.seen_on},
                      {"centroid_mm", {track.centroid_mm.x(), track.centroid_mm.y()}},
                      {"extent_mm", track.extent_mm},
                      {"max_area_mm2", track.max_area_mm2},
                      {"largest_on", track.largest_on},
                      {"worst_deviation_mm", track.worst_deviation_mm}});
  }
  nlohmann::json unscanned = nlohmann::json::array();
  for (const UnscannedGroup& group : unscanned_by_reason(layers)) {
    nlohmann::json indices = nlohmann::json::array();
    for (const ScanLayer& layer : group.layers) indices.push_back(layer.json_index());
    unscanned.push_back({{"reason", group.reason}, {"example", group.example}, {"layers", indices}});
  }
  return {
      {"job", info.job},
      {"gcode_file", info.gcode_file},
      {"model",
       {{"file", info.model_file},
        {"summary", info.model_summary},
        {"placement_mm", {info.model_placement_mm.x(), info.model_placement_mm.y(), info.model_placement_mm.z()}},
        {"rotation_deg", info.model_rotation_deg},
        {"placement_source", info.placement_source}}},
      {"profile", info.profile},
      {"camera", info.camera},
      {"printer", info.printer},
      {"started_at", info.started_at},
      {"layer_count", info.layer_count},
      {"state", summary.state},
      {"message", summary.message},
      {"print_time_s", summary.print_time_s},
      {"scan_overhead_s", summary.scan_overhead_s},
      {"layers_printed", summary.layers_printed},
      {"layers_inspected", layers.size()},
      {"layers_scanned", scanned},
      {"layer_scan_seconds", layer_scan_seconds},
      {"layer_estimated_scan_seconds", estimated_scan_seconds},
      {"defect_count", defect_count},
      {"defects_by_type", by_type},
      {"unscanned", unscanned},
      {"alerts", summary.alerts},
      {"defect_tracks", tracks},
      {"layers", layer_entries},
  };
}

std::string UnscannedGroup::describe() const {
  std::string text = layers.size() == 1 ? "layer " : "layers ";
  for (std::size_t i = 0; i < layers.size(); ++i) {
    if (i > 0) text += ", ";
    text += layers[i].is_reference() ? "reference" : std::to_string(layers[i].index());
  }
  return text + ": " + example;
}

std::vector<UnscannedGroup> unscanned_by_reason(const std::vector<LayerResult>& layers) {
  std::vector<UnscannedGroup> groups;
  for (const LayerResult& layer : layers) {
    if (layer.scanned) continue;
    const std::string full = layer.unscanned_reason.empty() ? "no reason recorded" : layer.unscanned_reason;
    const std::string reason = full.substr(0, full.find(" ("));
    auto group =
        std::find_if(groups.begin(), groups.end(), [&](const UnscannedGroup& g) { return g.reason == reason; });
    if (group == groups.end()) group = groups.insert(groups.end(), UnscannedGroup{reason, full, {}});
    group->layers.push_back(layer.id);
  }
  return groups;
}

JobReportWriter::JobReportWriter(std::filesystem::path job_folder, JobInfo info)
    : JobReportWriter(std::move(job_folder), std::move(info), JobReportOptions{}) {}

JobReportWriter::JobReportWriter(std::filesystem::path job_folder, JobInfo info, JobReportOptions options)
    : folder_(std::move(job_folder)), info_(std::move(info)) {
  if (const auto problem = options.check(); !problem.empty()) throw ConfigError(problem);
  flush_every_ = options.flush_every;
  surface_file_ = options.surface_file;
  track_radius_mm_ = options.track_radius_mm;
  create_folder(folder_, "job folder");
  create_folder(folder_ / "layers", "job folder");
}

std::filesystem::path JobReportWriter::layer_folder(const ScanLayer& layer) const {
  return folder_ / "layers" / layer_folder_name(layer);
}

void JobReportWriter::add_layer(const LayerResult& layer) {
  const std::filesystem::path folder = layer_folder(layer.id);
  create_folder(folder, "layer folder");
  if (has_maps(layer)) {
    const cv::Size size = layer.measured_mm.size();
    const auto same_size = [&](const cv::Mat& map, const char* name) {
      if (!map.empty() && map.size() != size) {
        std::string message = layer.id.label();
        message += ": ";
        message += name;
        message += " does not have the measured map's size";
        throw DataError(message);
      }
    };
    same_size(layer.expected_mm, "expected_mm");
    same_size(layer.not_judged, "not_judged");
    same_size(layer.comparison.deviation_mm, "comparison.deviation_mm");
    same_size(layer.comparison.checked, "comparison.checked");
    if (!(layer.grid.cell_mm > 0)) {
      std::string message = layer.id.label();
      message += ": grid.cell_mm must be > 0";
      throw DataError(message);
    }

    const cv::Mat1f nan_map(size, std::numeric_limits<float>::quiet_NaN());
    const cv::Mat1f& expected = layer.expected_mm.empty() ? nan_map : layer.expected_mm;
    const cv::Mat1f& deviation = layer.comparison.deviation_mm.empty() ? nan_map : layer.comparison.deviation_mm;
    const int zoom = magnification(size);
    const ColourScale scale = shared_scale(layer.measured_mm, expected);
    write_image(folder / kMeasuredTiff, layer.measured_mm);
    write_image(folder / kExpectedTiff, expected);
    write_image(folder / kDeviationTiff, deviation);
    write_image(folder / kMeasuredPng,
                render_height_image(layer.measured_mm, zoom, zoom, scale, title_of("measured height (mm)", layer)));
    write_image(folder / kExpectedPng,
                render_height_image(expected, zoom, zoom, scale, title_of("expected height (mm)", layer)));
    LayerResult with_deviation;
    const LayerResult* source = &layer;
    if (layer.comparison.deviation_mm.empty()) {
      with_deviation = layer;
      with_deviation.comparison.deviation_mm = nan_map;
      source = &with_deviation;
    }
    write_image(folder / kDeviationPng, render_deviation_image(*source, zoom));
  }
  write_file_atomically(folder / "layer.json", layer_json(layer).dump(2) + "\n");
  if (has_maps(layer) && !layer.id.is_reference()) update_surface(layer.grid, layer.measured_mm);

  // Keep the numbers only; a layer scanned again replaces its earlier entry.
  LayerResult numbers = layer;
  numbers.grid_size = layer.map_size();
  numbers.measured_mm.release();
  numbers.expected_mm.release();
  numbers.not_judged.release();
  numbers.comparison.deviation_mm.release();
  numbers.comparison.checked.release();
  const auto same_index =
      std::find_if(layers_.begin(), layers_.end(), [&](const LayerResult& kept) { return kept.id == layer.id; });
  if (same_index != layers_.end()) {
    *same_index = std::move(numbers);
  } else {
    layers_.push_back(std::move(numbers));
    std::stable_sort(layers_.begin(), layers_.end(),
                     [](const LayerResult& a, const LayerResult& b) { return a.id < b.id; });
  }
  write_reports();
}

void JobReportWriter::update_surface(const GridGeometry& grid, const cv::Mat1f& measured_mm) {
  if (measured_mm.empty()) return;
  if (surface_mm_.empty()) {
    surface_grid_ = grid;
    surface_mm_ = cv::Mat1f(measured_mm.size(), std::numeric_limits<float>::quiet_NaN());
  }
  const double cell = surface_grid_.cell_mm;
  // The measured map's extent in surface cells (nearest cell when the grids are not aligned or differ in size).
  const Eigen::Vector2d low = (grid.origin_mm - surface_grid_.origin_mm) / cell;
  const Eigen::Vector2d high =
      (grid.centre_of(measured_mm.rows - 1, measured_mm.cols - 1) - surface_grid_.origin_mm) / cell;
  const int first_column = std::min(0, static_cast<int>(std::floor(low.x() + 0.5)));
  const int first_row = std::min(0, static_cast<int>(std::floor(low.y() + 0.5)));
  const int end_column = std::max(surface_mm_.cols, static_cast<int>(std::floor(high.x() + 0.5)) + 1);
  const int end_row = std::max(surface_mm_.rows, static_cast<int>(std::floor(high.y() + 0.5)) + 1);
  if (first_column < 0 || first_row < 0 || end_column > surface_mm_.cols || end_row > surface_mm_.rows) {
    cv::Mat1f grown(end_row - first_row, end_column - first_column, std::numeric_limits<float>::quiet_NaN());
    surface_mm_.copyTo(grown(cv::Rect(-first_column, -first_row, surface_mm_.cols, surface_mm_.rows)));
    surface_mm_ = grown;
    surface_grid_.origin_mm -= Eigen::Vector2d(-first_column, -first_row) * cell;
  }
  for (int row = 0; row < measured_mm.rows; ++row) {
    for (int column = 0; column < measured_mm.cols; ++column) {
      const float value = measured_mm(row, column);
      if (!std::isfinite(value)) continue;
      const Eigen::Vector2d at = (grid.centre_of(row, column) - surface_grid_.origin_mm) / cell;
      const int surface_column = static_cast<int>(std::floor(at.x() + 0.5));
      const int surface_row = static_cast<int>(std::floor(at.y() + 0.5));
      if (surface_column < 0 || surface_row < 0 || surface_column >= surface_mm_.cols ||
          surface_row >= surface_mm_.rows) {
        continue;
      }
      surface_mm_(surface_row, surface_column) = value;
    }
  }
  ++since_flush_;
  std::error_code ignored;
  if (since_flush_ >= flush_every_ || !std::filesystem::exists(folder_ / surface_file_, ignored)) {
    write_surface();
    since_flush_ = 0;
  }
}

void JobReportWriter::write_surface() {
  if (surface_mm_.empty()) return;
  write_file_atomically(folder_ / surface_file_, surface_ply(surface_grid_, surface_mm_));
}

void JobReportWriter::finish(const JobSummary& summary) {
  summary_ = summary;
  write_surface();
  write_reports();
}

void JobReportWriter::update(const JobSummary& summary) {
  summary_ = summary;
  write_reports();
}

void JobReportWriter::write_reports() {
  write_file_atomically(folder_ / "report.json",
                        report_json(info_, layers_, summary_, track_radius_mm_).dump(2) + "\n");
  write_file_atomically(folder_ / "report.html", html_report(info_, layers_, summary_, track_radius_mm_));
}

}  // namespace layerscan::inspect
