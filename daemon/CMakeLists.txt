# The service pieces live in a library so tests can drive them; main.cc only parses the command line.
set(daemon_sources
  src/calibrate_command.cc
  src/calibrate_phantom_command.cc
  src/calibrate_z_steps_command.cc
  src/connection_threads.cc
  src/extract_command.cc
  src/host_channel.cc
  src/http_access.cc
  src/inject_command.cc
  src/inspection_worker.cc
  src/job_recorder.cc
  src/position_watch.cc
  src/job_setup.cc
  src/job_state.cc
  src/model_placement.cc
  src/moonraker_agent.cc
  src/print_command.cc
  src/print_job.cc
  src/print_job_host.cc
  src/print_job_run.cc
  src/printer_commands.cc
  src/progress_bar.cc
  src/proxy.cc
  src/proxy_command.cc
  src/replay_command.cc
  src/sample_command.cc
  src/scan_setup.cc
  src/serve_command.cc
  src/service.cc
  src/service_calibration.cc
  src/service_events.cc
  src/service_http.cc
  src/stop_signals.cc
  src/sweep_timing.cc
  src/upload_receiver.cc
  src/virtual_camera_command.cc)
add_library(layerscan_daemon STATIC ${daemon_sources})
add_library(layerscan::daemon ALIAS layerscan_daemon)
target_include_directories(layerscan_daemon PUBLIC include PRIVATE src)
target_link_libraries(layerscan_daemon PUBLIC layerscan::inspect layerscan::printer layerscan::gcode layerscan::common
                      CLI11::CLI11 spdlog::spdlog Threads::Threads)
# The virtual printer behind `demo`, `virtual-printer`, `--virtual` and `sample`; no daemon header exposes it.
target_link_libraries(layerscan_daemon PRIVATE layerscan::sim)
# The HTTP service (service_impl.h, connection_threads.h); the printer library keeps its own use private.
target_link_libraries(layerscan_daemon PRIVATE PkgConfig::HTTPLIB)
# Profiles and the demo's model and G-code are read from the checkout (LAYERSCAN_DATA_DIR overrides at run time).
target_compile_definitions(layerscan_daemon PRIVATE LAYERSCAN_DATA_DIR="${CMAKE_SOURCE_DIR}")

add_executable(layerscan src/main.cc)
target_link_libraries(layerscan PRIVATE layerscan::daemon)
