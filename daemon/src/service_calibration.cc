// The service's on-demand calibration: POST /api/layerscan/calibration/z-steps holds the printer like a job while
// `calibrate z-steps` runs on the job thread (calibrate_z_steps.h), writes DATA/calibration/z-steps-TIME.json and
// makes it every later job's calibration. Progress and the result go out as "calibration" events and stay in
// GET /api/layerscan/calibration.
#include <spdlog/spdlog.h>

#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "service_impl.h"

namespace layerscan::daemon {

namespace fs = std::filesystem;

nlohmann::json Service::Impl::start_z_steps(const ZStepPlan& plan) {
  PrintJobSettings settings = PrintJobSettings::from_config(profile);
  try {
    check_z_step_plan(plan, settings.machine.max_z_mm);
  } catch (const ConfigError& error) {
    throw HttpError(400, error.what());
  }
  if (!printer.open) throw HttpError(409, "this service has no printer (host mode): it cannot move the head");
  const fs::path file = options.data_folder / "calibration" / ("z-steps-" + local_time("%Y%m%d-%H%M%S") + ".json");
  nlohmann::json answer;
  {
    std::lock_guard lock(mutex);
    if (shutting_down) throw HttpError(503, "the service is shutting down");
    if (busy()) {
      throw HttpError(409, calibrating ? "a z-step calibration is already running"
                                       : "the printer is busy with job " + (job ? job->id : std::string("(starting)")));
    }
    calibrating = true;
    z_steps = {
        {"state", "running"}, {"file", file.string()}, {"frames", 0}, {"frames_total", plan.levels * plan.positions}};
    answer = z_steps;
    if (job_thread.joinable()) job_thread.join();  // the last job has ended (not busy)
    job_thread = std::thread(&Impl::run_z_steps, this, plan, file);
  }
  bus.publish("calibration", answer);
  publish_state();
  return answer;
}

void Service::Impl::run_z_steps(ZStepPlan plan, fs::path file) {
  nlohmann::json result;
  try {
    PrintJobSettings settings = PrintJobSettings::from_config(profile);
    settings.printer_name = printer.description;
    if (printer.long_link_timeouts) settings.client.long_command_timeout = std::chrono::milliseconds(600000);
    std::unique_ptr<PrinterSession> session = printer.open();
    const ZStepRun run = run_z_step_calibration(
        session->port(), session->camera(), settings, plan, [&](std::size_t done, std::size_t total) {
          if (done % static_cast<std::size_t>(std::max(1, plan.positions)) != 0 && done != total) return;
          bus.publish("calibration", {{"state", "running"}, {"frames", done}, {"frames_total", total}});
        });
    fs::create_directories(file.parent_path());
    inspect::save_calibration(file, run.calibration);
    result = {{"state", "done"},
              {"file", file.string()},
              {"summary", run.fit.brief_report()},
              {"camera_above_nozzle_mm", run.fit.camera_above_nozzle_mm},
              {"levels", run.calibration.provenance["levels"]},
              {"height_uncertainty", run.calibration.provenance["height_uncertainty"]}};
    spdlog::info("z-step calibration: {}; written to {}, used by the next jobs", run.fit.brief_report(), file.string());
  } catch (const std::exception& error) {
    result = {{"state", "failed"}, {"message", error.what()}};
    spdlog::error("z-step calibration failed: {}", error.what());
  }
  {
    std::lock_guard lock(mutex);
    if (result["state"] == "done") calibration_file = file.string();
    z_steps = result;
    calibrating = false;
  }
  bus.publish("calibration", result);
  publish_state();
}

}  // namespace layerscan::daemon
