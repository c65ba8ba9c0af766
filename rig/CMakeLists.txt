# rig: the station controller and the command-line app; the only component that knows all others.
#
# compass_station: the station engine (src/station/, headers in include/compass/rig/station/),
# run_station() and the demo station, and what they record and report with: the station
# configuration, the db <-> calib records, calibration files, the HTML report, the claims.
# compass_rig: the command-line app on top of it (CLI11 stays here).

# Software version (configure time) and git revision (every build), recorded with every run.
configure_file(src/version.hpp.in ${CMAKE_CURRENT_BINARY_DIR}/generated/compass/rig/version.hpp @ONLY)
set(COMPASS_GIT_REVISION_CPP ${CMAKE_CURRENT_BINARY_DIR}/generated/git_revision.cpp)
add_custom_target(compass_git_revision
  COMMAND ${CMAKE_COMMAND} -DSOURCE_DIR=${PROJECT_SOURCE_DIR} -DOUT=${COMPASS_GIT_REVISION_CPP}
          -P ${PROJECT_SOURCE_DIR}/cmake/git_revision.cmake
  BYPRODUCTS ${COMPASS_GIT_REVISION_CPP}
  COMMENT "git revision"
  VERBATIM)

add_library(compass_station
  # --- station engine (one piece per file, see include/compass/rig/station/) ---
  src/station/backoff.cpp
  src/station/run_errors.cpp
  src/station/recorder.cpp
  src/station/run_log.cpp
  src/station/table_link.cpp
  src/station/unit_link.cpp
  src/station/heartbeat.cpp
  src/station/run_ledger.cpp
  src/station/position_runner.cpp
  src/station/visit_order.cpp
  src/station/encoder_track.cpp
  src/station/sweep_runner.cpp
  src/station/latency_estimate.cpp
  src/station/certification.cpp
  src/station/certificate_signing.cpp
  src/station/unit_serial.cpp
  src/station/run_summary.cpp
  src/station/engine.cpp
  # --- end station engine ---
  # --- one run in one process, the demo station, output ---
  src/station.cpp
  src/station_lock.cpp
  src/demo.cpp
  src/run_output.cpp
  # --- the line service: N stations, the HTTP API and the operator panel ---
  src/serve/line_config.cpp
  src/serve/line_service.cpp
  src/serve/line_sync.cpp
  src/serve/panel.cpp
  # --- configuration ---
  src/config/toml_reader.cpp
  src/config/station_config.cpp
  # --- records, files and reports shared with the commands ---
  src/calibration_io.cpp
  src/records.cpp
  src/report.cpp
  src/report_charts.cpp
  src/report_sections.cpp
  src/certificate_check.cpp
  src/line_figures.cpp
  ${COMPASS_GIT_REVISION_CPP}
)
add_library(compass::station ALIAS compass_station)
add_dependencies(compass_station compass_git_revision)
target_include_directories(compass_station
  PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include ${CMAKE_CURRENT_BINARY_DIR}/generated
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(compass_station
  PUBLIC compass::calib compass::drivers compass::db nlohmann_json::nlohmann_json
  PRIVATE compass::db_pg tomlplusplus::tomlplusplus fmt::fmt compass_warnings)
# g++ 12 takes Boost.Asio's awaitable frame allocator (its own operator new/delete pair) for a
# mismatched pair in coroutines with large frames, as under ASan (see the top-level file).
target_compile_options(compass_station PRIVATE -Wno-mismatched-new-delete)

add_library(compass_rig
  src/cli/commands.cpp
  src/cli/calibrate_command.cpp
  src/cli/sim_command.cpp
  src/sim_config.cpp
  src/cli/run_command.cpp
  src/cli/demo_command.cpp
  src/cli/ports_command.cpp
  src/cli/replay_command.cpp
  src/cli/export_command.cpp
  src/cli/verify_command.cpp
  src/cli/report_command.cpp
  src/cli/keygen_command.cpp
  src/cli/sync_command.cpp
  src/cli/serve_command.cpp
)
add_library(compass::rig ALIAS compass_rig)
target_include_directories(compass_rig
  PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(compass_rig
  PUBLIC compass::station CLI11::CLI11
  PRIVATE compass::db_pg tomlplusplus::tomlplusplus nlohmann_json::nlohmann_json fmt::fmt compass_warnings)

add_executable(compass-rig app/main.cpp)
target_link_libraries(compass-rig PRIVATE compass::rig compass_warnings)
if(COMPASS_STATIC_DEPS AND NOT COMPASS_SANITIZE)
  # The C++ runtime linked in: no libstdc++.so / libgcc_s.so to map and bind at every start.
  # Only the executable: no shared library in it is C++ (libmodbus is C), so there is one runtime.
  target_link_options(compass-rig PRIVATE -static-libstdc++ -static-libgcc)
endif()

if(COMPASS_BUILD_BENCHMARKS AND TARGET compass_db_generated_store)
  add_subdirectory(bench)
endif()
