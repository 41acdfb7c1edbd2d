# Each bench/<name>.cc is a stand-alone program that prints numbers (and JSON with --json).
file(GLOB bench_sources CONFIGURE_DEPENDS *.cc)
foreach(src ${bench_sources})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE layerscan::daemon layerscan::sim layerscan_test_support)
  target_include_directories(${name} PRIVATE ${CMAKE_SOURCE_DIR}/tests/support)
endforeach()
