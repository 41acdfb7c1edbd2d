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

# bench_frame_path times TurboJPEG's grey decode beside the product's decoders, and `layerscan --help`'s start-up.
pkg_check_modules(TURBOJPEG REQUIRED IMPORTED_TARGET libturbojpeg)
target_link_libraries(bench_frame_path PRIVATE PkgConfig::TURBOJPEG)
target_compile_definitions(bench_frame_path PRIVATE LAYERSCAN_BINARY="$<TARGET_FILE:layerscan>")
