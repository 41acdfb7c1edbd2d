#include "layerscan/inspect/camera_calibration.h"

#include <algorithm>
#include <cmath>
#include <iomanip>
#include <numeric>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/common/natural_sort.h"
#include "layerscan/common/text.h"

namespace layerscan::inspect {
namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kDegreesPerRadian = 180.0 / kPi;

std::string board_size_text(const CameraCalibrationOptions& options) {
  return std::to_string(options.board_columns) + "x" + std::to_string(options.board_rows);
}

cv::Mat to_grey(const cv::Mat& image) {
  if (image.channels() == 1) return image;
  cv::Mat grey;
  cv::cvtColor(image, grey, image.channels() == 4 ? cv::COLOR_BGRA2GRAY : cv::COLOR_BGR2GRAY);
  return grey;
}

std::vector<cv::Point3f> board_points_mm(const CameraCalibrationOptions& options) {
  std::vector<cv::Point3f> points;
  for (int row = 0; row < options.board_rows; ++row) {
    for (int column = 0; column < options.board_columns; ++column) {
      points.emplace_back(static_cast<float>(column * options.square_mm), static_cast<float>(row * options.square_mm),
                          0.0f);
    }
  }
  return points;
}

bool find_board(const cv::Mat& grey, const cv::Size& pattern, std::vector<cv::Point2f>& corners) {
  const int flags = cv::CALIB_CB_ADAPTIVE_THRESH | cv::CALIB_CB_NORMALIZE_IMAGE;
  if (!cv::findChessboardCorners(grey, pattern, corners, flags)) return false;
  // Search window: a third of the smallest corner spacing, so the window never reaches a neighbouring corner.
  double spacing = 1e9;
  for (int row = 0; row < pattern.height; ++row) {
    for (int column = 0; column + 1 < pattern.width; ++column) {
      const int index = row * pattern.width + column;
      spacing = std::min(spacing, cv::norm(corners[index + 1] - corners[index]));
    }
  }
  const int half_window = std::clamp(static_cast<int>(spacing / 3.0), 2, 11);
  cv::cornerSubPix(grey, corners, cv::Size(half_window, half_window), cv::Size(-1, -1),
                   cv::TermCriteria(cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 100, 1e-4));
  return true;
}

double mean_corner_spacing_px(const std::vector<cv::Point2f>& corners, const cv::Size& pattern) {
  double sum = 0.0;
  int count = 0;
  for (int row = 0; row < pattern.height; ++row) {
    for (int column = 0; column < pattern.width; ++column) {
      const int index = row * pattern.width + column;
      if (column + 1 < pattern.width) {
        sum += cv::norm(corners[index + 1] - corners[index]);
        ++count;
      }
      if (row + 1 < pattern.height) {
        sum += cv::norm(corners[index + pattern.width] - corners[index]);
        ++count;
      }
    }
  }
  return sum / count;
}

// Relative depth change across the board, from the homography board(mm) -> image. Its third row is the third
// row of [r1 r2 t] up to scale (the camera matrix's third row is (0, 0, 1)), so h31/h33 and h32/h33 are the
// depth gradient over the depth at the board centre: a measure of perspective that needs no focal length.
// Also the scale along the image axes at the board centre, from the homography's Jacobian there.
void measure_homography(const std::vector<cv::Point2f>& corners, const CameraCalibrationOptions& options,
                        CalibrationView& view) {
  const double centre_x = 0.5 * (options.board_columns - 1) * options.square_mm;
  const double centre_y = 0.5 * (options.board_rows - 1) * options.square_mm;
  std::vector<cv::Point2f> board;
  for (const cv::Point3f& point : board_points_mm(options)) {
    board.emplace_back(static_cast<float>(point.x - centre_x), static_cast<float>(point.y - centre_y));
  }
  const cv::Mat homography = cv::findHomography(board, corners);
  if (homography.empty()) return;
  const cv::Matx33d h = cv::Matx33d(homography.ptr<double>()) * (1.0 / homography.at<double>(2, 2));
  const double gradient = std::hypot(h(2, 0), h(2, 1));
  view.perspective = gradient * std::hypot(centre_x, centre_y);
  // d(image)/d(board) at the board centre (board point 0, where the projective denominator is 1).
  const cv::Matx22d jacobian(h(0, 0) - h(0, 2) * h(2, 0), h(0, 1) - h(0, 2) * h(2, 1), h(1, 0) - h(1, 2) * h(2, 0),
                             h(1, 1) - h(1, 2) * h(2, 1));
  const cv::Matx22d board_per_pixel = jacobian.inv();
  // One pixel along x (or y) covers |board_per_pixel * e| mm of the board.
  view.pixels_per_mm_x = 1.0 / std::hypot(board_per_pixel(0, 0), board_per_pixel(1, 0));
  view.pixels_per_mm_y = 1.0 / std::hypot(board_per_pixel(0, 1), board_per_pixel(1, 1));
}

void judge(CameraCalibrationResult& result, const CameraCalibrationOptions& options) {
  CalibrationVerdict& verdict = result.verdict;
  const CameraIntrinsics& camera = result.intrinsics;
  const IntrinsicsDeviations& deviations = result.deviations;
  bool focal = true;

  if (result.max_tilt_deg < options.min_max_tilt_deg) {
    focal = false;
    verdict.reasons.push_back(
        "all boards are within " + format_number(result.max_tilt_deg, 1) +
        " deg of fronto-parallel (need one tilted >= " + format_number(options.min_max_tilt_deg, 0) +
        " deg; tilt from the fitted poses): the focal length trades off against the distance");
  }
  if (result.max_perspective < options.min_perspective) {
    focal = false;
    verdict.reasons.push_back("the board's depth varies by at most " +
                              format_number(100.0 * result.max_perspective, 1) + "% across it in any view (need " +
                              format_number(100.0 * options.min_perspective, 0) +
                              "%): too little perspective to observe the focal length");
  }
  const double relative_focal_std = std::max(deviations.fx_px / camera.fx_px, deviations.fy_px / camera.fy_px);
  if (!(relative_focal_std <= options.max_relative_focal_std)) {
    focal = false;
    verdict.reasons.push_back("fx = " + format_number(camera.fx_px, 0) + " +- " + format_number(deviations.fx_px, 0) +
                              " px: relative standard deviation " + format_number(100.0 * relative_focal_std, 1) +
                              "% > " + format_number(100.0 * options.max_relative_focal_std, 1) + "%");
  }
  bool distortion_plausible = true;
  for (int index : {0, 1, 4}) {
    if (!(std::abs(camera.distortion[index]) <= options.max_abs_radial_coefficient)) {
      distortion_plausible = false;
      const char* name = index == 0 ? "k1" : (index == 1 ? "k2" : "k3");
      verdict.reasons.push_back(std::string(name) + " = " + format_number(camera.distortion[index], 2) +
                                " is not a real lens (|k| > " + format_number(options.max_abs_radial_coefficient, 0) +
                                "): distortion is absorbing the perspective the views do not show");
    }
  }
  if (!distortion_plausible) focal = false;
  verdict.focal_length_determined = focal;
  // Distortion coefficients live in normalised coordinates: they mean nothing without the focal length (and
  // implausible ones already made it undetermined above).
  verdict.distortion_determined = focal;
  verdict.principal_point_determined = focal && deviations.cx_px <= options.max_principal_point_std_px &&
                                       deviations.cy_px <= options.max_principal_point_std_px;
  if (focal && !verdict.principal_point_determined) {
    verdict.reasons.push_back("principal point standard deviation (" + format_number(deviations.cx_px, 1) + ", " +
                              format_number(deviations.cy_px, 1) + ") px exceeds " +
                              format_number(options.max_principal_point_std_px, 0) + " px");
  }

  // Principal point box: when the focal length is determined, three standard deviations of the calibration.
  PrincipalPointRegion& region = result.principal_point;
  const double width = result.image_size.width, height = result.image_size.height;
  region.min_column_px = std::clamp(camera.cx_px - 3.0 * deviations.cx_px, 0.0, width);
  region.max_column_px = std::clamp(camera.cx_px + 3.0 * deviations.cx_px, 0.0, width);
  region.min_row_px = std::clamp(camera.cy_px - 3.0 * deviations.cy_px, 0.0, height);
  region.max_row_px = std::clamp(camera.cy_px + 3.0 * deviations.cy_px, 0.0, height);
  region.bounded_by = "3 standard deviations of the calibration, clipped to the image";
}

// Without a determined focal length the free fit's principal point deviations are conditional on a meaningless
// focal length. Refit with the focal length held across the plausible range instead and take the union of the
// +-3 sigma boxes: that bound holds for any focal length in the swept range (under a k1, k2 radial model).
void sweep_principal_point(CameraCalibrationResult& result, const CameraCalibrationOptions& options,
                           const std::vector<std::vector<cv::Point3f>>& object_points,
                           const std::vector<std::vector<cv::Point2f>>& image_points) {
  PrincipalPointRegion& region = result.principal_point;
  const double width = result.image_size.width, height = result.image_size.height;
  region.fixed_focal_fits.clear();
  double min_column = width, max_column = 0.0, min_row = height, max_row = 0.0;
  for (int step = 0; step < options.sweep_steps; ++step) {
    const double fraction = options.sweep_steps > 1 ? static_cast<double>(step) / (options.sweep_steps - 1) : 0.0;
    const double focal = width * options.sweep_min_focal_per_width *
                         std::pow(options.sweep_max_focal_per_width / options.sweep_min_focal_per_width, fraction);
    cv::Mat camera_matrix =
        (cv::Mat_<double>(3, 3) << focal, 0, 0.5 * width - 0.5, 0, focal, 0.5 * height - 0.5, 0, 0, 1);
    cv::Mat distortion = cv::Mat::zeros(5, 1, CV_64F), deviations, extrinsic_deviations, per_view;
    std::vector<cv::Mat> rotations, translations;
    FixedFocalFit fit;
    fit.focal_px = focal;
    try {
      fit.rms_reprojection_error_px = cv::calibrateCamera(
          object_points, image_points, result.image_size, camera_matrix, distortion, rotations, translations,
          deviations, extrinsic_deviations, per_view,
          cv::CALIB_USE_INTRINSIC_GUESS | cv::CALIB_FIX_FOCAL_LENGTH | cv::CALIB_FIX_K3 | cv::CALIB_ZERO_TANGENT_DIST);
    } catch (const cv::Exception&) {
      continue;  // this focal length admits no fit; the others still bound the point
    }
    fit.cx_px = camera_matrix.at<double>(0, 2);
    fit.cy_px = camera_matrix.at<double>(1, 2);
    fit.cx_std_px = deviations.at<double>(2);
    fit.cy_std_px = deviations.at<double>(3);
    if (!std::isfinite(fit.cx_px) || !std::isfinite(fit.cy_px) || !std::isfinite(fit.cx_std_px) ||
        !std::isfinite(fit.cy_std_px)) {
      continue;
    }
    min_column = std::min(min_column, fit.cx_px - 3.0 * fit.cx_std_px);
    max_column = std::max(max_column, fit.cx_px + 3.0 * fit.cx_std_px);
    min_row = std::min(min_row, fit.cy_px - 3.0 * fit.cy_std_px);
    max_row = std::max(max_row, fit.cy_px + 3.0 * fit.cy_std_px);
    region.fixed_focal_fits.push_back(fit);
  }
  if (region.fixed_focal_fits.empty()) {
    region = {0.0, width, 0.0, height, "the image frame only (no fit with a fixed focal length succeeded)", {}};
    return;
  }
  region.min_column_px = std::clamp(min_column, 0.0, width);
  region.max_column_px = std::clamp(max_column, 0.0, width);
  region.min_row_px = std::clamp(min_row, 0.0, height);
  region.max_row_px = std::clamp(max_row, 0.0, height);
  region.bounded_by = "the union of +-3 sigma boxes of " + std::to_string(region.fixed_focal_fits.size()) +
                      " refits with the focal length held at " +
                      format_number(region.fixed_focal_fits.front().focal_px, 0) + " to " +
                      format_number(region.fixed_focal_fits.back().focal_px, 0) +
                      " px (k1, k2 free: the radial distortion pattern locates its centre), clipped to the image";
}

}  // namespace

std::string CameraCalibrationOptions::check() const {
  if (board_columns < 2) return "board_columns must be >= 2 inner corners (got " + std::to_string(board_columns) + ")";
  if (board_rows < 2) return "board_rows must be >= 2 inner corners (got " + std::to_string(board_rows) + ")";
  if (!(std::isfinite(square_mm) && square_mm > 0.0))
    return "square_mm must be > 0 (got " + std::to_string(square_mm) + ")";
  if (min_views < 1) return "min_views must be >= 1 (got " + std::to_string(min_views) + ")";
  if (!(min_max_tilt_deg >= 0.0 && min_max_tilt_deg < 90.0)) return "min_max_tilt_deg must lie in [0, 90)";
  if (!(min_perspective >= 0.0)) return "min_perspective must be >= 0";
  if (!(max_relative_focal_std > 0.0)) return "max_relative_focal_std must be > 0";
  if (!(max_abs_radial_coefficient > 0.0)) return "max_abs_radial_coefficient must be > 0";
  if (!(max_principal_point_std_px > 0.0)) return "max_principal_point_std_px must be > 0";
  if (!(sweep_min_focal_per_width > 0.0)) return "sweep_min_focal_per_width must be > 0";
  if (!(sweep_max_focal_per_width >= sweep_min_focal_per_width)) {
    return "sweep_max_focal_per_width must be >= sweep_min_focal_per_width";
  }
  if (sweep_steps < 1) return "sweep_steps must be >= 1";
  return {};
}

CameraCalibrationResult calibrate_camera(const std::vector<CalibrationImage>& images,
                                         const CameraCalibrationOptions& options) {
  if (const std::string error = options.check(); !error.empty()) {
    throw ConfigError("camera calibration options: " + error);
  }
  if (images.empty()) throw DataError("camera calibration: no images given");
  const cv::Size pattern(options.board_columns, options.board_rows);
  CameraCalibrationResult result;
  result.image_size = images.front().image.size();

  std::vector<std::vector<cv::Point2f>> image_points;
  std::vector<std::size_t> used_view_indices;
  for (const CalibrationImage& input : images) {
    if (input.image.empty()) throw ImageError(input.name + ": empty image");
    if (input.image.size() != result.image_size) {
      throw ImageError(input.name + ": image is " + std::to_string(input.image.cols) + "x" +
                       std::to_string(input.image.rows) + ", the first one (" + images.front().name + ") is " +
                       std::to_string(result.image_size.width) + "x" + std::to_string(result.image_size.height));
    }
    CalibrationView view;
    view.file = input.name;
    const cv::Mat grey = to_grey(input.image);
    view.found = find_board(grey, pattern, view.corners_px);
    if (view.found) {
      view.pixels_per_mm = mean_corner_spacing_px(view.corners_px, pattern) / options.square_mm;
      measure_homography(view.corners_px, options, view);
      image_points.push_back(view.corners_px);
      used_view_indices.push_back(result.views.size());
    } else {
      view.corners_px.clear();
    }
    result.views.push_back(std::move(view));
  }
  result.views_used = static_cast<int>(image_points.size());
  if (result.views_used < options.min_views) {
    std::string names;
    for (const CalibrationImage& input : images) names += (names.empty() ? "" : ", ") + input.name;
    std::string hint;
    if (result.views_used == 0) {
      // Look for a board of another size in the first image, so a wrong --board gets a concrete suggestion.
      const cv::Mat grey = to_grey(images.front().image);
      std::vector<cv::Point2f> corners;
      // Neighbouring sizes only (each failed search costs about half a second), largest first: OpenCV also finds
      // a smaller grid inside a larger board.
      std::vector<cv::Size> candidates;
      for (int delta_columns = -1; delta_columns <= 1; ++delta_columns) {
        for (int delta_rows = -1; delta_rows <= 1; ++delta_rows) {
          const cv::Size size(pattern.width + delta_columns, pattern.height + delta_rows);
          if (size != pattern && size.width >= 2 && size.height >= 2) candidates.push_back(size);
        }
      }
      std::stable_sort(candidates.begin(), candidates.end(),
                       [](const cv::Size& a, const cv::Size& b) { return a.area() > b.area(); });
      for (const cv::Size& size : candidates) {
        if (cv::findChessboardCorners(
                grey, size, corners,
                cv::CALIB_CB_ADAPTIVE_THRESH | cv::CALIB_CB_NORMALIZE_IMAGE | cv::CALIB_CB_FAST_CHECK)) {
          hint = "; " + images.front().name + " shows a " + std::to_string(size.width) + "x" +
                 std::to_string(size.height) + " board";
          break;
        }
      }
    }
    throw DataError("camera calibration: a " + board_size_text(options) + " chessboard (inner corners) was found in " +
                    std::to_string(result.views_used) + " of " + std::to_string(images.size()) + " images, need " +
                    std::to_string(options.min_views) + " (check the board size" + hint + "; images: " + names + ")");
  }

  // Determined by the corner spacing alone.
  std::vector<double> scales;
  for (std::size_t index : used_view_indices) scales.push_back(result.views[index].pixels_per_mm);
  result.pixels_per_mm = std::accumulate(scales.begin(), scales.end(), 0.0) / scales.size();
  double scatter = 0.0;
  for (double scale : scales) scatter += (scale - result.pixels_per_mm) * (scale - result.pixels_per_mm);
  result.pixels_per_mm_std = scales.size() > 1 ? std::sqrt(scatter / (scales.size() - 1)) : 0.0;
  for (std::size_t index : used_view_indices) {
    result.pixels_per_mm_x += result.views[index].pixels_per_mm_x / used_view_indices.size();
    result.pixels_per_mm_y += result.views[index].pixels_per_mm_y / used_view_indices.size();
  }

  const std::vector<std::vector<cv::Point3f>> object_points(image_points.size(), board_points_mm(options));
  int flags = 0;
  if (options.fix_k3) flags |= cv::CALIB_FIX_K3;
  if (options.zero_tangential) flags |= cv::CALIB_ZERO_TANGENT_DIST;
  cv::Mat camera_matrix, distortion, deviations_intrinsics, deviations_extrinsics, per_view_errors;
  std::vector<cv::Mat> rotations, translations;
  try {
    result.rms_reprojection_error_px =
        cv::calibrateCamera(object_points, image_points, result.image_size, camera_matrix, distortion, rotations,
                            translations, deviations_intrinsics, deviations_extrinsics, per_view_errors, flags,
                            cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 200, 1e-12));
  } catch (const cv::Exception& error) {
    // Degenerate corner sets (e.g. every view identical) make OpenCV's solver give up.
    throw DataError("camera calibration: OpenCV could not calibrate from the " + std::to_string(result.views_used) +
                    " boards found: " + error.msg);
  }

  CameraIntrinsics& camera = result.intrinsics;
  camera.width_px = result.image_size.width;
  camera.height_px = result.image_size.height;
  camera.fx_px = camera_matrix.at<double>(0, 0);
  camera.fy_px = camera_matrix.at<double>(1, 1);
  camera.cx_px = camera_matrix.at<double>(0, 2);
  camera.cy_px = camera_matrix.at<double>(1, 2);
  for (int i = 0; i < 5; ++i)
    camera.distortion[i] = i < static_cast<int>(distortion.total()) ? distortion.at<double>(i) : 0.0;
  IntrinsicsDeviations& deviations = result.deviations;
  const auto deviation = [&](int i) {
    return i < static_cast<int>(deviations_intrinsics.total()) ? deviations_intrinsics.at<double>(i) : 0.0;
  };
  deviations.fx_px = deviation(0);
  deviations.fy_px = deviation(1);
  deviations.cx_px = deviation(2);
  deviations.cy_px = deviation(3);
  for (int i = 0; i < 5; ++i) deviations.distortion[i] = deviation(4 + i);

  std::vector<cv::Vec3d> normals;
  for (std::size_t used = 0; used < used_view_indices.size(); ++used) {
    CalibrationView& view = result.views[used_view_indices[used]];
    view.reprojection_error_px = per_view_errors.at<double>(static_cast<int>(used));
    cv::Mat rotation;
    cv::Rodrigues(rotations[used], rotation);
    const cv::Vec3d normal(rotation.at<double>(0, 2), rotation.at<double>(1, 2), rotation.at<double>(2, 2));
    view.tilt_deg = std::acos(std::clamp(std::abs(normal[2]), 0.0, 1.0)) * kDegreesPerRadian;
    normals.push_back(normal[2] < 0 ? -normal : normal);
    result.max_tilt_deg = std::max(result.max_tilt_deg, view.tilt_deg);
    result.max_perspective = std::max(result.max_perspective, view.perspective);
  }
  for (std::size_t a = 0; a < normals.size(); ++a) {
    for (std::size_t b = a + 1; b < normals.size(); ++b) {
      const double angle = std::acos(std::clamp(normals[a].dot(normals[b]), -1.0, 1.0)) * kDegreesPerRadian;
      result.tilt_spread_deg = std::max(result.tilt_spread_deg, angle);
    }
  }
  judge(result, options);
  if (!result.verdict.focal_length_determined) sweep_principal_point(result, options, object_points, image_points);
  return result;
}

CameraCalibrationResult calibrate_camera_from_folder(const std::filesystem::path& folder,
                                                     const CameraCalibrationOptions& options) {
  const std::vector<std::filesystem::path> files =
      list_files_naturally(folder, {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"});
  if (files.empty()) throw FileError(folder.string() + ": no images (.jpg, .png, .bmp, .tif) in this folder");
  std::vector<CalibrationImage> images;
  for (const std::filesystem::path& file : files) {
    // ImageError naming the file when it is missing, truncated or not an image.
    images.push_back({file.filename().string(), read_image_file(file, ImageRead::kGrey)});
  }
  try {
    return calibrate_camera(images, options);
  } catch (const DataError& error) {
    throw DataError(folder.string() + ": " + error.what());
  } catch (const ImageError& error) {
    throw ImageError(folder.string() + "/" + error.what());
  }
}

std::string CameraCalibrationResult::brief_report() const {
  std::ostringstream text;
  text << views_used << "/" << views.size() << " boards, RMS " << format_number(rms_reprojection_error_px, 3)
       << " px, scale " << format_number(pixels_per_mm, 4) << " +- " << format_number(pixels_per_mm_std, 4)
       << " px/mm; focal length ";
  if (verdict.focal_length_determined) {
    text << "fx " << format_number(intrinsics.fx_px, 1) << " +- " << format_number(deviations.fx_px, 1) << " px";
  } else {
    text << "NOT determined";
  }
  return text.str();
}

std::string CameraCalibrationResult::full_report() const {
  std::ostringstream text;
  text << "view                        found  reproj_px  tilt_deg  perspective  px_per_mm\n";
  for (const CalibrationView& view : views) {
    text << std::left << std::setw(28) << view.file << std::right << std::setw(5) << (view.found ? "yes" : "no");
    if (view.found) {
      text << std::setw(11) << format_number(view.reprojection_error_px, 3) << std::setw(10)
           << format_number(view.tilt_deg, 1) << std::setw(12) << format_number(100.0 * view.perspective, 2) << "%"
           << std::setw(11) << format_number(view.pixels_per_mm, 4);
    }
    text << "\n";
  }
  text << "boards used: " << views_used << " of " << views.size() << ", image " << image_size.width << "x"
       << image_size.height << "\n";
  text << "pixel scale at the board plane: " << format_number(pixels_per_mm, 4) << " px/mm (per-view scatter "
       << format_number(pixels_per_mm_std, 4) << "), from the corner spacing: DETERMINED\n";
  text << "  along image x (columns, the laser displacement): " << format_number(pixels_per_mm_x, 4)
       << " px/mm; along image y (rows): " << format_number(pixels_per_mm_y, 4) << " px/mm\n";
  text << "RMS reprojection error: " << format_number(rms_reprojection_error_px, 3) << " px\n";
  text << "fitted fx, fy: " << format_number(intrinsics.fx_px, 1) << " +- " << format_number(deviations.fx_px, 1)
       << ", " << format_number(intrinsics.fy_px, 1) << " +- " << format_number(deviations.fy_px, 1) << " px\n";
  text << "fitted cx, cy: " << format_number(intrinsics.cx_px, 1) << " +- " << format_number(deviations.cx_px, 1)
       << ", " << format_number(intrinsics.cy_px, 1) << " +- " << format_number(deviations.cy_px, 1) << " px\n";
  text << "fitted k1 k2 p1 p2 k3:";
  for (std::size_t i = 0; i < intrinsics.distortion.size(); ++i) {
    text << " " << format_number(intrinsics.distortion[i], 4) << " +- " << format_number(deviations.distortion[i], 4);
  }
  text << "\n";
  text << "tilts: max " << format_number(max_tilt_deg, 1) << " deg, spread between boards "
       << format_number(tilt_spread_deg, 1) << " deg; max perspective " << format_number(100.0 * max_perspective, 2)
       << "%\n";
  text << "principal point region: columns [" << format_number(principal_point.min_column_px, 1) << ", "
       << format_number(principal_point.max_column_px, 1) << "], rows [" << format_number(principal_point.min_row_px, 1)
       << ", " << format_number(principal_point.max_row_px, 1) << "], bounded by " << principal_point.bounded_by
       << "\n";
  for (const FixedFocalFit& fit : principal_point.fixed_focal_fits) {
    text << "  focal held at " << format_number(fit.focal_px, 0) << " px: principal point ("
         << format_number(fit.cx_px, 1) << " +- " << format_number(fit.cx_std_px, 1) << ", "
         << format_number(fit.cy_px, 1) << " +- " << format_number(fit.cy_std_px, 1) << "), RMS "
         << format_number(fit.rms_reprojection_error_px, 3) << " px\n";
  }
  text << "focal length: " << (verdict.focal_length_determined ? "determined" : "NOT DETERMINED by this view set")
       << "\n";
  text << "distortion: " << (verdict.distortion_determined ? "determined" : "NOT DETERMINED") << "\n";
  text << "principal point: " << (verdict.principal_point_determined ? "determined" : "NOT DETERMINED") << "\n";
  for (const std::string& reason : verdict.reasons) text << "  - " << reason << "\n";
  if (!verdict.focal_length_determined) {
    text << "To determine the focal length, add views with the board tilted 20-45 deg in different directions.\n";
  }
  return text.str();
}

nlohmann::json CameraCalibrationResult::to_json() const {
  nlohmann::json views_json = nlohmann::json::array();
  for (const CalibrationView& view : views) {
    nlohmann::json entry{{"file", view.file}, {"found", view.found}};
    if (view.found) {
      entry["reprojection_error_px"] = view.reprojection_error_px;
      entry["tilt_deg"] = view.tilt_deg;
      entry["perspective"] = view.perspective;
      entry["pixels_per_mm"] = view.pixels_per_mm;
      entry["pixels_per_mm_x"] = view.pixels_per_mm_x;
      entry["pixels_per_mm_y"] = view.pixels_per_mm_y;
    }
    views_json.push_back(entry);
  }
  nlohmann::json fixed_focal_fits_json = nlohmann::json::array();
  for (const FixedFocalFit& fit : principal_point.fixed_focal_fits) {
    fixed_focal_fits_json.push_back({{"focal_px", fit.focal_px},
                                     {"rms_reprojection_error_px", fit.rms_reprojection_error_px},
                                     {"cx_px", fit.cx_px},
                                     {"cy_px", fit.cy_px},
                                     {"cx_std_px", fit.cx_std_px},
                                     {"cy_std_px", fit.cy_std_px}});
  }
  return {
      {"views", views_json},
      {"views_used", views_used},
      {"image_size_px", {image_size.width, image_size.height}},
      {"pixels_per_mm", pixels_per_mm},
      {"pixels_per_mm_std", pixels_per_mm_std},
      {"pixels_per_mm_x", pixels_per_mm_x},
      {"pixels_per_mm_y", pixels_per_mm_y},
      {"rms_reprojection_error_px", rms_reprojection_error_px},
      {"fitted",
       {{"fx_px", intrinsics.fx_px},
        {"fy_px", intrinsics.fy_px},
        {"cx_px", intrinsics.cx_px},
        {"cy_px", intrinsics.cy_px},
        {"distortion", intrinsics.distortion}}},
      {"standard_deviations",
       {{"fx_px", deviations.fx_px},
        {"fy_px", deviations.fy_px},
        {"cx_px", deviations.cx_px},
        {"cy_px", deviations.cy_px},
        {"distortion", deviations.distortion}}},
      {"max_tilt_deg", max_tilt_deg},
      {"tilt_spread_deg", tilt_spread_deg},
      {"max_perspective", max_perspective},
      {"principal_point_region",
       {{"columns_px", {principal_point.min_column_px, principal_point.max_column_px}},
        {"rows_px", {principal_point.min_row_px, principal_point.max_row_px}},
        {"bounded_by", principal_point.bounded_by},
        {"fixed_focal_fits", fixed_focal_fits_json}}},
      {"verdict",
       {{"focal_length_determined", verdict.focal_length_determined},
        {"distortion_determined", verdict.distortion_determined},
        {"principal_point_determined", verdict.principal_point_determined},
        {"reasons", verdict.reasons}}},
  };
}

}  // namespace layerscan::inspect
