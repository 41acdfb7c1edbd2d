// The service's inside, shared by service.cc (jobs, state) and service_http.cc (routes, authentication).
#pragma once

#include <map>
#include <optional>
#include <set>
#include <stdexcept>
#include <thread>
#include <type_traits>

#include "layerscan/daemon/calibrate_z_steps.h"
#include "layerscan/daemon/http_access.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/daemon/service.h"
// After Eigen (via print_job.h): <resolv.h>, which httplib includes, defines _res, an Eigen parameter name.
#include <httplib.h>

namespace layerscan::daemon {

struct StartRequest {
  std::string file;   // an uploaded G-code file
  std::string model;  // an uploaded STL; empty: see resolve_model()
  std::string scan;   // schedule, as `layerscan print --scan`; empty: the service's default
  std::string on_defect = "continue";
  bool for_host = false;  // the host prints the file and runs the scan blocks (the OctoPrint bridge)
  std::string host;       // "OctoPrint 1.10.2", for the record
};

// The current (or last) job, as the API reports it. Guarded by Service::Impl::mutex.
struct JobRecord {
  std::string id;    // folder name under DATA/jobs
  std::string file;  // upload name
  std::string model;
  std::filesystem::path folder;
  JobState state = JobState::kStarting;
  std::string message;
  std::optional<int> layer;  // the print's layer being scanned or last scanned (0-based); none before the first
  int layer_count = 0;
  int layers_scanned = 0;
  // The layers due a scan that did not get one (their records without maps), for "unscanned" by reason.
  std::vector<inspect::LayerResult> unscanned;
  std::vector<std::string> alerts;  // position errors (PrintJobHooks::alert), in the order raised
  int defect_count = 0;  // physical defects: the distinct tracks of the sightings (one untracked sighting, one)
  std::set<int> defect_tracks;
  bool running = true;
  bool host_driven = false;  // printed by a host through the bridge
  std::string host;
  std::string started_at;  // ISO 8601 local time
  std::chrono::steady_clock::time_point started;
  double elapsed_s = 0.0;  // when finished
  double estimated_print_s = 0.0;
  std::uintmax_t file_size = 0;
  std::int64_t file_date = 0;          // unix seconds
  nlohmann::json latest_layer;         // the last layer event's data (null before the first)
  std::deque<nlohmann::json> defects;  // the most recent ones (kMaxDefectsKept)
  nlohmann::json temperatures;  // OctoPrint's {"tool0": {"actual", "target", "offset"}, "bed": ...}, as last reported
};

struct Service::Impl {
  static constexpr std::size_t kMaxDefectsKept = 50;

  ServiceOptions options;
  ConfigNode profile;
  PrinterAccess printer;
  std::filesystem::path uploads;
  std::filesystem::path jobs;
  std::filesystem::path key_file;  // empty when the key came from the command line
  std::string api_key;
  int data_lock = -1;  // DATA/.lock, held for the service's life
  EventBus bus;
  httplib::Server server;
  int port = 0;
  HttpAccessPolicy access_policy;
  std::vector<HttpRoute> routes;  // every route registered, for Service::routes()

  // The page's sessions (cookie token -> expiry): reads without the key in the URL. Guarded by session_mutex.
  static constexpr std::chrono::hours kSessionLifetime{24};
  mutable std::mutex session_mutex;
  std::map<std::string, std::chrono::steady_clock::time_point> sessions;

  mutable std::mutex mutex;  // everything below
  std::optional<JobRecord> job;
  bool starting = false;  // a start is being prepared outside the lock
  bool shutting_down = false;
  std::unique_ptr<JobControl> control;
  std::thread job_thread;
  std::string selected_file;
  // A host-driven job: its rendezvous with the HTTP threads and its scan blocks.
  std::shared_ptr<HostChannel> host_channel;
  std::shared_ptr<const std::vector<HostScanBlock>> host_blocks;
  // On-demand calibration (service_calibration.cc): a z-step run holds the printer like a job (busy()).
  bool calibrating = false;
  std::string calibration_file;      // every new job's triangulation: --calibration, then the latest z-step run
  nlohmann::json z_steps = nullptr;  // the latest z-step run: state, file or message, levels, uncertainty

  Impl(ServiceOptions service_options, ConfigNode printer_profile, PrinterAccess access);
  ~Impl();
  Impl(const Impl&) = delete;
  Impl& operator=(const Impl&) = delete;

  // service.cc
  void lock_data_folder();       // flock on DATA/.lock: one service per data folder
  void mark_interrupted_jobs();  // jobs left "running" by a service that died
  void load_api_key();
  std::filesystem::path resolve_model(const std::string& gcode_name, const std::string& model_name) const;
  nlohmann::json start_job(const StartRequest& request);
  // start_job's steps: the request checked, the printer claimed (starting), the job's settings, id, hooks and
  // record, and (lock held) a host job's channel, plan and thread.
  struct StartFiles;
  StartFiles check_start(const StartRequest& request) const;
  void claim_printer(const StartRequest& request);
  PrintJobSettings job_settings(const StartRequest& request, const StartFiles& files, const std::string& id) const;
  std::string new_job_id(const std::string& file) const;
  PrintJobHooks job_hooks(const std::string& id);
  JobRecord job_record(const StartRequest& request, const StartFiles& files, const std::string& id,
                       const PrintJob& print_job) const;
  void launch_host_job(std::unique_ptr<PrintJob> print_job, const std::string& id);
  // The job's hooks: its record and events (job `id`, if it is still the current one).
  void job_state_changed(const std::string& id, JobState state, const std::string& message);
  void job_progress(const std::string& id, std::size_t layer, std::size_t count);
  void job_layer_done(const std::string& id, const inspect::LayerResult& layer);
  void job_temperatures(const std::string& id, const std::vector<printer::TemperatureReading>& readings);
  void run_job(std::unique_ptr<PrintJob> print_job, JobControl* job_control, std::string id);
  void run_host_job(std::unique_ptr<PrintJob> print_job, JobControl* job_control, std::shared_ptr<HostChannel> channel,
                    std::string id);
  // Runs a job on the job thread, logs how it ended and records that (end_job), whatever happens.
  void run_to_end(std::unique_ptr<PrintJob> print_job, const std::string& id, const char* printed_by,
                  const std::function<PrintJobResult(PrintJob&)>& run);
  // The bridge: hands an event to the running host job `id` (HttpError 404 when there is none).
  HostReply host_call(const std::string& id, HostEvent event, std::chrono::milliseconds timeout);
  // The running host job `id`'s channel (HttpError 404 when there is none, 409 when it has ended).
  std::shared_ptr<HostChannel> host_channel_for(const std::string& id) const;
  nlohmann::json host_block_json(const std::string& id, const ScanLayer& layer);
  // Waits (up to `timeout`) until job `id` has ended and written its report.
  void wait_until_ended(const std::string& id, std::chrono::milliseconds timeout);
  void end_job(const std::string& id, JobState state, const std::string& message);
  // "pause", "resume", "toggle", "cancel"; HttpError 409 when there is no job to apply it to.
  void command_job(const std::string& command);
  // Refuses new jobs, stops the running one safely and waits for it (called by the thread that owns the service).
  void stop_job_and_wait();
  bool busy() const;  // a job is starting or running (lock held by the caller)
  nlohmann::json state_json() const;
  nlohmann::json job_json_locked() const;
  nlohmann::json history_json() const;
  nlohmann::json calibration_json() const;
  // service_calibration.cc: claims the printer and runs `calibrate z-steps` on the job thread; its file becomes
  // every later job's calibration. HttpError 409 when busy or without a printer, 400 for a bad plan.
  nlohmann::json start_z_steps(const ZStepPlan& plan);
  void run_z_steps(ZStepPlan plan, std::filesystem::path file);
  nlohmann::json files_json(const std::string& base_url) const;
  nlohmann::json file_json(const std::string& name, const std::string& base_url) const;
  std::string octoprint_state_locked() const;  // "Operational", "Printing", "Pausing", "Paused", "Cancelling"
  void publish_state();

  // service_http.cc: the server's rules (time-outs, access, headers, errors), then the routes in groups, each
  // with a named handler.
  void setup_routes();
  void configure_server();
  HttpAccessDecision access_decision(const httplib::Request& request) const;
  void add_page_routes();
  void add_octoprint_routes();
  void add_layerscan_routes();
  void add_bridge_routes();
  // Registers a route with httplib and in `routes`.
  template <class Handler>
  void add_route(const std::string& method, const std::string& pattern, Handler handler) {
    routes.push_back({method, pattern});
    if constexpr (std::is_invocable_v<Handler&, const httplib::Request&, httplib::Response&>) {
      if (method == "GET")
        server.Get(pattern, std::move(handler));
      else if (method == "POST")
        server.Post(pattern, std::move(handler));
      else if (method == "DELETE")
        server.Delete(pattern, std::move(handler));
      else
        throw std::logic_error("add_route: no such method " + method);
    } else {  // reads its body itself (uploads)
      if (method != "POST") throw std::logic_error("add_route: a content reader for " + method);
      server.Post(pattern, httplib::Server::HandlerWithContentReader(std::move(handler)));
    }
  }
  using Handler = void (Impl::*)(const httplib::Request&, httplib::Response&);
  auto bind(Handler handler) {
    return [this, handler](const httplib::Request& request, httplib::Response& response) {
      (this->*handler)(request, response);
    };
  }
  // The page and its session.
  void get_page_file(const char* file, httplib::Response& response);
  void post_session(const httplib::Request& request, httplib::Response& response);
  void delete_session(const httplib::Request& request, httplib::Response& response);
  // The OctoPrint-compatible subset.
  void get_version(const httplib::Request& request, httplib::Response& response);
  void get_server(const httplib::Request& request, httplib::Response& response);
  void get_files(const httplib::Request& request, httplib::Response& response);
  void get_file(const httplib::Request& request, httplib::Response& response);
  void download_file(const httplib::Request& request, httplib::Response& response);
  void post_upload(const httplib::Request& request, httplib::Response& response, const httplib::ContentReader& reader);
  void post_file_command(const httplib::Request& request, httplib::Response& response);
  void delete_file(const httplib::Request& request, httplib::Response& response);
  void get_job(const httplib::Request& request, httplib::Response& response);
  void post_job_command(const httplib::Request& request, httplib::Response& response);
  void get_printer(const httplib::Request& request, httplib::Response& response);
  void get_connection(const httplib::Request& request, httplib::Response& response);
  void post_connection_command(const httplib::Request& request, httplib::Response& response);
  // layerscan's own API.
  void post_layerscan_job(const httplib::Request& request, httplib::Response& response);
  void post_z_steps(const httplib::Request& request, httplib::Response& response);
  void get_layerscan_job(const httplib::Request& request, httplib::Response& response);
  void get_job_folder_file(const httplib::Request& request, httplib::Response& response);
  void get_events(const httplib::Request& request, httplib::Response& response);
  // The bridge.
  void post_bridge_job(const httplib::Request& request, httplib::Response& response);
  void get_bridge_scan(const httplib::Request& request, httplib::Response& response);
  void post_bridge_capture(const httplib::Request& request, httplib::Response& response);
  void post_bridge_scan_done(const httplib::Request& request, httplib::Response& response);
  void post_bridge_finish(const httplib::Request& request, httplib::Response& response);
  std::string new_session();
  bool session_valid(const std::string& token) const;
};

}  // namespace layerscan::daemon
