file(GLOB_RECURSE gcode_sources CONFIGURE_DEPENDS src/*.cc)
# An empty placeholder source keeps the target valid while a library has no code yet.
if(NOT gcode_sources)
  set(gcode_sources ${CMAKE_SOURCE_DIR}/common/empty.cc)
endif()
add_library(layerscan_gcode STATIC ${gcode_sources})
add_library(layerscan::gcode ALIAS layerscan_gcode)
target_include_directories(layerscan_gcode PUBLIC include PRIVATE src)
target_link_libraries(layerscan_gcode PUBLIC layerscan::common)
