# The printer link: serial ports and ptys, the Marlin protocol, the host link, cameras. The simulator is in sim/.
add_library(layerscan_printer STATIC
  src/camera.cc
  src/host_link.cc
  src/marlin_client.cc
  src/marlin_line.cc
  src/marlin_reply.cc
  src/mjpeg_stream_camera.cc
  src/moonraker_client.cc
  src/serial_port.cc
  src/v4l2_camera.cc)
add_library(layerscan::printer ALIAS layerscan_printer)
target_include_directories(layerscan_printer PUBLIC include PRIVATE src)
target_link_libraries(layerscan_printer PUBLIC layerscan::common layerscan::gcode ${LAYERSCAN_OPENCV_LIBS} Eigen3::Eigen
                      PRIVATE PkgConfig::SERIALPORT Threads::Threads)
target_include_directories(layerscan_printer PUBLIC ${OpenCV_INCLUDE_DIRS})
# The protocol client logs resends, stalls and firmware errors with the line they concern.
target_link_libraries(layerscan_printer PRIVATE spdlog::spdlog)
# Cameras: HTTP snapshot and MJPEG stream sources.
target_link_libraries(layerscan_printer PRIVATE PkgConfig::HTTPLIB)
