set(inspect_sources
  src/bed_registration.cc
  src/calibration_file.cc
  src/camera_calibration.cc
  src/camera_frame.cc
  src/deviation.cc
  src/frames.cc
  src/height_map.cc
  src/in_situ.cc
  src/job_report.cc
  src/laser_line.cc
  src/layer_inspector.cc
  src/levels.cc
  src/line_filter.cc
  src/model.cc
  src/model_registration.cc
  src/phantom_calibration.cc
  src/z_step_calibration.cc
  src/replay.cc
  src/scanner_profile.cc
  src/triangulation.cc)
add_library(layerscan_inspect STATIC ${inspect_sources})
add_library(layerscan::inspect ALIAS layerscan_inspect)
target_include_directories(layerscan_inspect PUBLIC include PRIVATE src)
target_link_libraries(layerscan_inspect PUBLIC layerscan::common ${LAYERSCAN_OPENCV_LIBS} Eigen3::Eigen
                      PRIVATE CGAL::CGAL Threads::Threads spdlog::spdlog)
target_include_directories(layerscan_inspect PUBLIC ${OpenCV_INCLUDE_DIRS})
# Boost.Graph inside CGAL's mesh slicer trips GCC 12's -Wmaybe-uninitialized (a false positive in library code).
set_source_files_properties(src/model.cc PROPERTIES COMPILE_OPTIONS "-Wno-maybe-uninitialized")
