#include "layerscan/inspect/height_map.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "layerscan/common/error.h"

namespace layerscan::inspect {

void check_grid_size(double columns, double rows, const std::string& what) {
  if (columns >= 0 && rows >= 0 && columns * rows <= kMaxGridCells) return;
  std::ostringstream message;
  message.precision(12);
  message << what << ": a grid of " << columns << " x " << rows << " cells is more than the "
          << static_cast<long long>(kMaxGridCells) << " allowed";
  throw DataError(message.str());
}

std::string to_string(CellState state) {
  switch (state) {
    case CellState::kValid:
      return "valid";
    case CellState::kOccluded:
      return "occluded";
    case CellState::kNoReference:
      return "no-reference";
    case CellState::kRejected:
      return "rejected";
  }
  return "unknown";
}

StepHeightMap::StepHeightMap(int steps, int rows, double step)
    : step_mm(step),
      height_mm(steps, rows, std::numeric_limits<float>::quiet_NaN()),
      displacement_px(steps, rows, std::numeric_limits<float>::quiet_NaN()),
      state(steps, rows, static_cast<std::uint8_t>(CellState::kNoReference)) {}

int StepHeightMap::count(CellState cell_state) const {
  return static_cast<int>(std::count(state.begin(), state.end(), static_cast<std::uint8_t>(cell_state)));
}

double StepHeightMap::valid_fraction() const {
  const double total = static_cast<double>(state.total());
  return total > 0 ? count(CellState::kValid) / total : 0.0;
}

BedHeightMap BedHeightMap::from_points(const std::vector<Eigen::Vector3d>& points_mm, double cell_mm) {
  BedHeightMap map;
  map.cell_mm = cell_mm;
  if (points_mm.empty()) return map;
  Eigen::Vector2d low = points_mm.front().head<2>();
  Eigen::Vector2d high = low;
  for (const auto& point : points_mm) {
    low = low.cwiseMin(point.head<2>());
    high = high.cwiseMax(point.head<2>());
  }
  map.origin_mm = low;
  const double column_count = std::floor((high.x() - low.x()) / cell_mm + 0.5) + 1;
  const double row_count = std::floor((high.y() - low.y()) / cell_mm + 0.5) + 1;
  {
    std::ostringstream what;
    what << "bed height map of " << high.x() - low.x() << " x " << high.y() - low.y() << " mm at cell_mm " << cell_mm;
    check_grid_size(column_count, row_count, what.str());
  }
  const int columns = static_cast<int>(column_count);
  const int rows = static_cast<int>(row_count);
  cv::Mat1d sum(rows, columns, 0.0);
  map.samples = cv::Mat1w(rows, columns, static_cast<std::uint16_t>(0));
  for (const auto& point : points_mm) {
    const int column = static_cast<int>(std::floor((point.x() - low.x()) / cell_mm + 0.5));
    const int row = static_cast<int>(std::floor((point.y() - low.y()) / cell_mm + 0.5));
    if (column < 0 || row < 0 || column >= columns || row >= rows) continue;
    sum(row, column) += point.z();
    if (map.samples(row, column) < std::numeric_limits<std::uint16_t>::max()) ++map.samples(row, column);
  }
  map.height_mm = cv::Mat1f(rows, columns, std::numeric_limits<float>::quiet_NaN());
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      if (map.samples(row, column) > 0) {
        map.height_mm(row, column) = static_cast<float>(sum(row, column) / map.samples(row, column));
      }
    }
  }
  return map;
}

double BedHeightMap::coverage() const {
  if (samples.empty()) return 0.0;
  return static_cast<double>(cv::countNonZero(samples)) / static_cast<double>(samples.total());
}

ColourScale robust_colour_scale(const cv::Mat1f& values) {
  std::vector<float> finite;
  finite.reserve(values.total());
  for (const float value : values) {
    if (std::isfinite(value)) finite.push_back(value);
  }
  ColourScale scale;
  if (finite.empty()) return scale;
  std::sort(finite.begin(), finite.end());
  scale.min_mm = finite[finite.size() / 100];
  scale.max_mm = finite[finite.size() - 1 - finite.size() / 100];
  if (scale.max_mm - scale.min_mm < 1.0) {
    const double middle = (scale.max_mm + scale.min_mm) / 2.0;
    scale.min_mm = middle - 0.5;
    scale.max_mm = middle + 0.5;
  }
  return scale;
}

namespace {

std::string format_mm(double value) {
  std::ostringstream text;
  text.setf(std::ios::fixed);
  text.precision(std::abs(value) < 10 ? 2 : 1);
  text << value;
  return text.str();
}

}  // namespace

cv::Mat render_height_image(const cv::Mat1f& cells, double column_scale, double row_scale, const ColourScale& scale,
                            const std::string& title) {
  const int image_width = std::max(1, static_cast<int>(std::lround(cells.cols * column_scale)));
  const int image_height = std::max(1, static_cast<int>(std::lround(cells.rows * row_scale)));
  const double span = std::max(1e-9, scale.max_mm - scale.min_mm);

  // Map heights to 0..255 and colour them; invalid cells are painted afterwards.
  cv::Mat1b levels(cells.size(), static_cast<std::uint8_t>(0));
  cv::Mat1b invalid(cells.size(), static_cast<std::uint8_t>(0));
  for (int row = 0; row < cells.rows; ++row) {
    for (int column = 0; column < cells.cols; ++column) {
      const float value = cells(row, column);
      if (!std::isfinite(value)) {
        invalid(row, column) = 255;
        continue;
      }
      const double t = std::clamp((value - scale.min_mm) / span, 0.0, 1.0);
      levels(row, column) = static_cast<std::uint8_t>(std::lround(t * 255.0));
    }
  }
  cv::Mat coloured;
  cv::applyColorMap(levels, coloured, cv::COLORMAP_TURBO);
  coloured.setTo(cv::Scalar(60, 60, 60), invalid);
  cv::Mat body;
  cv::resize(coloured, body, cv::Size(image_width, image_height), 0, 0, cv::INTER_NEAREST);

  // Frame: title above, scale bar to the right.
  constexpr int kMargin = 10;
  constexpr int kTitleHeight = 28;
  constexpr int kBarWidth = 18;
  constexpr int kLabelWidth = 70;
  const int bar_height = std::max(image_height, 120);
  const int canvas_width = kMargin + image_width + 2 * kMargin + kBarWidth + kLabelWidth;
  const int canvas_height = kTitleHeight + std::max(image_height, bar_height) + 2 * kMargin + 18;
  cv::Mat canvas(canvas_height, canvas_width, CV_8UC3, cv::Scalar(255, 255, 255));
  body.copyTo(canvas(cv::Rect(kMargin, kTitleHeight, image_width, image_height)));
  cv::putText(canvas, title, cv::Point(kMargin, 19), cv::FONT_HERSHEY_SIMPLEX, 0.5, cv::Scalar(0, 0, 0), 1,
              cv::LINE_AA);

  const int bar_left = kMargin + image_width + 2 * kMargin;
  cv::Mat1b ramp(bar_height, 1);
  for (int row = 0; row < bar_height; ++row) {
    ramp(row, 0) = static_cast<std::uint8_t>(std::lround(255.0 * (bar_height - 1 - row) / std::max(1, bar_height - 1)));
  }
  cv::Mat ramp_coloured;
  cv::applyColorMap(ramp, ramp_coloured, cv::COLORMAP_TURBO);
  cv::Mat bar;
  cv::resize(ramp_coloured, bar, cv::Size(kBarWidth, bar_height), 0, 0, cv::INTER_NEAREST);
  bar.copyTo(canvas(cv::Rect(bar_left, kTitleHeight, kBarWidth, bar_height)));
  constexpr int kTicks = 5;
  for (int tick = 0; tick < kTicks; ++tick) {
    const double t = static_cast<double>(tick) / (kTicks - 1);
    const int y = kTitleHeight + static_cast<int>(std::lround((1.0 - t) * (bar_height - 1)));
    cv::line(canvas, cv::Point(bar_left + kBarWidth, y), cv::Point(bar_left + kBarWidth + 4, y), cv::Scalar(0, 0, 0));
    cv::putText(canvas, format_mm(scale.min_mm + t * span) + " mm", cv::Point(bar_left + kBarWidth + 6, y + 4),
                cv::FONT_HERSHEY_SIMPLEX, 0.35, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  }
  cv::rectangle(canvas, cv::Rect(kMargin, canvas_height - 16, 12, 10), cv::Scalar(60, 60, 60), cv::FILLED);
  cv::putText(canvas, "no measurement", cv::Point(kMargin + 16, canvas_height - 7), cv::FONT_HERSHEY_SIMPLEX, 0.35,
              cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  return canvas;
}

}  // namespace layerscan::inspect
