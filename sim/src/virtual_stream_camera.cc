#include "layerscan/sim/virtual_stream_camera.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>

#include "layerscan/common/error.h"

namespace layerscan::sim {
namespace {

using Clock = std::chrono::steady_clock;

// One generator per frame number: a frame's jitter and drop do not depend on which stream asked for it.
std::mt19937_64 frame_random(std::uint64_t seed, long long frame) {
  std::seed_seq sequence{static_cast<std::uint32_t>(seed), static_cast<std::uint32_t>(seed >> 32),
                         static_cast<std::uint32_t>(frame), static_cast<std::uint32_t>(frame >> 32), 0x5354524du};
  return std::mt19937_64(sequence);
}

double distance_mm(const AxesPosition& a, const AxesPosition& b) {
  return std::sqrt((a.x_mm - b.x_mm) * (a.x_mm - b.x_mm) + (a.y_mm - b.y_mm) * (a.y_mm - b.y_mm) +
                   (a.z_mm - b.z_mm) * (a.z_mm - b.z_mm));
}

}  // namespace

std::string VirtualStreamOptions::check() const {
  if (!(frame_rate_hz > 0.0 && frame_rate_hz <= 1000.0)) return "frame_rate_hz must be in (0, 1000]";
  if (!(exposure_ms > 0.0 && exposure_ms <= 1000.0 / frame_rate_hz)) {
    return "exposure_ms must be positive and at most the frame period (1000 / frame_rate_hz ms)";
  }
  if (!(timestamp_jitter_ms >= 0.0 && timestamp_jitter_ms <= 1000.0)) return "timestamp_jitter_ms must be in [0, 1000]";
  if (!(drop_rate >= 0.0 && drop_rate < 1.0)) return "drop_rate must be in [0, 1)";
  if (blur_samples < 1 || blur_samples > 32) return "blur_samples must be in [1, 32]";
  if (!(speedup >= 0.0 && std::isfinite(speedup))) return "stream_speedup must not be negative (0: unchanged)";
  return {};
}

VirtualStreamOptions VirtualStreamOptions::from_config(const ConfigNode& root) {
  VirtualStreamOptions options;
  const ConfigNode section = root["virtual_printer"]["scanner"];
  options.frame_rate_hz = section.number_in_or("frame_rate_hz", 0.001, 1000.0, options.frame_rate_hz);
  options.exposure_ms = section.number_in_or("exposure_ms", 0.001, 1000.0, options.exposure_ms);
  options.timestamp_jitter_ms = section.number_in_or("timestamp_jitter_ms", 0.0, 1000.0, options.timestamp_jitter_ms);
  options.drop_rate = section.number_in_or("drop_rate", 0.0, 0.99, options.drop_rate);
  options.blur_samples = static_cast<int>(section.integer_in_or("blur_samples", 1, 32, options.blur_samples));
  options.speedup = section.number_in_or("stream_speedup", 0.0, 100000.0, options.speedup);
  options.seed = static_cast<std::uint64_t>(
      section.integer_in_or("seed", 0, std::numeric_limits<long long>::max(), static_cast<long long>(options.seed)));
  if (const std::string problem = options.check(); !problem.empty()) {
    throw ConfigError(root.file() + ": virtual_printer.scanner: " + problem);
  }
  return options;
}

VirtualStreamCamera::VirtualStreamCamera(VirtualScanner& scanner, const DepositionModel& deposition,
                                         VirtualPrinterRunner& runner, VirtualStreamOptions options, CaptureLog* log)
    : scanner_(scanner), deposition_(deposition), runner_(runner), options_(options), log_(log) {
  if (const std::string problem = options_.check(); !problem.empty()) {
    throw ConfigError("virtual stream camera: " + problem);
  }
  std::mt19937_64 random(options_.seed);
  phase_s_ = std::uniform_real_distribution<double>(0.0, 1.0)(random) / options_.frame_rate_hz;
}

printer::Snapshot VirtualStreamCamera::capture() {
  printer::Snapshot snapshot;
  snapshot.captured_at = Clock::now();
  snapshot.image = render_frame(scanner_, deposition_, runner_, log_);
  if (snapshot.image.empty()) throw CameraError("virtual camera: the renderer produced no frame");
  std::lock_guard lock(mutex_);
  snapshot.sequence = ++sequence_;
  snapshot.origin = "virtual";
  return snapshot;
}

void VirtualStreamCamera::start_stream() {
  std::lock_guard lock(mutex_);
  if (options_.speedup > 0.0) {
    print_speedup_ = runner_.speedup();
    runner_.set_speedup(options_.speedup);
  }
  stream_started_s_ = runner_.sim_time_of(Clock::now());
}

std::vector<StreamedFrame> VirtualStreamCamera::last_stream() const {
  std::lock_guard lock(mutex_);
  return last_stream_;
}

// The true nozzle position at t_s: on the move running then, else where the last move before it ended (the head
// stands still between moves), plus the lost steps. `command`: the executed command of that move.
AxesPosition VirtualStreamCamera::head_at(const std::vector<PlannedMove>& moves, double t_s,
                                          std::uint64_t* command) const {
  const auto after = std::upper_bound(moves.begin(), moves.end(), t_s,
                                      [](double t, const PlannedMove& move) { return t < move.start_s; });
  AxesPosition head;
  if (after != moves.begin()) {
    head = position_at(*std::prev(after), t_s);
    if (command != nullptr) *command = std::prev(after)->command_index;
  } else if (!moves.empty()) {
    head = moves.front().from;
  } else {
    return deposition_.head_position();  // nothing planned in the history: where the model last put the head
  }
  const std::array<double, 2> offset = deposition_.head_offset_mm();
  head.x_mm += offset[0];
  head.y_mm += offset[1];
  return head;
}

// One frame exposed from start_s: a single render when the head stands still, else the mean of blur_samples renders
// at evenly spread instants of the exposure.
cv::Mat VirtualStreamCamera::render_exposure(const std::vector<PlannedMove>& moves, double start_s,
                                             StreamedFrame& frame, std::uint64_t& command) {
  const double exposure_s = options_.exposure_ms / 1000.0;
  const AxesPosition first = head_at(moves, start_s, nullptr);
  const AxesPosition last = head_at(moves, start_s + exposure_s, nullptr);
  frame.head = head_at(moves, start_s + exposure_s / 2.0, &command);
  frame.moving = distance_mm(first, last) > 1e-6;
  if (!frame.moving || options_.blur_samples == 1) return scanner_.render_at(frame.head);
  cv::Mat sum;
  for (int i = 0; i < options_.blur_samples; ++i) {
    const double t = start_s + exposure_s * (i + 0.5) / options_.blur_samples;
    const cv::Mat sample = scanner_.render_at(head_at(moves, t, nullptr));
    if (sum.empty()) sum = cv::Mat::zeros(sample.size(), CV_32FC(sample.channels()));
    cv::Mat sample_float;
    sample.convertTo(sample_float, sum.type());
    sum += sample_float;
  }
  cv::Mat mean;
  sum.convertTo(mean, CV_8U, 1.0 / options_.blur_samples);
  return mean;
}

std::vector<printer::Snapshot> VirtualStreamCamera::stop_stream() {
  const double to_s = runner_.sim_time_of(Clock::now());
  std::optional<double> started_s;
  {
    std::lock_guard lock(mutex_);
    started_s = std::exchange(stream_started_s_, std::nullopt);
  }
  if (!started_s) throw CameraError("virtual stream camera: stop_stream() without start_stream()");
  const double from_s = *started_s;
  // Every move up to the end of the last exposure, the ones before the stream included (the head may stand still
  // at the end of one), oldest first.
  const std::vector<PlannedMove> moves =
      runner_.moves_between(-std::numeric_limits<double>::infinity(), to_s + options_.exposure_ms / 1000.0);
  const double period_s = 1.0 / options_.frame_rate_hz;
  const auto first_frame = static_cast<long long>(std::ceil((from_s - phase_s_) / period_s));
  const auto last_frame = static_cast<long long>(std::floor((to_s - phase_s_) / period_s));

  // The frames' host times map at the streaming speed-up; the print goes on at its own while they are rendered.
  std::vector<std::pair<Clock::time_point, Clock::time_point>> host_times;  // exposed, captured (jitter included)
  for (long long k = first_frame; k <= last_frame; ++k) {
    std::mt19937_64 random = frame_random(options_.seed, k);
    std::uniform_real_distribution<double> uniform(0.0, 1.0);
    const double jitter_s = (2.0 * uniform(random) - 1.0) * options_.timestamp_jitter_ms / 1000.0;
    const double start_s = phase_s_ + static_cast<double>(k) * period_s + jitter_s;
    host_times.emplace_back(runner_.host_time_of(start_s),
                            runner_.host_time_of(start_s + options_.exposure_ms / 1000.0));
  }
  if (options_.speedup > 0.0) runner_.set_speedup(print_speedup_);

  std::vector<printer::Snapshot> snapshots;
  std::vector<StreamedFrame> frames;
  for (long long k = first_frame; k <= last_frame; ++k) {
    std::mt19937_64 random = frame_random(options_.seed, k);
    std::uniform_real_distribution<double> uniform(0.0, 1.0);
    uniform(random);  // the jitter, drawn above: the frame's draws stay in their order
    StreamedFrame frame;
    frame.exposure_start_s = phase_s_ + static_cast<double>(k) * period_s;
    frame.dropped = uniform(random) < options_.drop_rate;
    {
      std::lock_guard lock(mutex_);
      frame.sequence = ++sequence_;
    }
    if (frame.dropped) {
      frame.head = head_at(moves, frame.exposure_start_s + options_.exposure_ms / 2000.0, nullptr);
      frames.push_back(frame);
      continue;
    }
    std::uint64_t command = runner_.executed_count();
    printer::Snapshot snapshot;
    snapshot.image = render_exposure(moves, frame.exposure_start_s, frame, command);
    if (snapshot.image.empty()) throw CameraError("virtual stream camera: the renderer produced no frame");
    snapshot.exposed_at = host_times[static_cast<std::size_t>(k - first_frame)].first;
    snapshot.captured_at = host_times[static_cast<std::size_t>(k - first_frame)].second;
    snapshot.sequence = frame.sequence;
    snapshot.origin = "virtual stream";
    if (log_ != nullptr) log_->record(frame.head, frame.moving, static_cast<std::size_t>(command));
    snapshots.push_back(std::move(snapshot));
    frames.push_back(frame);
  }
  std::lock_guard lock(mutex_);
  last_stream_ = std::move(frames);
  return snapshots;
}

}  // namespace layerscan::sim
