# One GoogleTest executable per component; ctest runs them all (tests are discovered).
include(GoogleTest)

function(compass_add_test name)
  cmake_parse_arguments(T "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${T_SOURCES})
  target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gtest_main compass_warnings)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
endfunction()

compass_add_test(test_calib
  SOURCES
    calib/attitude_test.cpp
    calib/accel_test.cpp
    calib/calibration_test.cpp
    calib/ellipsoid_test.cpp
    calib/heading_test.cpp
    calib/sensor_model_test.cpp
    calib/cia_test.cpp
    calib/cia_joint_test.cpp
    calib/heading_bound_test.cpp
    calib/reference_fit_test.cpp
  LIBS compass::calib)

compass_add_test(test_db
  SOURCES
    db/run_store_test.cpp
    db/open_refusal_test.cpp
    db/crash_test.cpp
    db/record_writer_test.cpp
    db/read_only_test.cpp
    db/signing_test.cpp
    db/store_identity_test.cpp
  LIBS compass::db SQLite::SQLite3 nlohmann_json::nlohmann_json)
# The migration tests make stores of earlier versions with the store's own (private) migrations.
target_include_directories(test_db PRIVATE ${PROJECT_SOURCE_DIR}/db/src)
# The crash test SIGKILLs this writer process at random moments.
add_executable(test_db_writer db/db_writer_main.cpp)
target_link_libraries(test_db_writer PRIVATE compass::db compass_warnings)
add_dependencies(test_db test_db_writer)
target_compile_definitions(test_db PRIVATE COMPASS_DB_WRITER="$<TARGET_FILE:test_db_writer>")
# export and replay end to end (through run_cli, on a store recorded from calib's forward model).
compass_add_test(test_db_cli
  SOURCES
    db/export_replay_test.cpp
    db/report_test.cpp
    db/report_content_test.cpp
  LIBS compass::rig compass::db compass::calib SQLite::SQLite3 nlohmann_json::nlohmann_json fmt::fmt
       tomlplusplus::tomlplusplus)
target_include_directories(test_db_cli PRIVATE ${PROJECT_SOURCE_DIR}/rig/src)

compass_add_test(test_drivers_compass
  SOURCES
    drivers/compass_protocol_test.cpp
    drivers/compass_serial_test.cpp
    drivers/compass_roundtrip_test.cpp
  LIBS compass::drivers)

compass_add_test(test_drivers_modbus
  SOURCES
    drivers/register_codec_test.cpp
    drivers/modbus_turntable_test.cpp
    drivers/sim_rig_test.cpp
    drivers/sim_modbus_server_test.cpp
    drivers/modbus_rtu_test.cpp
  LIBS compass::drivers PkgConfig::libmodbus util)

# `compass-rig calibrate` and its file formats (samples CSV, Calibration JSON), through run_cli().
# Output targets, stdout errors and stored text: also the compass-rig binary as a child process.
compass_add_test(test_rig_cli
  SOURCES
    rig/calibrate_cli_test.cpp
    rig/verify_cli_test.cpp
    rig/output_target_test.cpp
    rig/stored_text_test.cpp
    rig/signing_cli_test.cpp
  LIBS compass::rig nlohmann_json::nlohmann_json fmt::fmt SQLite::SQLite3)
target_include_directories(test_rig_cli PRIVATE ${PROJECT_SOURCE_DIR}/rig/src ${PROJECT_SOURCE_DIR}/tests)
add_dependencies(test_rig_cli compass-rig)
target_compile_definitions(test_rig_cli PRIVATE COMPASS_RIG_EXE="$<TARGET_FILE:compass-rig>")

# The simulator's config file and `compass-rig sim` as a process.
compass_add_test(test_rig_sim
  SOURCES
    rig/sim_config_test.cpp
  LIBS compass::rig compass::drivers nlohmann_json::nlohmann_json)
target_include_directories(test_rig_sim PRIVATE ${PROJECT_SOURCE_DIR}/rig/src)
add_dependencies(test_rig_sim compass-rig)
target_compile_definitions(test_rig_sim PRIVATE COMPASS_RIG_EXE="$<TARGET_FILE:compass-rig>")

# The station controller: configuration, and whole runs on the simulated rig (in-process and
# the compass-rig binary as a child process, killed and resumed).
compass_add_test(test_rig
  SOURCES
    rig/config_test.cpp
    rig/station_e2e_test.cpp
    rig/cli_process_test.cpp
    rig/station_lock_test.cpp
    rig/config_paths_test.cpp
    rig/example_config_test.cpp
    rig/station_engine_test.cpp
    rig/signed_run_test.cpp
    rig/visit_order_test.cpp
    rig/encoder_track_test.cpp
    rig/sweep_run_test.cpp
    rig/latency_estimate_test.cpp
    rig/terminal_output_test.cpp
  LIBS compass::rig compass::drivers compass::db fmt::fmt nlohmann_json::nlohmann_json SQLite::SQLite3
       PkgConfig::libmodbus util)
target_include_directories(test_rig PRIVATE ${PROJECT_SOURCE_DIR}/rig/src ${PROJECT_SOURCE_DIR}/tests/rig
                           ${PROJECT_SOURCE_DIR}/tests)
add_dependencies(test_rig compass-rig)
target_compile_definitions(test_rig PRIVATE COMPASS_RIG_BINARY="$<TARGET_FILE:compass-rig>"
                           COMPASS_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

# The line service (serve): its HTTP API against simulated stations, through a real client.
compass_add_test(test_line_service
  SOURCES rig/line_service_test.cpp
  LIBS compass::rig compass::drivers compass::db fmt::fmt nlohmann_json::nlohmann_json SQLite::SQLite3
       PkgConfig::libmodbus)
target_include_directories(test_line_service PRIVATE ${PROJECT_SOURCE_DIR}/rig/src ${PROJECT_SOURCE_DIR}/tests/rig
                           ${PROJECT_SOURCE_DIR}/tests)

# The operator panel in a real browser: Debian's chromium headless, driven over the DevTools
# protocol by a small Beast websocket client (tests/rig/devtools_client.hpp); skipped, saying
# why, without chromium. COMPASS_PANEL_SCREENSHOTS=<dir> also writes the docs' screenshots.
compass_add_test(test_panel_browser
  SOURCES rig/panel_browser_test.cpp
  LIBS compass::rig compass::drivers compass::db fmt::fmt nlohmann_json::nlohmann_json SQLite::SQLite3
       PkgConfig::libmodbus)
target_include_directories(test_panel_browser PRIVATE ${PROJECT_SOURCE_DIR}/rig/src ${PROJECT_SOURCE_DIR}/tests/rig
                           ${PROJECT_SOURCE_DIR}/tests)

# The station image installs setup.sh's runtime list only: every shared library the binary
# loads must come from it (skipped without dpkg). The sanitizer and the fully dynamic builds
# load more, by design.
if(COMPASS_STATIC_DEPS AND NOT COMPASS_SANITIZE)
  add_test(NAME runtime_packages_provide_every_shared_library
           COMMAND bash ${PROJECT_SOURCE_DIR}/scripts/check-runtime-deps.sh $<TARGET_FILE:compass-rig>)
  set_tests_properties(runtime_packages_provide_every_shared_library PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 60)
endif()

# The fuzz targets over their seed corpus (tests/fuzz; the libFuzzer build is scripts/fuzz.sh).
add_subdirectory(fuzz)

# The line-wide PostgreSQL store: sync, the line view, verify and export against a real
# throwaway PostgreSQL server that the tests start themselves (tests/db/pg/pg_server.hpp), and
# the compass-rig binary killed during a sync. The tests talk to the server with libpq directly.
pkg_check_modules(libpq_tests REQUIRED IMPORTED_TARGET libpq)
add_executable(test_db_pg db/pg/sync_test.cpp db/pg/kill_test.cpp db/pg/line_view_test.cpp)
target_link_libraries(test_db_pg PRIVATE compass::db_pg compass::rig compass::db compass::calib PkgConfig::libpq_tests
                      SQLite::SQLite3 fmt::fmt nlohmann_json::nlohmann_json GTest::gtest GTest::gtest_main compass_warnings)
# One ctest entry per suite, not per test: a process starts one server for all of its tests,
# and the line view's station stores are recorded and synced once per suite (about 45 s in all
# on 2 cores). Without PostgreSQL's server binaries every test skips, saying why.
foreach(suite LineSync LineSyncKill LineView)
  add_test(NAME test_db_pg.${suite} COMMAND test_db_pg --gtest_filter=${suite}.*)
  set_tests_properties(test_db_pg.${suite} PROPERTIES TIMEOUT 600
                       SKIP_REGULAR_EXPRESSION "no PostgreSQL server binaries|no 'postgres' user")
endforeach()
target_include_directories(test_db_pg PRIVATE ${PROJECT_SOURCE_DIR}/tests/db ${PROJECT_SOURCE_DIR}/rig/src)
add_dependencies(test_db_pg compass-rig)
target_compile_definitions(test_db_pg PRIVATE COMPASS_RIG_EXE="$<TARGET_FILE:compass-rig>")

# The line service's continuous sync ([line] pg) against a real throwaway PostgreSQL server
# (tests/db/pg/pg_server.hpp): simulated stations through the HTTP API, the server stopped and
# restarted, one that never answers.
compass_add_test(test_line_sync
  SOURCES rig/line_sync_test.cpp
  LIBS compass::rig compass::db_pg compass::drivers compass::db fmt::fmt nlohmann_json::nlohmann_json
       SQLite::SQLite3 PkgConfig::libmodbus PkgConfig::libpq_tests)
target_include_directories(test_line_sync PRIVATE ${PROJECT_SOURCE_DIR}/rig/src ${PROJECT_SOURCE_DIR}/tests/rig
                           ${PROJECT_SOURCE_DIR}/tests ${PROJECT_SOURCE_DIR}/tests/db)

# The fault matrix (tests/rig/fault_matrix_test.cpp, docs/fault-matrix.md): every fault of the
# simulators at several moments of a run, the compass-rig binary against an in-process rig.
# One test of a few minutes, labelled so that it can be run alone: ctest -L fault-matrix.
add_executable(test_fault_matrix rig/fault_matrix_test.cpp)
target_link_libraries(test_fault_matrix PRIVATE compass::rig compass::drivers compass::db fmt::fmt PkgConfig::libmodbus
                      GTest::gtest GTest::gtest_main compass_warnings)
target_include_directories(test_fault_matrix PRIVATE ${PROJECT_SOURCE_DIR}/tests/rig)
add_dependencies(test_fault_matrix compass-rig)
target_compile_definitions(test_fault_matrix PRIVATE COMPASS_RIG_BINARY="$<TARGET_FILE:compass-rig>")
add_test(NAME fault_matrix COMMAND test_fault_matrix)
set_tests_properties(fault_matrix PROPERTIES LABELS fault-matrix TIMEOUT 900)

# The bad-input catalogue (docs/bad-input.md): every bad input run against the built binary,
# each message compared with the page and required to be one line (skipped without sqlite3).
add_test(NAME bad_input_catalogue
         COMMAND bash ${PROJECT_SOURCE_DIR}/scripts/bad-input-catalogue.sh --check --binary $<TARGET_FILE:compass-rig>)
set_tests_properties(bad_input_catalogue PROPERTIES LABELS bad-input SKIP_RETURN_CODE 77 TIMEOUT 300)
