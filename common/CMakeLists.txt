file(GLOB_RECURSE common_sources CONFIGURE_DEPENDS src/*.cc)
# An empty placeholder source keeps the target valid while a library has no code yet.
if(NOT common_sources)
  set(common_sources ${CMAKE_SOURCE_DIR}/common/empty.cc)
endif()
add_library(layerscan_common STATIC ${common_sources})
add_library(layerscan::common ALIAS layerscan_common)
target_include_directories(layerscan_common PUBLIC include PRIVATE src)
target_link_libraries(layerscan_common PUBLIC nlohmann_json::nlohmann_json)
