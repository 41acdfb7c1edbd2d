find_package(Catch2 2 REQUIRED)
# The tests compare with OpenCV's own image codecs; the product does not link them (see the top CMakeLists.txt).
find_package(OpenCV 4 REQUIRED COMPONENTS imgcodecs)
include(Catch)

# One test program per library: tests/<lib>/*_test.cc.
foreach(lib common gcode printer inspect sim daemon)
  file(GLOB ${lib}_tests CONFIGURE_DEPENDS ${lib}/*_test.cc)
  if(${lib}_tests)
    add_executable(${lib}_tests main_test.cc ${${lib}_tests})
    target_link_libraries(${lib}_tests PRIVATE layerscan::${lib} layerscan_test_support Catch2::Catch2 spdlog::spdlog
                                               opencv_imgcodecs)
    if(lib STREQUAL "daemon")
      add_dependencies(${lib}_tests layerscan)
    endif()
    # The link tests run the protocol client against the virtual firmware; the daemon's against the virtual rig.
    if(lib STREQUAL "printer" OR lib STREQUAL "daemon")
      target_link_libraries(${lib}_tests PRIVATE layerscan::sim)
    endif()
    # --warn NoTests: a name ctest cannot pass whole (a ";" splits it) matches no test and fails, instead of passing empty.
    catch_discover_tests(${lib}_tests TEST_PREFIX "${lib}: " EXTRA_ARGS --warn NoTests PROPERTIES TIMEOUT 300)
  endif()
endforeach()
# The camera and service tests talk HTTP themselves.
target_link_libraries(printer_tests PRIVATE PkgConfig::HTTPLIB)
target_link_libraries(daemon_tests PRIVATE PkgConfig::HTTPLIB)
# What layerscan/common/version.h must say.
target_compile_definitions(common_tests PRIVATE LAYERSCAN_PROJECT_VERSION="${PROJECT_VERSION}")

# Interop with a real printer host: Printrun's printcore prints a shared file on `layerscan virtual-printer`
# (exit 77: skipped because ../shared or printrun is absent).
add_test(NAME "printer: printrun interop"
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/printer/printrun_interop.py
                 --layerscan $<TARGET_FILE:layerscan>
                 --gcode ${LAYERSCAN_SHARED_DATA_DIR}/gcode/hexnut_prusa_absE.gcode)
set_tests_properties("printer: printrun interop" PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)

# `layerscan serve` (issue 6): curl as the slicers' OctoPrint uploaders call it, the live page in headless
# Chromium over WebDriver (screenshot: build/serve-page.png), and 100 event subscribers with slow and dropping
# clients (exit 77: skipped because curl, chromium or chromium-driver is absent).
add_test(NAME "daemon: serve OctoPrint-compatible API (curl)"
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/daemon/serve_api_test.sh $<TARGET_FILE:layerscan> ${CMAKE_SOURCE_DIR})
add_test(NAME "daemon: serve web page in headless Chromium"
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/web/browser_test.py --layerscan $<TARGET_FILE:layerscan>
                 --source ${CMAKE_SOURCE_DIR} --screenshot-dir ${CMAKE_BINARY_DIR})
add_test(NAME "daemon: serve 100 event subscribers, slow and dropping clients"
         COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/bench/soak_service.py --layerscan $<TARGET_FILE:layerscan>
                 --source ${CMAKE_SOURCE_DIR} --subscribers 100 --churn 20 --jobs 3 --scan 4 --check --json)
set_tests_properties("daemon: serve OctoPrint-compatible API (curl)" "daemon: serve web page in headless Chromium"
                     "daemon: serve 100 event subscribers, slow and dropping clients"
                     PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)

# Proxy mode with a real host: printcore prints through `layerscan proxy --virtual`, without and with link faults
# between proxy and printer (exit 77: skipped because printrun is absent).
add_test(NAME "printer: proxy interop"
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/printer/proxy_interop.py
                 --layerscan $<TARGET_FILE:layerscan> --config ${CMAKE_SOURCE_DIR}/configs/ender3-virtual.json
                 --gcode ${CMAKE_SOURCE_DIR}/daemon/demo/demo_step.gcode --scan 4 --last-layer 19
                 --faults corrupt_in=0.01,corrupt_out=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=0.5,busy_storm=0.002)
set_tests_properties("printer: proxy interop" PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 180)

# The OctoPrint bridge plugin (issue 6) in a stand-in of OctoPrint: printcore streams the demo part through the
# plugin's hooks to `layerscan virtual-printer`, `layerscan serve --camera` (host mode) scans; plus stand-in-only
# failure cases (exit 77: the real print skipped because printrun is absent).
add_test(NAME "integrations: OctoPrint bridge plugin"
         COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/integrations/octoprint-layerscan/tests/test_bridge.py
                 --layerscan $<TARGET_FILE:layerscan> --source ${CMAKE_SOURCE_DIR} --scan 5)
set_tests_properties("integrations: OctoPrint bridge plugin" PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 120)

# The plugin inside a real OctoPrint (issue 14): runs where an OctoPrint source tree is given at configure time
# (-DLAYERSCAN_OCTOPRINT_TREE=DIR, -DLAYERSCAN_OCTOPRINT_PYLIB=DIR; see real_octoprint.sh), "skipped" otherwise.
set(LAYERSCAN_OCTOPRINT_TREE "" CACHE PATH "An OctoPrint source tree for the real-OctoPrint plugin test")
set(LAYERSCAN_OCTOPRINT_PYLIB "" CACHE PATH "Pure-Python modules OctoPrint needs beyond Debian's packages")
add_test(NAME "integrations: OctoPrint plugin in a real OctoPrint"
         COMMAND bash ${CMAKE_SOURCE_DIR}/integrations/octoprint-layerscan/tests/real_octoprint.sh
                 --octoprint "${LAYERSCAN_OCTOPRINT_TREE}" --pylib "${LAYERSCAN_OCTOPRINT_PYLIB}"
                 --layerscan $<TARGET_FILE:layerscan> --kill-mid-scan)
set_tests_properties("integrations: OctoPrint plugin in a real OctoPrint" PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 900)

# A real Klipper (its AVR firmware under simulavr) and a real Moonraker (issue 19), from trees fetched outside the
# repository (integrations/klipper/README.md). Without them it says "skipped" (CI).
set(LAYERSCAN_KLIPPER_TREES "" CACHE PATH "Folder with the fetched klipper, moonraker, simulavr, ... trees")
if(LAYERSCAN_KLIPPER_TREES)
  set(klipper_trees "${LAYERSCAN_KLIPPER_TREES}")
else()
  set(klipper_trees "${CMAKE_BINARY_DIR}/no-klipper-trees")
endif()
add_test(NAME "integrations: real Klipper and Moonraker (simulavr MCU)"
         # Paced (avrsim's -r): unpaced, the simulated MCU's speed swings with the machine's load and it shuts down
         # with "Timer too close" when the other tests run beside it.
         COMMAND ${CMAKE_COMMAND} -E env LS_KLIPPER_TREES=${klipper_trees} LS_SIMULAVR_RATE=0.08
                 bash ${CMAKE_SOURCE_DIR}/integrations/klipper/setup_stack.sh --check --install-deps)
set_tests_properties("integrations: real Klipper and Moonraker (simulavr MCU)" PROPERTIES SKIP_RETURN_CODE 77
                     TIMEOUT 900 RUN_SERIAL TRUE)
# layerscan as the Moonraker agent on that stack: the demo part's first layers printed with every scheduled hold
# (a parking user PAUSE in place), the same file with its blocks injected (never paused), and with the daemon
# killed mid-block (the watchdog). 15-25 minutes each under simulavr; skipped without the trees.
foreach(mode hold injected kill)
  if(mode STREQUAL "hold")
    set(agent_args)
  else()
    set(agent_args --${mode})
  endif()
  add_test(NAME "integrations: layerscan as Moonraker agent on a real Klipper (${mode})"
           COMMAND ${CMAKE_COMMAND} -E env LS_KLIPPER_TREES=${klipper_trees} LS_SIMULAVR_RATE=0.08
                   /usr/bin/python3 ${CMAKE_SOURCE_DIR}/integrations/klipper/tests/real_klipper_agent.py
                   --layerscan $<TARGET_FILE:layerscan> ${agent_args})
  set_tests_properties("integrations: layerscan as Moonraker agent on a real Klipper (${mode})" PROPERTIES
                       SKIP_RETURN_CODE 77 TIMEOUT 3600 RUN_SERIAL TRUE)
endforeach()
