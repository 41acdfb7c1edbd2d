set(gcode_sources
  src/injector.cc
  src/klipper_blocks.cc
  src/layers.cc
  src/machine_state.cc
  src/parser.cc
  src/scan_budget.cc
  src/scan_plan.cc
  src/stream_layers.cc
  src/sweep.cc
  src/time_estimate.cc
  src/toolpath.cc)
add_library(layerscan_gcode STATIC ${gcode_sources})
add_library(layerscan::gcode ALIAS layerscan_gcode)
target_include_directories(layerscan_gcode PUBLIC include PRIVATE src)
target_link_libraries(layerscan_gcode PUBLIC layerscan::common)
