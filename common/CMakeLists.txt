set(common_sources
  src/atomic_file.cc
  src/check.cc
  src/config.cc
  src/image_codec.cc
  src/image_file.cc
  src/natural_sort.cc
  src/scan_layer.cc
  src/text.cc)
add_library(layerscan_common STATIC ${common_sources})
add_library(layerscan::common ALIAS layerscan_common)
target_include_directories(layerscan_common PUBLIC include PRIVATE src)
target_link_libraries(layerscan_common PUBLIC nlohmann_json::nlohmann_json PRIVATE JPEG::JPEG)
# image_codec.h: cv::Mat in its interface; libpng and libtiff behind it (imgproc for colour conversions).
target_link_libraries(layerscan_common PUBLIC opencv_core PRIVATE opencv_imgproc PNG::PNG TIFF::TIFF)
target_include_directories(layerscan_common PUBLIC ${OpenCV_INCLUDE_DIRS})
# layerscan/common/version.h: kVersion, the version in project(layerscan VERSION ...).
configure_file(version.h.in ${CMAKE_CURRENT_BINARY_DIR}/include/layerscan/common/version.h @ONLY)
target_include_directories(layerscan_common PUBLIC ${CMAKE_CURRENT_BINARY_DIR}/include)
