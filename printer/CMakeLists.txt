file(GLOB_RECURSE printer_sources CONFIGURE_DEPENDS src/*.cc)
add_library(layerscan_printer STATIC ${printer_sources})
add_library(layerscan::printer ALIAS layerscan_printer)
target_include_directories(layerscan_printer PUBLIC include PRIVATE src)
target_link_libraries(layerscan_printer PUBLIC layerscan::common layerscan::gcode ${OpenCV_LIBS} Eigen3::Eigen
                      PRIVATE PkgConfig::SERIALPORT Threads::Threads)
target_include_directories(layerscan_printer PUBLIC ${OpenCV_INCLUDE_DIRS})
# The protocol client logs resends, stalls and firmware errors with the line they concern.
target_link_libraries(layerscan_printer PRIVATE spdlog::spdlog)
# Cameras: HTTP snapshot sources and the virtual printer's snapshot endpoint.
target_link_libraries(layerscan_printer PRIVATE PkgConfig::HTTPLIB)
