# The simulator: the virtual Marlin firmware behind a pty, the deposition model, the laser-line optics, the
# virtual scanner head (snapshots, and frame streams for sweeps), the snapshot server for its frames, and the rig
# that wires them for the daemon's demo, `virtual-printer` and `--virtual`. Nothing in the product but those depends on it.
add_library(layerscan_sim STATIC
  src/deposition.cc
  src/laser_scene.cc
  src/snapshot_server.cc
  src/virtual_printer.cc
  src/virtual_rig.cc
  src/virtual_scanner.cc
  src/virtual_stream_camera.cc)
add_library(layerscan::sim ALIAS layerscan_sim)
target_include_directories(layerscan_sim PUBLIC include PRIVATE src)
# The headers expose the profile (common), the firmware's gcode::Machine (gcode), the pty, camera and link options
# (printer), the camera frame (inspect's optics: the simulation renders with the measurement's model) and frames
# (OpenCV).
target_link_libraries(layerscan_sim PUBLIC layerscan::common layerscan::gcode layerscan::printer layerscan::inspect
                      ${LAYERSCAN_OPENCV_LIBS} PRIVATE PkgConfig::HTTPLIB Threads::Threads)
target_include_directories(layerscan_sim PUBLIC ${OpenCV_INCLUDE_DIRS})
