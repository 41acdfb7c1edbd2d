// The service's job manager: one printer, one job at a time on its own thread, its state for the API and the
// events it publishes.
#include "layerscan/daemon/service.h"

#include <fcntl.h>
#include <malloc.h>
#include <spdlog/spdlog.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <ctime>
#include <random>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/text.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/job_report.h"
#include "service_impl.h"

namespace layerscan::daemon {
namespace {

namespace fs = std::filesystem;

std::string random_hex(std::size_t bytes) {
  std::random_device device;  // /dev/urandom
  static constexpr char kDigits[] = "0123456789abcdef";
  std::string text;
  for (std::size_t i = 0; i < bytes; ++i) {
    const unsigned value = device() & 0xffu;
    text += kDigits[value >> 4];
    text += kDigits[value & 0xfu];
  }
  return text;
}

std::int64_t unix_seconds(const fs::file_time_type& time) {
  const auto system = std::chrono::file_clock::to_sys(time);
  return std::chrono::duration_cast<std::chrono::seconds>(system.time_since_epoch()).count();
}

double seconds_since(std::chrono::steady_clock::time_point start) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
}

bool has_extension(const std::string& name, std::initializer_list<const char*> extensions) {
  std::string lower = fs::path(name).extension().string();
  std::transform(lower.begin(), lower.end(), lower.begin(), [](unsigned char c) { return std::tolower(c); });
  return std::any_of(extensions.begin(), extensions.end(), [&](const char* extension) { return lower == extension; });
}

// One scan block as the bridge hands it to the host (API.md, GET .../scans/{layer}).
nlohmann::json host_block_to_json(const HostScanBlock& block) {
  nlohmann::json steps = nlohmann::json::array();
  for (const HostScanBlock::Step& step : block.steps) {
    steps.push_back({{"commands", step.commands},
                     {"snapshot",
                      {{"step", step.step},
                       {"x", step.position_mm.x()},
                       {"y", step.position_mm.y()},
                       {"z", step.position_mm.z()}}}});
  }
  return {{"layer", block.layer.json_index()},
          {"before_line", block.before_line},
          {"z_mm", block.z_mm},
          {"tolerance_mm", PrintJobSettings{}.position_tolerance_mm},
          // The file's G92 offsets where the block runs: a snapshot (logical, as M114 reports it) lies at this
          // much further along each bed axis.
          {"coordinate_offset_mm",
           {block.coordinate_offset_mm.x(), block.coordinate_offset_mm.y(), block.coordinate_offset_mm.z()}},
          {"steps", steps},
          {"finish", block.finish}};
}

}  // namespace

std::string file_name_problem(std::string_view name) {
  if (name.empty()) return "the file name is empty";
  if (name.size() > 200) return "the file name is longer than 200 bytes";
  if (name == "." || name == ".." || name.find("..") != std::string_view::npos) return "the file name contains ..";
  for (const char c : name) {
    if (c == '/' || c == '\\') return "the file name contains a slash (folders are not supported)";
    if (c == '\0') return "the file name contains a NUL byte";
    if (static_cast<unsigned char>(c) < 0x20 || c == 0x7f) return "the file name contains a control character";
  }
  if (name.front() == '.') return "hidden file names (starting with '.') are not accepted";
  if (name.front() == '-' || name.front() == ' ' || name.back() == ' ') {
    return "the file name starts with '-' or starts or ends with a space";
  }
  return {};
}

std::string ServiceOptions::check() const {
  if (data_folder.empty()) return "the data folder is empty";
  if (bind_address.empty()) return "the bind address is empty";
  if (http_port < 0 || http_port > 65535) return "the HTTP port must be within 0..65535";
  if (!api_key.empty() && api_key.size() < 8) return "the API key must have at least 8 characters";
  for (const char c : api_key) {
    if (!std::isgraph(static_cast<unsigned char>(c))) return "the API key must be printable ASCII without spaces";
  }
  if (max_upload_bytes < 1024) return "the upload limit must be at least 1 KiB";
  if (heartbeat.count() < 100) return "the event-stream heartbeat must be at least 100 ms";
  if (max_connections < events.max_subscribers + 8) {
    return "the connection limit (" + std::to_string(max_connections) + ") must exceed the event subscribers' (" +
           std::to_string(events.max_subscribers) + ") by at least 8, or streams could hold every connection";
  }
  try {
    gcode::ScanSchedule schedule;
    apply_scan_schedule(default_scan, schedule, "--scan");
  } catch (const ConfigError& error) {
    return error.what();
  }
  return events.check();
}

Service::Impl::Impl(ServiceOptions service_options, ConfigNode printer_profile, PrinterAccess access)
    : options(std::move(service_options)),
      profile(std::move(printer_profile)),
      printer(std::move(access)),
      bus(options.events),
      calibration_file(options.calibration_file) {}

Service::Impl::~Impl() {
  if (data_lock >= 0) ::close(data_lock);  // releases the flock, also when the constructor failed later
}

void Service::Impl::lock_data_folder() {
  const fs::path lock_path = options.data_folder / ".lock";
  data_lock = ::open(lock_path.c_str(), O_RDWR | O_CREAT | O_NOFOLLOW | O_CLOEXEC, 0600);
  if (data_lock < 0) throw FileError(lock_path.string() + ": cannot open the lock file: " + std::strerror(errno));
  if (::flock(data_lock, LOCK_EX | LOCK_NB) != 0) {
    char holder[32] = {};
    const ssize_t count = ::pread(data_lock, holder, sizeof holder - 1, 0);
    ::close(data_lock);
    data_lock = -1;
    throw FileError(options.data_folder.string() + ": in use by another layerscan serve" +
                    (count > 0 ? " (pid " + std::string(trim(std::string_view(holder, count))) + ")" : std::string()) +
                    "; give each printer its own --data folder");
  }
  const std::string pid = std::to_string(::getpid()) + "\n";
  if (::ftruncate(data_lock, 0) != 0 || ::pwrite(data_lock, pid.data(), pid.size(), 0) < 0) {
    spdlog::warn("{}: cannot record our pid: {}", lock_path.string(), std::strerror(errno));
  }
}

// A job whose service died (SIGKILL, power loss) left report.json saying "running": it is not, and never will be.
void Service::Impl::mark_interrupted_jobs() {
  std::error_code error;
  for (const auto& entry : fs::directory_iterator(jobs, error)) {
    const fs::path report = entry.path() / "report.json";
    if (!entry.is_directory() || !fs::is_regular_file(report)) continue;
    try {
      nlohmann::json json = nlohmann::json::parse(read_file(report));
      const std::string state = json.value("state", "");
      if (state != "running" && state != "paused") continue;
      json["state"] = "interrupted";
      json["message"] = "the service stopped while this job was " + state + " (found at the next start)";
      write_file_atomically(report, json.dump(2) + "\n");
      spdlog::warn("job {} was left {}: now marked interrupted", entry.path().filename().string(), state);
    } catch (const std::exception& failure) {
      spdlog::warn("{}: cannot check it: {}", report.string(), failure.what());
    }
  }
}

void Service::Impl::load_api_key() {
  if (!options.api_key.empty()) {
    api_key = options.api_key;
    return;
  }
  key_file = options.data_folder / "api_key";
  const int created = ::open(key_file.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0600);
  if (created >= 0) {
    api_key = random_hex(16);
    const std::string line = api_key + "\n";
    const bool written = ::write(created, line.data(), line.size()) == static_cast<ssize_t>(line.size());
    ::close(created);
    if (!written) throw FileError(key_file.string() + ": cannot write the API key");
    spdlog::info("generated a new API key in {}", key_file.string());
    return;
  }
  if (errno != EEXIST) throw FileError(key_file.string() + ": cannot create: " + std::strerror(errno));
  // Never through a link: whoever can place one would choose what we read and what we chmod.
  const int existing = ::open(key_file.c_str(), O_RDONLY | O_NOFOLLOW | O_CLOEXEC);
  if (existing < 0) {
    if (errno == ELOOP) {
      throw FileError(key_file.string() +
                      ": is a symbolic link; refusing to follow it (put the key file itself there)");
    }
    throw FileError(key_file.string() + ": cannot read: " + std::strerror(errno));
  }
  struct stat info {};
  std::string content;
  if (::fstat(existing, &info) == 0 && S_ISREG(info.st_mode)) {
    if ((info.st_mode & 077) != 0) {
      spdlog::warn("{} was readable by others; its permissions are now 0600", key_file.string());
      ::fchmod(existing, 0600);
    }
    char buffer[256];
    ssize_t count = 0;
    while (content.size() < 4096 && (count = ::read(existing, buffer, sizeof buffer)) > 0)
      content.append(buffer, count);
  }
  ::close(existing);
  if (!S_ISREG(info.st_mode)) throw FileError(key_file.string() + ": is not a regular file");
  api_key = trim(content);
  if (api_key.size() < 8) throw FileError(key_file.string() + ": the API key in it is shorter than 8 characters");
}

// The named upload, else <name>.stl next to the G-code, else none: slicer uploads carry no STL, and a job without a
// model judges each layer against the G-code's own toolpaths.
fs::path Service::Impl::resolve_model(const std::string& gcode_name, const std::string& model_name) const {
  if (!model_name.empty()) {
    if (const auto problem = file_name_problem(model_name); !problem.empty()) {
      throw HttpError(400, "model " + model_name + ": " + problem);
    }
    const fs::path model = uploads / model_name;
    if (!fs::is_regular_file(model)) throw HttpError(404, "model " + model_name + " has not been uploaded");
    return model;
  }
  for (const char* extension : {".stl", ".STL"}) {
    const fs::path model = uploads / (fs::path(gcode_name).stem().string() + extension);
    if (fs::is_regular_file(model)) return model;
  }
  return {};
}

bool Service::Impl::busy() const { return starting || calibrating || (job && job->running); }

// A job's files, checked before anything is claimed.
struct Service::Impl::StartFiles {
  fs::path gcode;
  fs::path model;  // empty: none
  OnDefect on_defect = OnDefect::kContinue;
};

Service::Impl::StartFiles Service::Impl::check_start(const StartRequest& request) const {
  if (const auto problem = file_name_problem(request.file); !problem.empty()) {
    throw HttpError(400, "file " + request.file + ": " + problem);
  }
  if (!has_extension(request.file, {".gcode", ".gco", ".g"})) {
    throw HttpError(415, request.file + ": only G-code files (.gcode, .gco, .g) can be printed");
  }
  StartFiles files;
  files.gcode = uploads / request.file;
  if (!fs::is_regular_file(files.gcode)) throw HttpError(404, "file " + request.file + " has not been uploaded");
  files.model = resolve_model(request.file, request.model);
  const auto on_defect = parse_on_defect(request.on_defect);
  if (!on_defect) throw HttpError(400, "on_defect " + request.on_defect + ": expected continue, pause or stop");
  files.on_defect = *on_defect;
  if (request.for_host && !printer.open_camera) {
    throw HttpError(409, "this service has no camera for a host's print: start it with --camera SPEC");
  }
  if (!request.for_host && !printer.open) {
    throw HttpError(409, "this service has no printer (host mode): prints come from the host through the bridge");
  }
  return files;
}

void Service::Impl::claim_printer(const StartRequest& request) {
  std::shared_ptr<HostChannel> stale;
  {
    std::lock_guard lock(mutex);
    if (shutting_down) throw HttpError(503, "the service is shutting down");
    if (request.for_host && !starting && job && job->running && job->host_driven && host_channel) {
      // One printer, one host: a new print from it means the last one ended without its "finish".
      stale = host_channel;
    } else if (busy()) {
      throw HttpError(409, "the printer is busy with job " + (job ? job->id : std::string("(starting)")));
    }
    starting = true;
  }
  if (stale) {
    spdlog::warn("job {}: the host started another print without finishing this one; ending it", job->id);
    stale->close();
  }
}

PrintJobSettings Service::Impl::job_settings(const StartRequest& request, const StartFiles& files,
                                             const std::string& id) const {
  PrintJobSettings settings = PrintJobSettings::from_config(profile);
  settings.gcode_file = files.gcode;
  settings.model_file = files.model;
  std::string calibration;
  {
    std::lock_guard lock(mutex);
    calibration = calibration_file;
  }
  if (!calibration.empty()) settings.use_calibration(calibration);
  try {
    apply_scan_schedule(request.scan.empty() ? options.default_scan : request.scan, settings.injection.plan.schedule,
                        "scan");
  } catch (const ConfigError& error) {
    throw HttpError(400, error.what());
  }
  settings.on_defect = files.on_defect;
  settings.printer_name =
      request.for_host ? "printed by the host" + (request.host.empty() ? std::string() : " (" + request.host + ")")
                       : printer.description;
  if (!request.for_host) {
    settings.time_scale_note = printer.time_scale_note;
    settings.printer_time_scale = printer.time_scale;
  } else if (settings.injection.plan.method == gcode::ScanMethod::kSweep) {
    // The bridge hands the host stepped blocks (moves, M400, M114, a capture per step); passes are not in its API.
    settings.injection.plan.method = gcode::ScanMethod::kStepped;
    spdlog::warn(
        "job {}: the host bridge runs stepped scans; scan_plan.method sweep applies to the daemon's own prints", id);
  }
  if (printer.long_link_timeouts) settings.client.long_command_timeout = std::chrono::milliseconds(600000);
  settings.out_folder = jobs / id;
  return settings;
}

// The upload's stem and the start time, unique under DATA/jobs.
std::string Service::Impl::new_job_id(const std::string& file) const {
  std::string id = fs::path(file).stem().string() + local_time("-%Y%m%d-%H%M%S");
  const std::string base = id;
  for (int n = 2; fs::exists(jobs / id); ++n) id = base + "-" + std::to_string(n);
  return id;
}

PrintJobHooks Service::Impl::job_hooks(const std::string& id) {
  PrintJobHooks hooks;
  hooks.state_changed = [this, id](JobState state, const std::string& message) {
    job_state_changed(id, state, message);
  };
  hooks.progress = [this, id](std::size_t layer, std::size_t count) { job_progress(id, layer, count); };
  hooks.layer_done = [this, id](const inspect::LayerResult& layer) { job_layer_done(id, layer); };
  hooks.temperatures = [this, id](const std::vector<printer::TemperatureReading>& readings) {
    job_temperatures(id, readings);
  };
  hooks.alert = [this, id](const std::string& alert) {
    {
      std::lock_guard lock(mutex);
      if (!job || job->id != id) return;
      job->alerts.push_back(alert);
    }
    bus.publish("alert", {{"job", id}, {"alert", alert}});
  };
  return hooks;
}

void Service::Impl::job_state_changed(const std::string& id, JobState state, const std::string& message) {
  {
    std::lock_guard lock(mutex);
    if (!job || job->id != id) return;
    job->state = state;
    job->message = message;
  }
  spdlog::info("job {}: {}{}{}", id, to_string(state), message.empty() ? "" : ": ", message);
  publish_state();
}

void Service::Impl::job_progress(const std::string& id, std::size_t layer, std::size_t count) {
  nlohmann::json event;
  {
    std::lock_guard lock(mutex);
    if (!job || job->id != id) return;
    job->layer = static_cast<int>(layer);
    job->layer_count = static_cast<int>(count);
    event = {{"job", id},
             {"layer", layer},
             {"layer_count", count},
             {"completion", count > 0 ? 100.0 * static_cast<double>(layer + 1) / static_cast<double>(count) : 0.0}};
  }
  bus.publish("progress", event);
}

void Service::Impl::job_layer_done(const std::string& id, const inspect::LayerResult& layer) {
  nlohmann::json event = inspect::layer_json(layer);
  event["job"] = id;
  const std::string base = "/api/layerscan/jobs/" + id + "/layers/" + inspect::layer_folder_name(layer.id) + "/";
  nlohmann::json urls = nlohmann::json::object();
  for (const auto& [kind, file] : event["images"].items()) urls[kind] = base + file.get<std::string>();
  event["urls"] = urls;
  std::vector<nlohmann::json> defects;
  for (const auto& defect : event["defects"]) {
    nlohmann::json entry = defect;
    entry["job"] = id;
    entry["layer"] = layer.id.json_index();
    entry["z_mm"] = layer.z_mm;
    if (urls.contains("deviation")) entry["thumbnail"] = urls["deviation"];
    defects.push_back(std::move(entry));
  }
  {
    std::lock_guard lock(mutex);
    if (!job || job->id != id) return;
    job->latest_layer = event;
    if (layer.scanned) ++job->layers_scanned;
    if (!layer.scanned && !layer.id.is_reference()) {
      inspect::LayerResult record;
      record.id = layer.id;
      record.unscanned_reason = layer.unscanned_reason;
      job->unscanned.push_back(std::move(record));
    }
    for (const inspect::Defect& defect : layer.comparison.defects) {
      if (defect.track_id == 0 || job->defect_tracks.insert(defect.track_id).second) ++job->defect_count;
    }
    for (const auto& defect : defects) {
      job->defects.push_back(defect);
      if (job->defects.size() > kMaxDefectsKept) job->defects.pop_front();
    }
  }
  bus.publish("layer", event);
  if (!layer.scanned && !layer.id.is_reference()) {
    bus.publish(
        "unscanned",
        {{"job", id}, {"layer", layer.id.json_index()}, {"z_mm", layer.z_mm}, {"reason", layer.unscanned_reason}});
  }
  for (const auto& defect : defects) bus.publish("defect", defect);
}

void Service::Impl::job_temperatures(const std::string& id, const std::vector<printer::TemperatureReading>& readings) {
  nlohmann::json heaters = nlohmann::json::object();
  for (const auto& reading : readings) {
    // Marlin's T (or T0) is OctoPrint's tool0, B its bed.
    const std::string name = reading.sensor == "T" || reading.sensor == "T0" ? "tool0"
                             : reading.sensor == "B"                         ? "bed"
                                                                             : "";
    if (name.empty()) continue;
    heaters[name] = {{"actual", reading.current_c}, {"target", reading.target_c.value_or(0.0)}, {"offset", 0}};
  }
  std::lock_guard lock(mutex);
  if (job && job->id == id) job->temperatures = heaters;
}

JobRecord Service::Impl::job_record(const StartRequest& request, const StartFiles& files, const std::string& id,
                                    const PrintJob& print_job) const {
  JobRecord record;
  record.id = id;
  record.file = request.file;
  record.model = files.model.filename().string();
  record.host_driven = request.for_host;
  record.host = request.host;
  record.folder = jobs / id;
  record.started_at = local_time();
  record.started = std::chrono::steady_clock::now();
  record.layer_count = static_cast<int>(print_job.injection().analysis.layers.size());
  record.file_size = fs::file_size(files.gcode);
  record.file_date = unix_seconds(fs::last_write_time(files.gcode));
  return record;
}

void Service::Impl::launch_host_job(std::unique_ptr<PrintJob> print_job, const std::string& id) {
  host_channel = std::make_shared<HostChannel>();
  host_blocks = std::make_shared<const std::vector<HostScanBlock>>(print_job->host_blocks());
  // The whole plan in the job folder: what the host was asked to run, for checks after the print.
  nlohmann::json plan{{"blocks", nlohmann::json::array()}};
  for (const HostScanBlock& block : *host_blocks) plan["blocks"].push_back(host_block_to_json(block));
  std::error_code ignored;  // a folder that cannot be made fails the write below, with its path
  fs::create_directories(job->folder, ignored);
  write_file_atomically(job->folder / "scan_blocks.json", plan.dump(1));
  job_thread = std::thread(&Impl::run_host_job, this, std::move(print_job), control.get(), host_channel, id);
}

nlohmann::json Service::Impl::start_job(const StartRequest& request) {
  const StartFiles files = check_start(request);
  claim_printer(request);
  struct StartingGuard {
    Impl& impl;
    ~StartingGuard() {
      std::lock_guard lock(impl.mutex);
      impl.starting = false;
    }
  } guard{*this};
  if (job_thread.joinable()) job_thread.join();  // the previous job has ended (not busy)

  const std::string id = new_job_id(request.file);
  PrintJobSettings settings = job_settings(request, files, id);
  std::unique_ptr<PrintJob> print_job;
  try {
    print_job = std::make_unique<PrintJob>(std::move(settings), job_hooks(id));
  } catch (const HttpError&) {
    throw;
  } catch (const Error& error) {
    throw HttpError(400, error.what());
  }
  JobRecord record = job_record(request, files, id, *print_job);
  spdlog::info("job {}: {} with {}{}: {}", id, request.file,
               record.model.empty() ? "no model (judged against its toolpaths)" : "model " + record.model,
               request.for_host ? ", printed by the host" : "", print_job->injection().summary());
  nlohmann::json answer;
  {
    std::lock_guard lock(mutex);
    job = std::move(record);
    selected_file = request.file;
    control = std::make_unique<JobControl>();
    if (request.for_host) {
      launch_host_job(std::move(print_job), id);
    } else {
      host_channel.reset();
      host_blocks.reset();
      job_thread = std::thread(&Impl::run_job, this, std::move(print_job), control.get(), id);
    }
    answer = job_json_locked();
  }
  publish_state();
  return answer;
}

void Service::Impl::run_job(std::unique_ptr<PrintJob> print_job, JobControl* job_control, std::string id) {
  run_to_end(std::move(print_job), id, "", [&](PrintJob& job) {
    std::unique_ptr<PrinterSession> session = printer.open();
    return job.run(session->port(), session->camera(), *job_control);
  });
}

void Service::Impl::run_host_job(std::unique_ptr<PrintJob> print_job, JobControl* job_control,
                                 std::shared_ptr<HostChannel> channel, std::string id) {
  run_to_end(std::move(print_job), id, " by the host", [&](PrintJob& job) {
    std::unique_ptr<printer::Camera> camera = printer.open_camera();
    return job.run_for_host(*channel, *camera, *job_control);
  });
  channel->close();  // the host's further calls are answered "the job has ended"
}

void Service::Impl::run_to_end(std::unique_ptr<PrintJob> print_job, const std::string& id, const char* printed_by,
                               const std::function<PrintJobResult(PrintJob&)>& run) {
  JobState state = JobState::kFailed;
  std::string message;
  try {
    const PrintJobResult result = run(*print_job);
    state = result.state;
    message = result.summary.message;
    spdlog::info("job {}: {}: {} layers printed{}, {} scanned, {} defect{}; report {}", id, to_string(state),
                 result.summary.layers_printed, printed_by, result.layers_scanned, result.defects,
                 result.defects == 1 ? "" : "s", (result.folder / "report.html").string());
  } catch (const std::exception& error) {
    state = JobState::kFailed;
    message = error.what();
    spdlog::error("job {}: {}", id, message);
  }
  print_job.reset();
  end_job(id, state, message);
}

void Service::Impl::end_job(const std::string& id, JobState state, const std::string& message) {
  // A job frees hundreds of MB of frames and maps across its threads' malloc arenas; hand them back to the system
  // so that an idle service stays small between prints.
  malloc_trim(0);
  const struct mallinfo2 heap = mallinfo2();
  spdlog::info("job {}: after it, malloc holds {:.1f} MB in use, {:.1f} MB free in its arenas", id,
               static_cast<double>(heap.uordblks + heap.hblkhd) / 1048576.0,
               static_cast<double>(heap.fordblks) / 1048576.0);
  {
    std::lock_guard lock(mutex);
    if (job && job->id == id) {
      job->state = state;
      job->message = message;
      job->running = false;
      job->elapsed_s = seconds_since(job->started);
    }
  }
  publish_state();
}

void Service::Impl::wait_until_ended(const std::string& id, std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    {
      std::lock_guard lock(mutex);
      if (!job || job->id != id || !job->running) return;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
}

std::shared_ptr<HostChannel> Service::Impl::host_channel_for(const std::string& id) const {
  std::lock_guard lock(mutex);
  if (!job || job->id != id || !job->host_driven || !host_channel) throw HttpError(404, "no host job " + id);
  if (!job->running) throw HttpError(409, "job " + id + " has ended (" + std::string(to_string(job->state)) + ")");
  return host_channel;
}

HostReply Service::Impl::host_call(const std::string& id, HostEvent event, std::chrono::milliseconds timeout) {
  return host_channel_for(id)->call(std::move(event), timeout);
}

nlohmann::json Service::Impl::host_block_json(const std::string& id, const ScanLayer& layer) {
  std::shared_ptr<const std::vector<HostScanBlock>> blocks;
  {
    std::lock_guard lock(mutex);
    if (!job || job->id != id || !job->host_driven || !host_blocks) throw HttpError(404, "no host job " + id);
    blocks = host_blocks;
  }
  for (const HostScanBlock& block : *blocks) {
    if (block.layer == layer) return host_block_to_json(block);
  }
  throw HttpError(404, "job " + id + " has no scan planned for the " + layer.label());
}

void Service::Impl::command_job(const std::string& command) {
  std::lock_guard lock(mutex);
  if (!job || !job->running || !control) throw HttpError(409, "no job is printing");
  const bool paused = control->paused || job->state == JobState::kPaused;
  if (job->host_driven) {
    // The host prints: a pause or cancel is passed on at its next scan; resuming is the host's.
    if (command == "cancel") {
      if (control->stop && host_channel) {
        spdlog::warn("job {}: cancelled twice while the host has not finished; ending it here", job->id);
        host_channel->close();
      }
      control->stop = true;
    } else if (command == "pause" || (command == "toggle" && !paused)) {
      control->pause = true;
    } else if (command == "resume" || command == "toggle") {
      if (paused) throw HttpError(409, "the host paused this print: resume it there");
      control->pause = false;
    } else {
      throw HttpError(400, "unknown job command " + command);
    }
    return;
  }
  if (command == "cancel") {
    control->stop = true;
  } else if (command == "pause" || (command == "toggle" && !paused)) {
    if (!paused) control->pause = true;
  } else if (command == "resume" || command == "toggle") {
    if (paused) {
      control->resume = true;
    } else {
      control->pause = false;  // a pause asked for but not reached yet
    }
  } else {
    throw HttpError(400, "unknown job command " + command);
  }
}

void Service::Impl::stop_job_and_wait() {
  for (;;) {
    {
      std::lock_guard lock(mutex);
      shutting_down = true;
      if (!starting) {  // a start under way finishes first: then its job is stopped like any other
        if (control && job && job->running) {
          spdlog::info("stopping job {} safely (its results are kept)", job->id);
          control->stop = true;
          if (job->host_driven && host_channel) host_channel->close();  // the host's print goes on without scans
        }
        break;
      }
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  if (job_thread.joinable()) job_thread.join();
}

std::string Service::Impl::octoprint_state_locked() const {
  if (starting) return "Starting";
  if (!job || !job->running) return "Operational";
  if (control && control->stop) return "Cancelling";
  if (job->state == JobState::kPaused) return "Paused";
  if (control && control->pause) return "Pausing";
  if (job->state == JobState::kStarting || job->state == JobState::kConnecting) return "Starting";
  if (job->state == JobState::kStopping) return "Cancelling";
  return "Printing";
}

nlohmann::json Service::Impl::job_json_locked() const {
  if (!job) return nullptr;
  const double elapsed = job->running ? seconds_since(job->started) : job->elapsed_s;
  JobState state = job->state;
  if (job->running && control && control->pause && state == JobState::kPrinting) state = JobState::kPausing;
  if (job->running && control && control->stop && state != JobState::kStopping) state = JobState::kStopping;
  nlohmann::json unscanned = nlohmann::json::array();
  for (const inspect::UnscannedGroup& group : inspect::unscanned_by_reason(job->unscanned)) {
    nlohmann::json layers = nlohmann::json::array();
    for (const ScanLayer& layer : group.layers) layers.push_back(layer.json_index());
    unscanned.push_back({{"reason", group.reason}, {"example", group.example}, {"layers", layers}});
  }
  return {
      {"id", job->id},
      {"file", job->file},
      {"model", job->model},
      {"state", to_string(state)},
      {"message", job->message},
      {"running", job->running},
      {"layer", job->layer.value_or(-1)},
      {"layer_count", job->layer_count},
      {"completion", job->layer_count > 0 && job->layer ? 100.0 * (*job->layer + 1) / job->layer_count : 0.0},
      {"layers_scanned", job->layers_scanned},
      {"layers_unscanned", job->unscanned.size()},
      {"unscanned", unscanned},
      {"alerts", job->alerts},
      {"defect_count", job->defect_count},
      {"started_at", job->started_at},
      {"elapsed_s", elapsed},
      {"latest_layer", job->latest_layer},
      {"defects", nlohmann::json(std::vector<nlohmann::json>(job->defects.begin(), job->defects.end()))},
      {"report", "/api/layerscan/jobs/" + job->id + "/report.html"},
      {"printed_by",
       job->host_driven ? (job->host.empty() ? std::string("host") : job->host) : std::string("layerscan")},
  };
}

nlohmann::json Service::Impl::state_json() const {
  std::lock_guard lock(mutex);
  return {
      {"printer",
       {{"state", octoprint_state_locked()},
        {"description", printer.description},
        {"virtual", printer.is_virtual},
        {"busy", busy()}}},
      {"job", job_json_locked()},
      {"selected_file", selected_file},
      {"subscribers", bus.subscribers()},
  };
}

void Service::Impl::publish_state() { bus.publish("state", state_json()); }

nlohmann::json Service::Impl::history_json() const {
  std::vector<nlohmann::json> entries;
  std::error_code error;
  for (const auto& entry : fs::directory_iterator(jobs, error)) {
    const std::string id = entry.path().filename().string();
    if (!entry.is_directory() || !file_name_problem(id).empty()) continue;
    const fs::path report = entry.path() / "report.json";
    if (!fs::is_regular_file(report)) continue;
    nlohmann::json json;
    try {
      json = nlohmann::json::parse(read_file(report));
    } catch (const std::exception&) {
      continue;  // being replaced (written atomically, so only in a race with deletion) or foreign
    }
    entries.push_back({
        {"id", id},
        {"job", json.value("job", "")},
        {"file", fs::path(json.value("gcode_file", "")).filename().string()},
        {"state", json.value("state", "")},
        {"message", json.value("message", "")},
        {"started_at", json.value("started_at", "")},
        {"layer_count", json.value("layer_count", 0)},
        {"layers_scanned", json.value("layers_scanned", 0)},
        // Physical defects, as the live job counts them (reports before the tracks: their sightings).
        {"defect_count", json.contains("defect_tracks") && json["defect_tracks"].is_array()
                             ? static_cast<int>(json["defect_tracks"].size())
                             : json.value("defect_count", 0)},
        {"print_time_s", json.value("print_time_s", 0.0)},
        {"report", "/api/layerscan/jobs/" + id + "/report.html"},
    });
  }
  std::sort(entries.begin(), entries.end(), [](const nlohmann::json& a, const nlohmann::json& b) {
    return a["started_at"].get<std::string>() > b["started_at"].get<std::string>();
  });
  return {{"jobs", entries}};
}

nlohmann::json Service::Impl::calibration_json() const {
  std::string active;
  nlohmann::json last_z_steps;
  {
    std::lock_guard lock(mutex);
    active = calibration_file;
    last_z_steps = z_steps;
  }
  PrintJobSettings settings = PrintJobSettings::from_config(profile);
  if (!active.empty()) settings.use_calibration(active);
  const inspect::ScannerProfile& scanner = settings.scanner;
  const gcode::ScanPlanOptions& plan = settings.injection.plan;
  return {
      {"profile", profile.file()},
      {"scanner", scanner.name},
      {"camera",
       {{"width_px", scanner.camera.width_px},
        {"height_px", scanner.camera.height_px},
        {"focal_length_px", {scanner.camera.fx_px, scanner.camera.fy_px}},
        {"principal_point_px", {scanner.camera.cx_px, scanner.camera.cy_px}},
        {"distortion", scanner.camera.distortion}}},
      {"geometry",
       {{"camera_to_bed_mm", scanner.geometry.camera_to_bed_mm},
        {"baseline_mm", scanner.geometry.baseline_mm},
        {"pixels_per_mm", scanner.geometry.pixels_per_mm},
        {"laser_angle_deg", scanner.laser_angle_deg}}},
      {"scan",
       {{"step_mm", plan.step_mm},
        {"scan_axis", std::string(to_string(scanner.scan_axis))},
        {"camera_offset_mm", {plan.camera_offset_mm[0], plan.camera_offset_mm[1]}},
        {"laser_offset_mm", {plan.laser_offset_mm[0], plan.laser_offset_mm[1]}},
        {"camera_above_nozzle_mm", plan.camera_above_nozzle_mm},
        {"clearance_mm", plan.clearance_mm}}},
      {"cell_mm", settings.cell_mm},
      {"calibration_file", active.empty() ? nlohmann::json() : nlohmann::json(active)},
      {"z_steps", last_z_steps},
  };
}

nlohmann::json Service::Impl::file_json(const std::string& name, const std::string& base_url) const {
  const fs::path path = uploads / name;
  const bool gcode = has_extension(name, {".gcode", ".gco", ".g"});
  nlohmann::json json = {
      {"name", name},
      {"display", name},
      {"path", name},
      {"origin", "local"},
      {"type", gcode ? "machinecode" : "model"},
      {"typePath", gcode ? nlohmann::json{"machinecode", "gcode"} : nlohmann::json{"model", "stl"}},
      {"refs",
       {{"resource", base_url + "/api/files/local/" + name},
        {"download", base_url + "/downloads/files/local/" + name}}},
  };
  std::error_code error;
  const auto size = fs::file_size(path, error);
  if (!error) json["size"] = size;
  const auto time = fs::last_write_time(path, error);
  if (!error) json["date"] = unix_seconds(time);
  return json;
}

nlohmann::json Service::Impl::files_json(const std::string& base_url) const {
  std::vector<std::string> names;
  std::error_code error;
  for (const auto& entry : fs::directory_iterator(uploads, error)) {
    const std::string name = entry.path().filename().string();
    if (entry.is_regular_file() && file_name_problem(name).empty()) names.push_back(name);
  }
  std::sort(names.begin(), names.end());
  nlohmann::json files = nlohmann::json::array();
  for (const auto& name : names) files.push_back(file_json(name, base_url));
  const fs::space_info space = fs::space(uploads, error);
  return {{"files", files}, {"free", error ? 0 : space.available}, {"total", error ? 0 : space.capacity}};
}

Service::Service(ServiceOptions options, ConfigNode profile, PrinterAccess printer) {
  if (const auto problem = options.check(); !problem.empty()) throw ConfigError("serve: " + problem);
  if (!printer.open && !printer.open_camera) throw ConfigError("serve: neither a printer nor a camera to open");
  impl_ = std::make_unique<Impl>(std::move(options), std::move(profile), std::move(printer));
  Impl& impl = *impl_;
  impl.uploads = impl.options.data_folder / "uploads";
  impl.jobs = impl.options.data_folder / "jobs";
  for (const fs::path& folder : {impl.options.data_folder, impl.uploads, impl.jobs}) {
    std::error_code error;
    fs::create_directories(folder, error);
    if (error || !fs::is_directory(folder)) {
      throw FileError(folder.string() + ": cannot create the folder: " + error.message());
    }
  }
  impl.lock_data_folder();
  impl.mark_interrupted_jobs();
  impl.load_api_key();
  impl.access_policy.api_key = impl.api_key;
  impl.access_policy.allowed_hosts = impl.options.allowed_hosts;
  // A bad profile fails now, not at the first job; its warnings are logged once, here.
  check_and_log_profile(impl.profile);
  impl.setup_routes();
  // httplib listens with a backlog of 5: a burst of event-stream clients (a hundred browsers reconnecting after a
  // restart) would see dropped SYNs and one-second retries. Listening again on the bound socket raises it.
  int listening_socket = -1;
  impl.server.set_socket_options([&listening_socket](int socket) {
    httplib::default_socket_options(socket);
    listening_socket = socket;
  });
  impl.port =
      impl.options.http_port == 0
          ? impl.server.bind_to_any_port(impl.options.bind_address)
          : (impl.server.bind_to_port(impl.options.bind_address, impl.options.http_port) ? impl.options.http_port : -1);
  if (impl.port <= 0) {
    throw ConfigError("serve: cannot listen on " + impl.options.bind_address + ":" +
                      std::to_string(impl.options.http_port) + " (in use, or not an address of this machine)");
  }
  if (listening_socket >= 0) ::listen(listening_socket, SOMAXCONN);
}

Service::~Service() {
  if (!impl_) return;
  impl_->stop_job_and_wait();
  impl_->bus.close();
  impl_->server.stop();
}

int Service::port() const { return impl_->port; }

const fs::path& Service::api_key_file() const { return impl_->key_file; }

const std::string& Service::api_key() const { return impl_->api_key; }

const std::vector<HttpRoute>& Service::routes() const { return impl_->routes; }

void Service::run(const std::atomic<bool>& stop) {
  Impl& impl = *impl_;
  std::atomic<bool> listening_ended{false};
  std::thread listener([&impl, &listening_ended] {
    impl.server.listen_after_bind();
    listening_ended = true;
  });
  // stop() before the accept loop runs would be lost: wait for it (or for its failure).
  while (!impl.server.is_running() && !listening_ended) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  while (!stop && !listening_ended) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  spdlog::info("shutting down");
  impl.stop_job_and_wait();
  impl.bus.close();  // event streams end (after the final state event)
  impl.server.stop();
  listener.join();
  if (!stop) throw Error("serve: the HTTP server stopped unexpectedly");
}

}  // namespace layerscan::daemon
