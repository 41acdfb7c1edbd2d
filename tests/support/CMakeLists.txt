file(GLOB support_sources CONFIGURE_DEPENDS *.cc)
add_library(layerscan_test_support STATIC ${support_sources})
target_include_directories(layerscan_test_support PUBLIC .)
target_link_libraries(layerscan_test_support PUBLIC layerscan::inspect layerscan::common PRIVATE layerscan::gcode)
# The stripe renderer round-trips frames through OpenCV's JPEG codec (tests only; the product does not link it).
find_package(OpenCV 4 REQUIRED COMPONENTS imgcodecs)
target_link_libraries(layerscan_test_support PRIVATE opencv_imgcodecs)
target_compile_definitions(layerscan_test_support PUBLIC
  LAYERSCAN_SHARED_DATA_DIR="${LAYERSCAN_SHARED_DATA_DIR}"
  LAYERSCAN_SOURCE_DIR="${CMAKE_SOURCE_DIR}"
  LAYERSCAN_BINARY_PATH="$<TARGET_FILE:layerscan>")
