// layerscan: watches FDM prints layer by layer with a line laser and a camera. This file only wires the
// sub-commands; each lives in its own *_command.cc.
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <iostream>

#include "layerscan/common/error.h"
#include "layerscan/common/version.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/inject_command.h"
#include "layerscan/daemon/printer_commands.h"

int main(int argc, char** argv) {
  spdlog::set_default_logger(spdlog::stderr_color_mt("layerscan"));
  spdlog::set_pattern("%^[%l]%$ %v");

  CLI::App app{"layerscan - in-situ laser-line inspection of FDM prints"};
  app.require_subcommand(1);
  app.set_version_flag("--version", std::string("layerscan ") + layerscan::kVersion);
  bool verbose = false;
  app.add_flag("-v,--verbose", verbose, "Log debug detail to stderr");
  app.parse_complete_callback([&] { spdlog::set_level(verbose ? spdlog::level::debug : spdlog::level::info); });

  layerscan::daemon::add_extract_command(app);
  layerscan::daemon::add_calibrate_command(app);
  layerscan::daemon::add_replay_command(app);
  layerscan::daemon::add_sample_command(app);
  layerscan::daemon::add_inject_command(app);
  layerscan::daemon::add_printer_commands(app);
  layerscan::daemon::add_print_commands(app);
  layerscan::daemon::add_proxy_command(app);
  layerscan::daemon::add_serve_command(app);
  layerscan::daemon::add_virtual_camera_command(app);

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& error) {
    return app.exit(error);
  } catch (const layerscan::Error& error) {
    std::cerr << "layerscan: error: " << error.what() << "\n";
    return 1;
  } catch (const std::exception& error) {
    std::cerr << "layerscan: internal error: " << error.what() << "\n";
    return 2;
  }
  return 0;
}
