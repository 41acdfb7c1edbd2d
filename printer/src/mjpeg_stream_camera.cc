// The MJPEG stream camera of mjpeg_stream.h: one GET of the stream per capture() or start_stream(), read by a
// thread of its own through cpp-httplib, split by MultipartReader, decoded when the stream stops.
#include <spdlog/spdlog.h>

#include <algorithm>
#include <atomic>
#include <cctype>
#include <charconv>
#include <condition_variable>
#include <mutex>
#include <thread>

#include "camera_support.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_file.h"
#include "layerscan/printer/mjpeg_stream.h"

namespace layerscan::printer {

using Clock = std::chrono::steady_clock;

namespace {

std::string lower(std::string_view text) {
  std::string out(text);
  for (char& c : out) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return out;
}

std::string_view trim(std::string_view text) {
  while (!text.empty() && (text.front() == ' ' || text.front() == '\t')) text.remove_prefix(1);
  while (!text.empty() && (text.back() == ' ' || text.back() == '\t' || text.back() == '\r')) text.remove_suffix(1);
  return text;
}

std::optional<std::size_t> parse_size(std::string_view text) {
  std::size_t value = 0;
  const auto [end, error] = std::from_chars(text.data(), text.data() + text.size(), value);
  if (error != std::errc() || end != text.data() + text.size() || text.empty()) return std::nullopt;
  return value;
}

}  // namespace

bool is_mjpeg_stream_url(const std::string& url) {
  const auto host_start = url.find("://");
  if (host_start == std::string::npos) return false;
  const auto path_start = url.find('/', host_start + 3);
  if (path_start == std::string::npos) return false;
  const auto query_start = url.find('?', path_start);
  const std::string_view path = std::string_view(url).substr(path_start, query_start - path_start);
  if (path.size() >= 7 && path.substr(path.size() - 7) == "/stream") return true;  // ustreamer
  if (query_start == std::string::npos) return false;
  std::string_view query = std::string_view(url).substr(query_start + 1);
  while (!query.empty()) {  // mjpg-streamer: ?action=stream, perhaps among other parameters
    const auto end = query.find('&');
    if (query.substr(0, end) == "action=stream") return true;
    query = end == std::string_view::npos ? std::string_view() : query.substr(end + 1);
  }
  return false;
}

std::optional<std::string> multipart_boundary(std::string_view content_type) {
  const auto separator = content_type.find(';');
  if (lower(trim(content_type.substr(0, separator))) != "multipart/x-mixed-replace") return std::nullopt;
  std::string_view parameters = separator == std::string_view::npos ? "" : content_type.substr(separator + 1);
  while (!parameters.empty()) {
    const auto end = parameters.find(';');
    const std::string_view parameter = trim(parameters.substr(0, end));
    parameters = end == std::string_view::npos ? std::string_view() : parameters.substr(end + 1);
    const auto equals = parameter.find('=');
    if (equals == std::string_view::npos || lower(trim(parameter.substr(0, equals))) != "boundary") continue;
    std::string_view value = trim(parameter.substr(equals + 1));
    if (value.size() >= 2 && value.front() == '"' && value.back() == '"') value = value.substr(1, value.size() - 2);
    // Some servers declare "--name" and write "--name" lines: the delimiter "--name" is found in either.
    if (value.substr(0, 2) == "--") value.remove_prefix(2);
    if (value.empty()) return std::nullopt;
    return std::string(value);
  }
  return std::nullopt;
}

std::optional<std::chrono::microseconds> parse_server_time(std::string_view text) {
  text = trim(text);
  const auto point = text.find('.');
  const std::string_view whole = text.substr(0, point);
  const std::string_view fraction = point == std::string_view::npos ? "" : text.substr(point + 1);
  if (whole.empty() || whole.size() > 12 || fraction.size() > 6) return std::nullopt;
  const auto digits = [](std::string_view part) {
    return std::all_of(part.begin(), part.end(), [](char c) { return c >= '0' && c <= '9'; });
  };
  if (!digits(whole) || !digits(fraction)) return std::nullopt;
  long long microseconds = 0;
  for (const char c : whole) microseconds = microseconds * 10 + (c - '0');
  microseconds *= 1000000;
  long long scale = 100000;
  for (const char c : fraction) {
    microseconds += (c - '0') * scale;
    scale /= 10;
  }
  return std::chrono::microseconds(microseconds);
}

MultipartReader::MultipartReader(std::string boundary, std::string origin, std::size_t max_part_bytes)
    : delimiter_("--" + std::move(boundary)), origin_(std::move(origin)), max_part_bytes_(max_part_bytes) {}

void MultipartReader::fail(const std::string& why) const { throw CameraError(origin_ + ": " + why); }

void MultipartReader::feed(std::string_view bytes, Clock::time_point arrived_at, std::vector<MjpegPart>& parts) {
  buffer_.append(bytes);
  while (step(arrived_at, parts)) {
  }
}

bool MultipartReader::step(Clock::time_point arrived_at, std::vector<MjpegPart>& parts) {
  switch (state_) {
    case State::kPreamble:
      return read_preamble();
    case State::kHeaders:
      return read_headers(arrived_at);
    case State::kBody:
      return read_body();
    case State::kAfterBody:
      return read_after_body(parts);
  }
  return false;
}

// Up to a delimiter line ("--boundary" CRLF), skipping anything before it: the preamble, or junk after a damaged
// part. A close delimiter ("--boundary--") ends the stream: what follows is ignored.
bool MultipartReader::read_preamble() {
  const auto found = buffer_.find(delimiter_);
  if (found == std::string::npos) {
    if (buffer_.size() > kMaxHeaderBytes + max_part_bytes_) fail("no boundary \"" + delimiter_ + "\" in the data");
    // Keep what could be the start of a delimiter.
    if (buffer_.size() > delimiter_.size()) buffer_.erase(0, buffer_.size() - delimiter_.size());
    return false;
  }
  const std::size_t after = found + delimiter_.size();
  if (buffer_.size() < after + 2) return false;
  if (buffer_.compare(after, 2, "--") == 0) {
    buffer_.clear();
    return false;
  }
  const std::size_t line_end = buffer_.compare(after, 2, "\r\n") == 0 ? after + 2
                               : buffer_[after] == '\n'               ? after + 1
                                                                      : std::string::npos;
  buffer_.erase(0, line_end == std::string::npos ? after : line_end);
  if (line_end != std::string::npos) state_ = State::kHeaders;
  return true;
}

// A part's header block, up to its empty line. The servers' time stamps: see the top of mjpeg_stream.h.
bool MultipartReader::read_headers(Clock::time_point arrived_at) {
  std::size_t end = 0;
  std::size_t body = 0;
  if (buffer_.compare(0, 2, "\r\n") == 0) {
    body = 2;  // no headers at all
  } else if (const auto crlf = buffer_.find("\r\n\r\n"); crlf != std::string::npos) {
    end = crlf;
    body = crlf + 4;
  } else if (const auto lf = buffer_.find("\n\n"); lf != std::string::npos) {
    end = lf;
    body = lf + 2;
  } else {
    if (buffer_.size() > kMaxHeaderBytes) fail("a part's header block is over 16 KiB");
    return false;
  }
  part_ = MjpegPart{};
  part_.arrived_at = arrived_at;
  content_length_.reset();
  std::optional<std::chrono::microseconds> sent_at;
  std::optional<std::chrono::microseconds> grabbed_at;
  std::string_view block = std::string_view(buffer_).substr(0, end);
  while (!block.empty()) {
    const auto line_end = block.find('\n');
    const std::string_view line = block.substr(0, line_end);
    block = line_end == std::string_view::npos ? std::string_view() : block.substr(line_end + 1);
    const auto colon = line.find(':');
    if (colon == std::string_view::npos) continue;
    const std::string name = lower(trim(line.substr(0, colon)));
    const std::string_view value = trim(line.substr(colon + 1));
    if (name == "content-type") part_.content_type = std::string(value);
    if (name == "x-timestamp") sent_at = parse_server_time(value);
    // ustreamer with ?extra_headers=1 (_http_callback_stream_write): the capture's own time, not the send time.
    if (name == "x-ustreamer-grab-begin-time") grabbed_at = parse_server_time(value);
    if (name == "x-ustreamer-online") part_.offline = lower(value) == "false";
    if (name == "content-length") {
      content_length_ = parse_size(value);
      if (!content_length_) fail("a part's Content-Length \"" + std::string(value) + "\" is not a size");
      if (*content_length_ > max_part_bytes_) {
        fail("a part of " + std::to_string(*content_length_) + " bytes, over the cap of " +
             std::to_string(max_part_bytes_ >> 20) + " MiB");
      }
    }
  }
  part_.server_time = grabbed_at ? grabbed_at : sent_at;
  buffer_.erase(0, body);
  state_ = State::kBody;
  return true;
}

// The body: Content-Length bytes where given, else up to the CRLF before the next delimiter.
bool MultipartReader::read_body() {
  if (content_length_) {
    if (buffer_.size() < *content_length_) return false;
    part_.body = buffer_.substr(0, *content_length_);
    buffer_.erase(0, *content_length_);
    state_ = State::kAfterBody;
    return true;
  }
  const auto found = buffer_.find("\r\n" + delimiter_);
  if (found == std::string::npos) {
    if (buffer_.size() > max_part_bytes_) {
      fail("a part without Content-Length runs over the cap of " + std::to_string(max_part_bytes_ >> 20) + " MiB");
    }
    return false;
  }
  part_.body = buffer_.substr(0, found);
  buffer_.erase(0, found);
  state_ = State::kAfterBody;
  return true;
}

// After a body: CRLF and the next delimiter, which complete the part. Anything else means the part's length was
// wrong or the data damaged: the part is dropped and the reader looks for the next delimiter.
bool MultipartReader::read_after_body(std::vector<MjpegPart>& parts) {
  const std::size_t line_break = buffer_.compare(0, 2, "\r\n") == 0 ? 2 : (buffer_.compare(0, 1, "\n") == 0 ? 1 : 0);
  if (buffer_.size() < 2 + delimiter_.size()) return false;
  if (buffer_.compare(line_break, delimiter_.size(), delimiter_) == 0) {
    parts.push_back(std::move(part_));
    buffer_.erase(0, line_break);
  } else {
    ++damaged_parts_;
  }
  part_ = MjpegPart{};
  state_ = State::kPreamble;
  return true;
}

std::vector<Clock::time_point> stream_exposure_starts(const std::vector<StreamFrameTime>& frames,
                                                      Clock::duration latency, Clock::duration exposure) {
  std::optional<Clock::duration> offset;  // host steady time minus server time, least over the frames
  for (const StreamFrameTime& frame : frames) {
    if (!frame.server_time) continue;
    const Clock::duration candidate = frame.arrived_at.time_since_epoch() - *frame.server_time;
    if (!offset || candidate < *offset) offset = candidate;
  }
  std::vector<Clock::time_point> starts;
  starts.reserve(frames.size());
  for (const StreamFrameTime& frame : frames) {
    const Clock::time_point arrival_of_least_delayed =
        frame.server_time ? Clock::time_point(*frame.server_time + *offset) : frame.arrived_at;
    starts.push_back(arrival_of_least_delayed - latency - exposure);
  }
  return starts;
}

double median_frame_rate_hz(const std::vector<Clock::time_point>& exposures) {
  std::vector<double> intervals_s;
  for (std::size_t i = 1; i < exposures.size(); ++i) {
    intervals_s.push_back(std::chrono::duration<double>(exposures[i] - exposures[i - 1]).count());
  }
  if (intervals_s.empty()) return 0.0;
  const auto middle = intervals_s.begin() + static_cast<std::ptrdiff_t>(intervals_s.size() / 2);
  std::nth_element(intervals_s.begin(), middle, intervals_s.end());
  return *middle > 0.0 ? 1.0 / *middle : 0.0;
}

namespace {

// One GET of the stream, read on a thread of its own: the parts as they arrive, until stopped, `part_limit` parts,
// or a failure (kept as a message naming the URL).
class StreamConnection {
 public:
  struct Outcome {
    std::vector<MjpegPart> parts;
    std::string error;  // empty when it was stopped or reached its limit
    std::size_t damaged_parts = 0;
  };

  StreamConnection(const std::string& url, const CameraOptions& options, std::size_t part_limit)
      : url_(url),
        parsed_(parse_url(url)),
        timeout_(options.timeout),
        part_limit_(part_limit),
        client_(parsed_.scheme_host_port) {
    set_timeouts(client_, timeout_);
    thread_ = std::thread([this] { run(); });
  }

  ~StreamConnection() { stop(); }
  StreamConnection(const StreamConnection&) = delete;
  StreamConnection& operator=(const StreamConnection&) = delete;

  // Waits until the server answered with a stream; throws CameraError naming the URL if it did not.
  void wait_for_response() {
    std::unique_lock lock(mutex_);
    changed_.wait(lock, [this] { return answered_ || done_; });
    if (!answered_) throw CameraError(error_);
  }

  // Waits until the connection ended by itself (its part limit, a failure).
  void wait_until_done() {
    std::unique_lock lock(mutex_);
    changed_.wait(lock, [this] { return done_; });
  }

  Outcome stop() {
    stopping_ = true;
    // httplib's stop() shuts the socket of a request in flight (a stalled read returns at once); before the
    // request has its socket it does nothing, hence the repeats.
    for (;;) {
      {
        std::unique_lock lock(mutex_);
        if (changed_.wait_for(lock, std::chrono::milliseconds(20), [this] { return done_; })) break;
      }
      client_.stop();
    }
    if (thread_.joinable()) thread_.join();
    return Outcome{std::move(parts_), error_, damaged_parts_};
  }

 private:
  void run() {
    std::optional<MultipartReader> reader;
    std::string problem;
    Clock::time_point last_bytes_at = Clock::now();
    const auto on_response = [&](const httplib::Response& response) {
      if (response.status != 200) {
        problem = "HTTP " + std::to_string(response.status) + " instead of an MJPEG stream";
        return false;
      }
      const std::string content_type = response.get_header_value("Content-Type");
      const auto boundary = multipart_boundary(content_type);
      if (!boundary) {
        problem = "the response (" + content_type + ") is not an MJPEG stream (multipart/x-mixed-replace)";
        return false;
      }
      reader.emplace(*boundary, url_);
      notify([this] { answered_ = true; });
      return !stopping_;
    };
    const auto on_bytes = [&](const char* data, std::size_t length) {
      last_bytes_at = Clock::now();
      std::vector<MjpegPart> parts;
      try {
        reader->feed(std::string_view(data, length), last_bytes_at, parts);
      } catch (const CameraError& error) {
        problem = error.what();
      }
      bool full = false;
      notify([&] {  // the parts before a failure are kept
        for (MjpegPart& part : parts) parts_.push_back(std::move(part));
        damaged_parts_ = reader->damaged_parts();
        full = parts_.size() >= part_limit_;
      });
      if (!problem.empty()) return false;
      return !full && !stopping_;
    };
    const httplib::Result result = client_.Get(parsed_.path, on_response, on_bytes);
    finish(result, problem, last_bytes_at);
  }

  void finish(const httplib::Result& result, std::string problem, Clock::time_point last_bytes_at) {
    std::lock_guard lock(mutex_);
    const bool ended_as_asked = stopping_ || parts_.size() >= part_limit_;
    if (problem.empty() && !ended_as_asked) {
      if (result) {
        problem = "the server ended the stream";
      } else if (Clock::now() - last_bytes_at >= timeout_) {
        problem = "the stream stalled (nothing for " + std::to_string(timeout_.count()) + " ms)";
      } else {
        problem = "the stream broke (" + httplib::to_string(result.error()) + ")";
      }
    }
    if (!problem.empty()) error_ = problem.rfind(url_, 0) == 0 ? problem : url_ + ": " + problem;
    if (!answered_ && error_.empty()) error_ = url_ + ": no stream";
    done_ = true;
    changed_.notify_all();
  }

  template <typename Change>
  void notify(Change change) {
    std::lock_guard lock(mutex_);
    change();
    changed_.notify_all();
  }

  std::string url_;
  ParsedUrl parsed_;
  std::chrono::milliseconds timeout_;
  std::size_t part_limit_;
  httplib::Client client_;
  std::atomic<bool> stopping_{false};
  std::mutex mutex_;
  std::condition_variable changed_;
  bool answered_ = false;
  bool done_ = false;
  std::vector<MjpegPart> parts_;
  std::string error_;
  std::size_t damaged_parts_ = 0;
  std::thread thread_;  // last: started once the members above exist
};

class MjpegStreamCamera final : public Camera {
 public:
  MjpegStreamCamera(std::string url, const CameraOptions& options) : url_(std::move(url)), options_(options) {
    parse_url(url_);  // a URL without host fails now, not at the first frame
  }

  // The second part of a fresh connection: ustreamer sends the frame it holds at once, which may be older than the
  // call; the next is one it grabbed after the request. The stream rather than the sibling ?action=snapshot URL,
  // so that one URL is all a profile names.
  Snapshot capture() override {
    const auto requested_at = Clock::now();
    StreamConnection connection(url_, options_, 2);
    connection.wait_until_done();
    StreamConnection::Outcome outcome = connection.stop();
    if (outcome.parts.size() < 2) {
      throw CameraError(outcome.error.empty() ? url_ + ": the stream ended before a fresh frame"
                                              : outcome.error + " (before a fresh frame)");
    }
    const auto times = frame_times(outcome.parts);
    Snapshot snapshot;
    snapshot.image = decode_snapshot(outcome.parts[1].body, options_, url_);
    if (snapshot.image.empty()) throw CameraError(url_ + ": the stream's part is not an image");
    check_frame_size(snapshot.image, options_, url_);
    snapshot.captured_at = requested_at;
    snapshot.exposed_at = stream_exposure_starts(times, options_.stream_latency, exposure())[1];
    snapshot.sequence = ++sequence_;
    snapshot.origin = url_;
    return snapshot;
  }

  std::string describe() const override { return url_; }
  bool streams() const override { return true; }
  double frame_rate_hz() const override {
    return options_.frame_rate_hz > 0.0 ? options_.frame_rate_hz : measured_rate_hz_;
  }
  double exposure_s() const override { return options_.exposure_ms / 1000.0; }

  void start_stream() override {
    if (connection_) throw CameraError(url_ + ": start_stream() while streaming");
    started_at_ = Clock::now();
    auto connection = std::make_unique<StreamConnection>(url_, options_, kMaxStreamParts);
    connection->wait_for_response();
    connection_ = std::move(connection);
  }

  std::vector<Snapshot> stop_stream() override {
    if (!connection_) throw CameraError(url_ + ": stop_stream() without start_stream()");
    StreamConnection::Outcome outcome = connection_->stop();
    connection_.reset();
    std::string problem = outcome.error;
    if (problem.empty() && outcome.parts.size() >= kMaxStreamParts) {
      problem = url_ + ": the stream reached its cap of " + std::to_string(kMaxStreamParts) + " frames";
    }
    std::vector<Snapshot> frames = decode_stream(outcome, problem);
    if (!problem.empty()) {
      const std::string message = problem + " after " + std::to_string(frames.size()) + " frames";
      throw StreamInterrupted(message, std::move(frames));
    }
    return frames;
  }

 private:
  // A bound on one stream's memory (the parts stay JPEG until stop_stream()): 5 minutes at 30 fps, far longer than
  // a pass; reaching it is an error, not a silent end.
  static constexpr std::size_t kMaxStreamParts = 9000;

  Clock::duration exposure() const {
    return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double, std::milli>(options_.exposure_ms));
  }

  static std::vector<StreamFrameTime> frame_times(const std::vector<MjpegPart>& parts) {
    std::vector<StreamFrameTime> times;
    for (const MjpegPart& part : parts) times.push_back({part.arrived_at, part.server_time});
    return times;
  }

  // The parts as frames, oldest first: parts that are no image, damaged or "offline" are dropped (counted in the
  // log); a frame of the wrong size ends the stream (`problem`); frames exposed before start_stream() are dropped.
  std::vector<Snapshot> decode_stream(const StreamConnection::Outcome& outcome, std::string& problem) {
    std::vector<Snapshot> decoded;
    std::vector<StreamFrameTime> times;
    std::size_t dropped = outcome.damaged_parts;
    for (const MjpegPart& part : outcome.parts) {
      const auto header = read_image_header(part.body);
      if (part.offline || !header) {
        ++dropped;
        continue;
      }
      Snapshot frame;
      try {
        frame.image = decode_snapshot(part.body, options_, url_);
      } catch (const CameraError& error) {
        const bool wrong_size =
            options_.check_size && (header->width_px != static_cast<std::uint32_t>(options_.width_px) ||
                                    header->height_px != static_cast<std::uint32_t>(options_.height_px));
        if (wrong_size) {
          if (problem.empty()) problem = error.what();
          break;
        }
        ++dropped;  // damaged data
        continue;
      }
      frame.captured_at = part.arrived_at;
      frame.origin = url_;
      decoded.push_back(std::move(frame));
      times.push_back({part.arrived_at, part.server_time});
    }
    if (dropped > 0) spdlog::warn("{}: {} stream parts dropped (no image, damaged or offline)", url_, dropped);
    const auto exposures = stream_exposure_starts(times, options_.stream_latency, exposure());
    std::vector<Snapshot> frames;
    std::vector<Clock::time_point> kept;
    for (std::size_t i = 0; i < decoded.size(); ++i) {
      if (exposures[i] < started_at_) continue;  // the frame the server held when the stream began
      decoded[i].exposed_at = exposures[i];
      decoded[i].sequence = ++sequence_;
      kept.push_back(exposures[i]);
      frames.push_back(std::move(decoded[i]));
    }
    if (kept.size() >= 2) measured_rate_hz_ = median_frame_rate_hz(kept);
    return frames;
  }

  std::string url_;
  CameraOptions options_;
  std::unique_ptr<StreamConnection> connection_;
  Clock::time_point started_at_;
  double measured_rate_hz_ = 0.0;
  std::uint64_t sequence_ = 0;
};

}  // namespace

std::unique_ptr<Camera> open_mjpeg_stream_camera(const std::string& url, const CameraOptions& options) {
  return std::make_unique<MjpegStreamCamera>(url, options);
}

}  // namespace layerscan::printer
