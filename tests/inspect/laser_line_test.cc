// Laser-line extraction: ground truth on synthetic stripes of known sub-pixel centre, bad arguments, rows
// without laser, double peaks, channel options, and sanity on the shared real scans.
#include "layerscan/inspect/laser_line.h"

#include <algorithm>
#include <catch2/catch.hpp>
#include <cmath>
#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

#include "layerscan/common/error.h"
#include "layerscan/common/natural_sort.h"
#include "stripe_renderer.h"

namespace {

using layerscan::inspect::extract_laser_line;
using layerscan::inspect::LaserChannel;
using layerscan::inspect::LaserLine;
using layerscan::inspect::LineExtractionOptions;
using layerscan::inspect::LineMethod;
using layerscan::testing::render_stripe;
using layerscan::testing::RenderedStripe;
using layerscan::testing::StripeColour;
using layerscan::testing::StripeSpec;

struct Errors {
  double rms_px = 0.0;
  double max_px = 0.0;
  int compared = 0;    // rows with a stripe that were measured
  int with_laser = 0;  // rows with a stripe
};

Errors compare(const LaserLine& line, const RenderedStripe& truth) {
  Errors errors;
  double sum_sq = 0.0;
  for (std::size_t y = 0; y < line.rows.size(); ++y) {
    if (!truth.centres_px[y]) continue;
    ++errors.with_laser;
    if (!line.rows[y].valid) continue;
    const double error = line.rows[y].column_px - *truth.centres_px[y];
    sum_sq += error * error;
    errors.max_px = std::max(errors.max_px, std::abs(error));
    ++errors.compared;
  }
  errors.rms_px = errors.compared ? std::sqrt(sum_sq / errors.compared) : INFINITY;
  return errors;
}

// A 200 px wide frame is enough for one stripe and keeps the rendering quick; 480 rows with a 0.0123 px/row
// drift sample the sub-pixel phase densely.
StripeSpec narrow_spec() {
  StripeSpec spec;
  spec.width_px = 200;
  spec.centre_px = 97.31;
  return spec;
}

LineExtractionOptions with_method(LineMethod method) {
  LineExtractionOptions options;
  options.method = method;
  return options;
}

std::filesystem::path shared_scans() {
  return std::filesystem::path(LAYERSCAN_SHARED_DATA_DIR) / "scans" / "seed-report-0508";
}

}  // namespace

TEST_CASE("line method and channel names round-trip", "[laser_line]") {
  for (LineMethod method : {LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss}) {
    CHECK(layerscan::inspect::parse_line_method(layerscan::inspect::to_string(method)) == method);
  }
  for (LaserChannel channel : {LaserChannel::kLuminosity, LaserChannel::kRed, LaserChannel::kRedMinusOther}) {
    CHECK(layerscan::inspect::parse_laser_channel(layerscan::inspect::to_string(channel)) == channel);
  }
  CHECK(layerscan::inspect::to_string(LineMethod::kSeed) == "seed");
  CHECK(layerscan::inspect::to_string(LaserChannel::kRedMinusOther) == "red-minus-other");
  CHECK_FALSE(layerscan::inspect::parse_line_method("sobel").has_value());
  CHECK_FALSE(layerscan::inspect::parse_line_method("Seed").has_value());
  CHECK_FALSE(layerscan::inspect::parse_laser_channel("green").has_value());
}

TEST_CASE("default options are valid and each invalid field is named", "[laser_line][badarg]") {
  CHECK(LineExtractionOptions{}.check().empty());
  struct Bad {
    const char* field;
    void (*spoil)(LineExtractionOptions&);
  };
  const Bad bad[] = {
      {"min_gradient", [](LineExtractionOptions& o) { o.min_gradient = -1.0; }},
      {"min_gradient", [](LineExtractionOptions& o) { o.min_gradient = NAN; }},
      {"max_edge_separation_px", [](LineExtractionOptions& o) { o.max_edge_separation_px = 0.0; }},
      {"min_peak_contrast", [](LineExtractionOptions& o) { o.min_peak_contrast = -5.0; }},
      {"min_peak_to_noise", [](LineExtractionOptions& o) { o.min_peak_to_noise = INFINITY; }},
      {"centroid_threshold_fraction", [](LineExtractionOptions& o) { o.centroid_threshold_fraction = 1.0; }},
      {"window_half_width_px", [](LineExtractionOptions& o) { o.window_half_width_px = 1; }},
      {"column_min_px", [](LineExtractionOptions& o) { o.column_min_px = -2; }},
      {"column_max_px",
       [](LineExtractionOptions& o) {
         o.column_min_px = 100;
         o.column_max_px = 50;
       }},
      {"ambiguity_ratio", [](LineExtractionOptions& o) { o.ambiguity_ratio = 0.0; }},
      {"saturation_level", [](LineExtractionOptions& o) { o.saturation_level = 300; }},
  };
  const cv::Mat frame = render_stripe(narrow_spec()).frame;
  for (const Bad& b : bad) {
    INFO(b.field);
    LineExtractionOptions options;
    b.spoil(options);
    CHECK_THAT(options.check(), Catch::Contains(b.field));
    CHECK_THROWS_AS(extract_laser_line(frame, options), layerscan::DataError);
    CHECK_THROWS_WITH(extract_laser_line(frame, options), Catch::Contains(b.field));
  }
}

TEST_CASE("bad images are rejected with DataError", "[laser_line][badarg]") {
  const LineExtractionOptions options;
  SECTION("empty") {
    CHECK_THROWS_AS(extract_laser_line(cv::Mat(), options), layerscan::DataError);
    CHECK_THROWS_AS(layerscan::inspect::laser_intensity(cv::Mat(), LaserChannel::kLuminosity), layerscan::DataError);
    CHECK_THROWS_AS(layerscan::inspect::extract_laser_line_from_intensity(cv::Mat(), options), layerscan::DataError);
  }
  SECTION("wrong type") {
    CHECK_THROWS_WITH(extract_laser_line(cv::Mat(10, 10, CV_16UC1, cv::Scalar(0)), options), Catch::Contains("8-bit"));
    CHECK_THROWS_AS(extract_laser_line(cv::Mat(10, 10, CV_32FC1, cv::Scalar(0)), options), layerscan::DataError);
    CHECK_THROWS_AS(extract_laser_line(cv::Mat(10, 10, CV_8UC4, cv::Scalar(0)), options), layerscan::DataError);
    CHECK_THROWS_AS(layerscan::inspect::extract_laser_line_from_intensity(cv::Mat(10, 10, CV_8UC3), options),
                    layerscan::DataError);
  }
  SECTION("laser-off frame of another size or type") {
    const cv::Mat frame(20, 30, CV_8UC3, cv::Scalar(10, 10, 10));
    const cv::Mat smaller(20, 29, CV_8UC3, cv::Scalar(0, 0, 0));
    const cv::Mat grey(20, 30, CV_8UC1, cv::Scalar(0));
    CHECK_THROWS_WITH(extract_laser_line(frame, options, &smaller), Catch::Contains("laser-off"));
    CHECK_THROWS_AS(extract_laser_line(frame, options, &grey), layerscan::DataError);
  }
  SECTION("tiny images are handled, not crashed on") {
    for (const cv::Size size : {cv::Size(1, 1), cv::Size(3, 1), cv::Size(1, 5), cv::Size(6, 2)}) {
      const cv::Mat frame(size, CV_8UC1, cv::Scalar(200));
      for (LineMethod method : {LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss}) {
        const LaserLine line = extract_laser_line(frame, with_method(method));
        CHECK(line.rows.size() == static_cast<std::size_t>(size.height));
        CHECK(line.valid_count() == 0);  // flat: no stripe
      }
    }
  }
}

TEST_CASE("seed meets the sub-pixel accuracy target on synthetic stripes", "[laser_line][accuracy]") {
  const double sigma = GENERATE(1.0, 1.5, 2.0, 3.0);
  const double noise = GENERATE(0.0, 1.0, 2.0, 5.0);
  const bool saturated = GENERATE(false, true);
  const int jpeg_quality = GENERATE(0, 90);
  StripeSpec spec = narrow_spec();
  spec.sigma_px = sigma;
  spec.noise_sigma = noise;
  spec.amplitude = saturated ? 420.0 : 150.0;  // 420 + 20 background clips the core over ~2 sigma
  spec.jpeg_quality = jpeg_quality;
  spec.noise_seed = 7;
  const RenderedStripe truth = render_stripe(spec);
  const LaserLine line = extract_laser_line(truth.frame, LineExtractionOptions{});
  const Errors errors = compare(line, truth);
  INFO("sigma " << sigma << " noise " << noise << " saturated " << saturated << " jpeg " << jpeg_quality << ": rms "
                << errors.rms_px << " px, max " << errors.max_px << " px, " << errors.compared << "/"
                << errors.with_laser << " rows");
  CHECK(errors.compared == errors.with_laser);  // every row with a stripe is measured
  CHECK(errors.rms_px <= (noise <= 2.0 ? 0.05 : 0.10));
  if (saturated) {
    int flagged = 0;
    for (const auto& row : line.rows) flagged += row.saturated;
    CHECK(flagged > 400);
  }
}

TEST_CASE("seed follows a sinusoidal drift and a red stripe in a colour frame", "[laser_line][accuracy]") {
  StripeSpec spec = narrow_spec();
  spec.drift_px_per_row = 0.0;
  spec.sine_amplitude_px = 2.3;
  spec.sine_period_rows = 61.0;
  spec.noise_sigma = 1.0;
  spec.sigma_px = GENERATE(1.2, 2.5);
  spec.colour = StripeColour::Red;
  spec.amplitude = 230.0;
  const RenderedStripe truth = render_stripe(spec);
  for (LaserChannel channel : {LaserChannel::kLuminosity, LaserChannel::kRed, LaserChannel::kRedMinusOther}) {
    LineExtractionOptions options;
    options.channel = channel;
    const Errors errors = compare(extract_laser_line(truth.frame, options), truth);
    INFO(layerscan::inspect::to_string(channel) << " sigma " << spec.sigma_px << ": rms " << errors.rms_px);
    CHECK(errors.compared == errors.with_laser);
    // Vertical smoothing of a curving line costs a little; the luminosity sees only 0.299 of the red stripe.
    CHECK(errors.rms_px <= 0.06);
  }
}

TEST_CASE("centroid and gauss estimators on synthetic stripes", "[laser_line][accuracy]") {
  const LineMethod method = GENERATE(LineMethod::kCentroid, LineMethod::kGauss);
  const double sigma = GENERATE(1.0, 2.0, 3.0);
  const double noise = GENERATE(0.0, 2.0, 5.0);
  const bool saturated = GENERATE(false, true);
  const int jpeg_quality = GENERATE(0, 90);
  StripeSpec spec = narrow_spec();
  spec.sigma_px = sigma;
  spec.noise_sigma = noise;
  spec.amplitude = saturated ? 420.0 : 150.0;
  spec.jpeg_quality = jpeg_quality;
  const RenderedStripe truth = render_stripe(spec);
  const Errors errors = compare(extract_laser_line(truth.frame, with_method(method)), truth);
  INFO(layerscan::inspect::to_string(method) << " sigma " << sigma << " noise " << noise << " saturated " << saturated
                                             << " jpeg " << jpeg_quality << ": rms " << errors.rms_px);
  CHECK(errors.compared == errors.with_laser);
  // Measured (bench_line_accuracy): the centroid's threshold makes it phase-biased at sigma 1 (~0.1 px);
  // gauss is within 0.03 px up to noise 2 and 0.07 px at noise 5.
  if (method == LineMethod::kCentroid) {
    CHECK(errors.rms_px <= 0.13);
  } else {
    CHECK(errors.rms_px <= (noise <= 2.0 ? 0.04 : 0.09));
  }
}

TEST_CASE("rows without laser are invalid, never filled from neighbours", "[laser_line]") {
  const LineMethod method = GENERATE(LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss);
  const double noise = GENERATE(0.0, 2.0, 5.0);
  StripeSpec spec = narrow_spec();
  spec.laser_row_begin = 100;
  spec.laser_row_end = 300;
  spec.noise_sigma = noise;
  spec.jpeg_quality = 90;
  const RenderedStripe truth = render_stripe(spec);
  const LaserLine line = extract_laser_line(truth.frame, with_method(method));
  INFO(layerscan::inspect::to_string(method) << " noise " << noise);
  REQUIRE(line.rows.size() == 480);
  int dark_valid = 0;
  int lit_valid = 0;
  for (int y = 0; y < 480; ++y) {
    const bool lit = y >= 100 && y < 300;
    (lit ? lit_valid : dark_valid) += line.rows[y].valid;
  }
  CHECK(dark_valid == 0);
  CHECK(lit_valid == 200);
  CHECK(line.valid_count() == 200);
  CHECK(line.valid_fraction() == Approx(200.0 / 480.0));
  const auto columns = line.columns();
  CHECK_FALSE(columns[99].has_value());
  CHECK(columns[100].has_value());
  CHECK_FALSE(columns[300].has_value());
}

TEST_CASE("a dark frame and a flat bright frame give no line", "[laser_line]") {
  const LineMethod method = GENERATE(LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss);
  for (int level : {0, 128, 255}) {
    const cv::Mat frame(120, 160, CV_8UC1, cv::Scalar(level));
    CHECK(extract_laser_line(frame, with_method(method)).valid_count() == 0);
  }
}

TEST_CASE("double peaks: the strongest stripe is measured and the row flagged ambiguous", "[laser_line]") {
  const LineMethod method = GENERATE(LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss);
  INFO(layerscan::inspect::to_string(method));
  StripeSpec spec = narrow_spec();
  spec.noise_sigma = 1.0;
  spec.second_peak_offset_px = 40.0;  // a reflection 40 px to the right

  SECTION("comparable reflection") {
    spec.second_peak_ratio = 0.7;
    const RenderedStripe truth = render_stripe(spec);
    const LaserLine line = extract_laser_line(truth.frame, with_method(method));
    int ambiguous = 0;
    for (const auto& row : line.rows) ambiguous += row.ambiguous;
    CHECK(ambiguous == 480);
    const Errors errors = compare(line, truth);
    CHECK(errors.compared == 480);
    CHECK(errors.max_px < 0.5);  // on the true stripe, not the reflection
  }
  SECTION("weak reflection is not ambiguous") {
    spec.second_peak_ratio = 0.25;
    const LaserLine line = extract_laser_line(render_stripe(spec).frame, with_method(method));
    for (const auto& row : line.rows) REQUIRE_FALSE(row.ambiguous);
  }
  SECTION("a reflection stronger than the stripe wins and is flagged") {
    spec.second_peak_ratio = 1.4;
    const RenderedStripe truth = render_stripe(spec);
    const LaserLine line = extract_laser_line(truth.frame, with_method(method));
    int on_reflection = 0;
    for (std::size_t y = 0; y < line.rows.size(); ++y) {
      CHECK(line.rows[y].ambiguous);
      on_reflection += line.rows[y].valid && std::abs(line.rows[y].column_px - (*truth.centres_px[y] + 40.0)) < 0.5;
    }
    CHECK(on_reflection == 480);
  }
}

TEST_CASE("a stripe too wide for max_edge_separation_px is rejected by seed", "[laser_line]") {
  StripeSpec spec = narrow_spec();
  spec.sigma_px = 3.0;
  const cv::Mat frame = render_stripe(spec).frame;
  LineExtractionOptions options;
  CHECK(extract_laser_line(frame, options).valid_count() == 480);
  options.max_edge_separation_px = 4.0;  // edges of a sigma-3 stripe are ~6.3 px apart
  const LaserLine line = extract_laser_line(frame, options);
  CHECK(line.valid_count() == 0);
  CHECK(line.rows[200].edge_separation_px > 4.0);
  options = LineExtractionOptions{};
  options.min_gradient = 5000.0;  // more than this stripe's Sobel response
  CHECK(extract_laser_line(frame, options).valid_count() == 0);
}

TEST_CASE("channel options: luminosity weights, red and red-minus-other", "[laser_line]") {
  SECTION("luminosity uses 0.299 R + 0.587 G + 0.114 B") {
    cv::Mat frame(1, 4, CV_8UC3);
    frame.at<cv::Vec3b>(0, 0) = {200, 0, 0};  // B
    frame.at<cv::Vec3b>(0, 1) = {0, 200, 0};  // G
    frame.at<cv::Vec3b>(0, 2) = {0, 0, 200};  // R
    frame.at<cv::Vec3b>(0, 3) = {100, 150, 200};
    const cv::Mat luminosity = layerscan::inspect::laser_intensity(frame, LaserChannel::kLuminosity);
    REQUIRE(luminosity.type() == CV_8UC1);
    CHECK(std::abs(luminosity.at<unsigned char>(0, 0) - 0.114 * 200) <= 1.0);
    CHECK(std::abs(luminosity.at<unsigned char>(0, 1) - 0.587 * 200) <= 1.0);
    CHECK(std::abs(luminosity.at<unsigned char>(0, 2) - 0.299 * 200) <= 1.0);
    CHECK(std::abs(luminosity.at<unsigned char>(0, 3) - (0.114 * 100 + 0.587 * 150 + 0.299 * 200)) <= 1.0);
    const cv::Mat red = layerscan::inspect::laser_intensity(frame, LaserChannel::kRed);
    CHECK(red.at<unsigned char>(0, 3) == 200);
    const cv::Mat red_minus = layerscan::inspect::laser_intensity(frame, LaserChannel::kRedMinusOther);
    CHECK(red_minus.at<unsigned char>(0, 3) == 200 - 125);
    CHECK(red_minus.at<unsigned char>(0, 1) == 0);  // clamped, not wrapped
  }
  SECTION("a grey frame is its own intensity, whatever the channel") {
    const cv::Mat grey(3, 3, CV_8UC1, cv::Scalar(77));
    const cv::Mat intensity = layerscan::inspect::laser_intensity(grey, LaserChannel::kRedMinusOther);
    CHECK(cv::countNonZero(intensity != 77) == 0);
    CHECK(intensity.data != grey.data);  // a copy the caller may modify
  }
  SECTION("red-minus-other ignores white light that outshines the laser in luminosity") {
    StripeSpec spec = narrow_spec();
    spec.colour = StripeColour::Red;
    spec.amplitude = 180.0;
    spec.noise_sigma = 1.0;
    spec.white_distractor_column_px = 160.0;  // white: 120 in every channel, luminosity 120 > 0.299 * 180
    spec.white_distractor_amplitude = 120.0;
    const RenderedStripe truth = render_stripe(spec);
    LineExtractionOptions options;
    options.channel = LaserChannel::kLuminosity;
    const Errors luminosity = compare(extract_laser_line(truth.frame, options), truth);
    CHECK(luminosity.max_px > 30.0);  // it locks onto the white stripe
    for (LaserChannel channel : {LaserChannel::kRed, LaserChannel::kRedMinusOther}) {
      options.channel = channel;
      const LaserLine line = extract_laser_line(truth.frame, options);
      const Errors errors = compare(line, truth);
      INFO(layerscan::inspect::to_string(channel));
      CHECK(errors.compared == 480);
      CHECK(errors.rms_px < 0.05);
      if (channel == LaserChannel::kRedMinusOther) CHECK_FALSE(line.rows[240].ambiguous);
    }
  }
}

TEST_CASE("laser-off subtraction removes steady light", "[laser_line]") {
  StripeSpec spec = narrow_spec();
  spec.colour = StripeColour::White;
  spec.white_distractor_column_px = 40.0;
  spec.white_distractor_amplitude = 220.0;  // brighter than the laser (150)
  spec.noise_sigma = 1.0;
  const RenderedStripe on = render_stripe(spec);
  spec.laser_row_begin = 0;
  spec.laser_row_end = 0;  // no laser rows: the same scene with the laser off (same noise draws)
  const RenderedStripe off = render_stripe(spec);
  const LineExtractionOptions options;
  CHECK(compare(extract_laser_line(on.frame, options), on).max_px > 30.0);
  const Errors errors = compare(extract_laser_line(on.frame, options, &off.frame), on);
  CHECK(errors.compared == 480);
  CHECK(errors.rms_px < 0.06);
}

TEST_CASE("the column range restricts the search", "[laser_line]") {
  StripeSpec spec = narrow_spec();
  spec.white_distractor_column_px = 170.0;
  spec.white_distractor_amplitude = 220.0;
  const RenderedStripe truth = render_stripe(spec);
  LineExtractionOptions options;
  CHECK(compare(extract_laser_line(truth.frame, options), truth).max_px > 30.0);
  options.column_min_px = 60;
  options.column_max_px = 140;
  const Errors errors = compare(extract_laser_line(truth.frame, options), truth);
  CHECK(errors.compared == 480);
  CHECK(errors.rms_px < 0.05);
}

TEST_CASE("the overlay marks valid rows on a colour copy", "[laser_line]") {
  StripeSpec spec = narrow_spec();
  spec.laser_row_begin = 10;
  spec.laser_row_end = 400;
  const RenderedStripe truth = render_stripe(spec);
  const LaserLine line = extract_laser_line(truth.frame, LineExtractionOptions{});
  const cv::Mat overlay = layerscan::inspect::draw_line_overlay(truth.frame, line);
  REQUIRE(overlay.type() == CV_8UC3);
  REQUIRE(overlay.size() == truth.frame.size());
  const int x = static_cast<int>(std::lround(line.rows[200].column_px));
  CHECK(overlay.at<cv::Vec3b>(200, x) == cv::Vec3b(0, 255, 0));
  CHECK(overlay.at<cv::Vec3b>(450, x)[0] == overlay.at<cv::Vec3b>(450, x)[1]);  // untouched grey where invalid
  CHECK_THROWS_AS(layerscan::inspect::draw_line_overlay(cv::Mat(), line), layerscan::DataError);
}

TEST_CASE("real scans: the reference line is complete and near-vertical, the stairs displace it",
          "[laser_line][real]") {
  const auto scans = shared_scans();
  if (!std::filesystem::is_directory(scans)) {
    WARN("shared data not found at " << scans.string() << ": real-scan checks skipped");
    return;
  }
  const auto reference = layerscan::list_files_naturally(scans / "05.08.24.Reference_Scan", {".jpg"});
  const auto stairs = layerscan::list_files_naturally(scans / "1mmscan_stairs", {".jpg"});
  REQUIRE(reference.size() == 65);
  REQUIRE(stairs.size() == 65);
  const LineExtractionOptions options;
  int frames_with_object = 0;
  for (std::size_t i = 0; i < reference.size(); i += 4) {
    INFO(reference[i].string());
    const cv::Mat reference_frame = cv::imread(reference[i].string(), cv::IMREAD_COLOR);
    REQUIRE_FALSE(reference_frame.empty());
    const LaserLine line = extract_laser_line(reference_frame, options);
    CHECK(line.valid_fraction() >= 0.98);
    // Near-vertical: a straight line x = a + b y fits the bare bed to well under a pixel.
    double sy = 0, sx = 0, syy = 0, sxy = 0;
    int n = 0;
    for (std::size_t y = 0; y < line.rows.size(); ++y) {
      if (!line.rows[y].valid) continue;
      sy += y;
      sx += line.rows[y].column_px;
      syy += static_cast<double>(y) * y;
      sxy += y * line.rows[y].column_px;
      ++n;
    }
    const double slope = (n * sxy - sy * sx) / (n * syy - sy * sy);
    const double intercept = (sx - slope * sy) / n;
    double sum_sq = 0.0;
    for (std::size_t y = 0; y < line.rows.size(); ++y) {
      if (!line.rows[y].valid) continue;
      const double residual = line.rows[y].column_px - (intercept + slope * y);
      sum_sq += residual * residual;
    }
    CHECK(std::abs(slope) < 0.02);
    CHECK(std::sqrt(sum_sq / n) < 1.0);
    CHECK(intercept > 250.0);
    CHECK(intercept < 350.0);

    // The paired stairs frame: rows on the object move to smaller columns than the frame's bed rows (the bed
    // itself has drifted by a few pixels between the two scans, so shifts are taken against the median shift).
    const LaserLine object = extract_laser_line(cv::imread(stairs[i].string(), cv::IMREAD_COLOR), options);
    CHECK(object.valid_fraction() >= 0.9);
    std::vector<double> shifts;
    for (std::size_t y = 0; y < line.rows.size(); ++y) {
      if (line.rows[y].valid && object.rows[y].valid) {
        shifts.push_back(object.rows[y].column_px - line.rows[y].column_px);
      }
    }
    REQUIRE(shifts.size() > 200);
    std::vector<double> sorted = shifts;
    std::sort(sorted.begin(), sorted.end());
    const double bed_shift = sorted[sorted.size() * 3 / 4];  // the bed is most of the rows
    int displaced_left = 0;
    int displaced_right = 0;
    for (double shift : shifts) {
      displaced_left += shift < bed_shift - 5.0;
      displaced_right += shift > bed_shift + 5.0;
    }
    CHECK(displaced_right <= 5);
    if (displaced_left > 100) ++frames_with_object;
  }
  // The staircase is under the laser for the middle of the scan (frames ~12..56 of 65).
  CHECK(frames_with_object >= 9);
}
