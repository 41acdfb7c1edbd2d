# Each bench/<name>.cc is a stand-alone program that prints numbers (and JSON with --json).
# The benchmarks read frames with OpenCV's imgcodecs, which the product does not link.
find_package(OpenCV 4 REQUIRED COMPONENTS imgcodecs)
file(GLOB bench_sources CONFIGURE_DEPENDS *.cc)
foreach(src ${bench_sources})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE layerscan::daemon layerscan::sim layerscan_test_support opencv_imgcodecs)
  target_include_directories(${name} PRIVATE ${CMAKE_SOURCE_DIR}/tests/support)
endforeach()
