#include "layerscan/inspect/camera_calibration.h"

#include <catch2/catch.hpp>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "chessboard_renderer.h"
#include "layerscan/common/error.h"
#include "temp_folder.h"

namespace layerscan::inspect {
namespace {

using Catch::Matchers::Contains;
namespace fs = std::filesystem;

// The message of the exception of type E that `action` throws; "(no exception)" when it throws none.
template <typename E, typename Action>
std::string message_of(Action action) {
  try {
    action();
  } catch (const E& error) {
    return error.what();
  }
  return "(no exception)";
}

CameraIntrinsics synthetic_camera() {
  CameraIntrinsics camera;
  camera.fx_px = 850.0;
  camera.fy_px = 850.0;
  camera.cx_px = 323.4;
  camera.cy_px = 236.8;
  return camera;
}

struct SyntheticPose {
  double tilt_deg, tilt_axis_deg, spin_deg;
  Eigen::Vector3d centre_in_camera;
};

std::vector<CalibrationImage> render_views(const CameraIntrinsics& camera, const std::vector<SyntheticPose>& poses,
                                           int supersampling = 4) {
  std::vector<CalibrationImage> images;
  for (std::size_t i = 0; i < poses.size(); ++i) {
    testing::ChessboardScene scene;
    scene.camera = camera;
    scene.camera_from_board_rotation =
        testing::board_rotation(poses[i].tilt_deg, poses[i].tilt_axis_deg, poses[i].spin_deg);
    testing::centre_board_at(scene, poses[i].centre_in_camera);
    scene.supersampling = supersampling;
    scene.noise_sigma = 1.0;
    scene.noise_seed = i + 1;
    for (const Eigen::Vector2d& corner : testing::chessboard_corners_px(scene)) {
      REQUIRE(corner.x() > 20.0);
      REQUIRE(corner.x() < camera.width_px - 20.0);
      REQUIRE(corner.y() > 20.0);
      REQUIRE(corner.y() < camera.height_px - 20.0);
    }
    images.push_back({"synthetic_" + std::to_string(i) + ".png", testing::render_chessboard(scene)});
  }
  return images;
}

// Boards tilted 15-38 degrees about axes all around: a view set that determines the focal length.
const std::vector<SyntheticPose> kDiversePoses = {
    {0, 0, 0, {0, 0, 100}},     {25, 0, 10, {-8, 4, 105}},     {30, 90, -15, {6, -5, 110}},
    {35, 45, 30, {0, 0, 115}},  {28, 135, -30, {10, 6, 108}},  {20, 180, 5, {-12, -6, 95}},
    {32, 270, 20, {5, 8, 112}}, {25, 225, -10, {-6, -8, 100}}, {38, 315, 45, {0, 3, 120}},
    {15, 30, 60, {8, -3, 98}},  {30, 60, -45, {-10, 5, 110}},  {22, 300, 15, {4, -8, 104}},
};

// Boards lying flat within 3 degrees, like the study's images.
const std::vector<SyntheticPose> kFrontoParallelPoses = {
    {0, 0, 0, {0, 0, 100}},      {2, 30, 20, {-10, 5, 100}},  {3, 120, -35, {12, -6, 100}},
    {1, 200, 50, {-5, -9, 100}}, {2.5, 290, 80, {9, 8, 100}}, {1.5, 75, -60, {3, -2, 100}},
    {3, 160, 10, {-14, 0, 100}}, {2, 340, -20, {15, 4, 100}},
};

TEST_CASE("Synthetic boards at diverse tilts: the focal length is recovered and declared determined",
          "[camera_calibration]") {
  const CameraIntrinsics truth = synthetic_camera();
  const CameraCalibrationResult result = calibrate_camera(render_views(truth, kDiversePoses), {});
  INFO(result.full_report());
  CHECK(result.views_used == static_cast<int>(kDiversePoses.size()));
  CHECK(result.rms_reprojection_error_px < 0.1);
  CHECK(result.intrinsics.fx_px == Approx(truth.fx_px).epsilon(0.01));
  CHECK(result.intrinsics.fy_px == Approx(truth.fy_px).epsilon(0.01));
  CHECK(result.intrinsics.cx_px == Approx(truth.cx_px).margin(3.0));
  CHECK(result.intrinsics.cy_px == Approx(truth.cy_px).margin(3.0));
  CHECK(std::abs(result.intrinsics.distortion[0]) < 0.05);
  CHECK(result.max_tilt_deg == Approx(38.0).margin(1.0));
  CHECK(result.verdict.focal_length_determined);
  CHECK(result.verdict.distortion_determined);
  CHECK(result.verdict.principal_point_determined);
  CHECK(result.verdict.reasons.empty());
  // The true principal point lies in the reported region.
  CHECK(result.principal_point.min_column_px <= truth.cx_px);
  CHECK(result.principal_point.max_column_px >= truth.cx_px);
  CHECK(result.principal_point.min_row_px <= truth.cy_px);
  CHECK(result.principal_point.max_row_px >= truth.cy_px);
}

TEST_CASE("Synthetic boards with lens distortion: focal length and k1 are recovered", "[camera_calibration]") {
  CameraIntrinsics truth = synthetic_camera();
  truth.distortion = {-0.25, 0.1, 0.0, 0.0, 0.0};
  CameraCalibrationOptions options;
  options.fix_k3 = true;
  options.zero_tangential = true;
  const CameraCalibrationResult result = calibrate_camera(render_views(truth, kDiversePoses, 3), options);
  INFO(result.full_report());
  CHECK(result.intrinsics.fx_px == Approx(truth.fx_px).epsilon(0.01));
  CHECK(result.intrinsics.distortion[0] == Approx(-0.25).margin(0.03));
  CHECK(result.verdict.focal_length_determined);
  CHECK(result.verdict.distortion_determined);
}

TEST_CASE("Synthetic fronto-parallel boards: the focal length is declared not determined, px/mm still is",
          "[camera_calibration]") {
  const CameraIntrinsics truth = synthetic_camera();
  const CameraCalibrationResult result = calibrate_camera(render_views(truth, kFrontoParallelPoses), {});
  INFO(result.full_report());
  CHECK(result.views_used == static_cast<int>(kFrontoParallelPoses.size()));
  CHECK_FALSE(result.verdict.focal_length_determined);
  CHECK_FALSE(result.verdict.distortion_determined);
  CHECK_FALSE(result.verdict.reasons.empty());
  // All boards at 100 mm: the scale at the board plane is f / Z = 8.5 px/mm (within 0.3%: the 3 degree tilts).
  CHECK(result.pixels_per_mm == Approx(8.5).epsilon(0.003));
  CHECK(result.pixels_per_mm_x == Approx(8.5).epsilon(0.003));
  CHECK(result.pixels_per_mm_y == Approx(8.5).epsilon(0.003));
  CHECK(result.max_perspective < 0.01);
  // The principal point region from the fixed-focal sweep contains the truth.
  CHECK(result.principal_point.min_column_px <= truth.cx_px);
  CHECK(result.principal_point.max_column_px >= truth.cx_px);
  CHECK(result.principal_point.min_row_px <= truth.cy_px);
  CHECK(result.principal_point.max_row_px >= truth.cy_px);
}

TEST_CASE("The study's chessboards: px/mm is determined, the focal length is not", "[camera_calibration][shared]") {
  const fs::path folder = fs::path(LAYERSCAN_SHARED_DATA_DIR) / "calibration" / "seed-report-chessboard";
  if (!fs::is_directory(folder)) {
    WARN("SKIPPED: shared chessboard images not found at " << folder.string());
    return;
  }
  const CameraCalibrationResult result = calibrate_camera_from_folder(folder, {});
  INFO(result.full_report());
  REQUIRE(result.views.size() == 11);
  CHECK(result.views_used == 11);
  for (const CalibrationView& view : result.views) {
    CHECK(view.found);
    CHECK(view.reprojection_error_px < 0.6);
    CHECK(view.pixels_per_mm == Approx(10.6277).margin(0.08));
  }
  // The study's value is 10.6277 px/mm; our mean over the 11 boards agrees to 0.02 px/mm (0.2%), well inside
  // the per-view scatter.
  CHECK(result.pixels_per_mm == Approx(10.6277).margin(0.02));
  CHECK(result.pixels_per_mm_std < 0.05);
  CHECK(result.pixels_per_mm_x == Approx(10.6277).margin(0.02));
  CHECK(result.pixels_per_mm_y == Approx(10.6277).margin(0.02));
  // OpenCV fits a focal length several times too long with absurd distortion, as in the study (fx ~ 6300).
  CHECK(result.intrinsics.fx_px > 3000.0);
  CHECK(std::abs(result.intrinsics.distortion[1]) > 100.0);
  CHECK_FALSE(result.verdict.focal_length_determined);
  CHECK_FALSE(result.verdict.distortion_determined);
  CHECK_FALSE(result.verdict.principal_point_determined);
  CHECK_THAT(result.full_report(), Contains("NOT DETERMINED"));
  CHECK(result.max_tilt_deg < 15.0);
  CHECK(result.max_perspective < 0.02);
  // The region stays inside the image and says it is not a calibrated bound.
  CHECK(result.principal_point.min_column_px >= 0.0);
  CHECK(result.principal_point.max_column_px <= 640.0);
  CHECK(result.principal_point.min_row_px >= 0.0);
  CHECK(result.principal_point.max_row_px <= 480.0);
  CHECK_THAT(result.principal_point.bounded_by, Contains("focal length held at 320 to 1920 px"));
  CHECK(result.principal_point.fixed_focal_fits.size() == 6);
  // Whatever the focal length, the radial pattern puts the principal point right of and below the image centre,
  // within a box a few tens of pixels wide.
  CHECK(result.principal_point.max_column_px - result.principal_point.min_column_px < 60.0);
  CHECK(result.principal_point.max_row_px - result.principal_point.min_row_px < 80.0);
}

TEST_CASE("Camera calibration rejects bad input with messages naming the folder or file", "[camera_calibration]") {
  const testing::TempFolder temp("layerscan-calib");
  SECTION("missing folder") {
    CHECK_THAT(message_of<FileError>([&] { calibrate_camera_from_folder(temp.path() / "nope", {}); }),
               Contains("nope"));
  }
  SECTION("empty folder") {
    CHECK_THAT(message_of<FileError>([&] { calibrate_camera_from_folder(temp.path(), {}); }),
               Contains(temp.path().string()) && Contains("no images"));
  }
  SECTION("unreadable image") {
    std::ofstream(temp.path() / "broken.jpg") << "not a jpeg";
    CHECK_THAT(message_of<ImageError>([&] { calibrate_camera_from_folder(temp.path(), {}); }), Contains("broken.jpg"));
  }
  SECTION("no boards in the images") {
    const cv::Mat blank(480, 640, CV_8UC1, cv::Scalar(128));
    for (int i = 0; i < 3; ++i) cv::imwrite((temp.path() / ("blank" + std::to_string(i) + ".png")).string(), blank);
    CHECK_THAT(message_of<DataError>([&] { calibrate_camera_from_folder(temp.path(), {}); }),
               Contains(temp.path().string()) && Contains("5x5") && Contains("0 of 3"));
  }
  SECTION("wrong board size") {
    const std::vector<CalibrationImage> images =
        render_views(synthetic_camera(), {kFrontoParallelPoses.begin(), kFrontoParallelPoses.begin() + 3});
    for (const CalibrationImage& image : images) cv::imwrite((temp.path() / image.name).string(), image.image);
    CameraCalibrationOptions options;
    options.board_columns = 6;
    options.board_rows = 4;
    CHECK_THAT(
        message_of<DataError>([&] { calibrate_camera_from_folder(temp.path(), options); }),
        Contains(temp.path().string()) && Contains("6x4") && Contains("board size") && Contains("shows a 5x5 board"));
  }
  SECTION("images of different sizes") {
    std::vector<CalibrationImage> images = render_views(synthetic_camera(), kFrontoParallelPoses);
    cv::resize(images[2].image, images[2].image, cv::Size(320, 240));
    CHECK_THAT(message_of<ImageError>([&] { calibrate_camera(images, {}); }),
               Contains("synthetic_2.png") && Contains("320x240"));
  }
  SECTION("invalid options name the field") {
    CameraCalibrationOptions options;
    options.square_mm = 0.0;
    CHECK_THAT(options.check(), Contains("square_mm"));
    CHECK_THROWS_AS(calibrate_camera(render_views(synthetic_camera(), kFrontoParallelPoses), options), ConfigError);
  }
}

}  // namespace
}  // namespace layerscan::inspect
