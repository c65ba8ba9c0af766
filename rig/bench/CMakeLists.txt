# Benchmark program (prints figures; not a test): `compass-rig replay` over a generated store.
add_executable(replay_benchmark replay_benchmark.cpp)
target_link_libraries(replay_benchmark PRIVATE compass::rig compass_db_generated_store compass_warnings)

# Benchmark program (prints figures; not a test): `compass-rig verify --trust` over a generated
# store of signed certificates.
add_executable(verify_benchmark verify_benchmark.cpp)
target_link_libraries(verify_benchmark PRIVATE compass::rig compass_db_generated_store compass_warnings)

# Benchmark program: station stores synced into the line-wide PostgreSQL store, and the line view.
add_executable(line_store_benchmark line_store_benchmark.cpp)
target_link_libraries(line_store_benchmark PRIVATE compass::rig compass::db_pg compass_db_generated_store compass_warnings)

# Benchmark program (prints figures; not a test): whole runs on the simulated table against
# their stop-and-go lower bound, in the listed and the optimised visiting order.
add_executable(cycle_time_benchmark cycle_time_benchmark.cpp)
target_link_libraries(cycle_time_benchmark PRIVATE compass::station CLI11::CLI11 nlohmann_json::nlohmann_json fmt::fmt compass_warnings)
target_compile_options(cycle_time_benchmark PRIVATE -Wno-mismatched-new-delete)

# Benchmark program (prints figures; not a test): N simulated stations in one `compass-rig serve`
# against a lone `compass-rig run`: run time per station, samples lost, CPU per station.
add_executable(line_service_benchmark line_service_benchmark.cpp)
target_link_libraries(line_service_benchmark PRIVATE compass::rig compass::drivers compass::db fmt::fmt
                      nlohmann_json::nlohmann_json compass_warnings)
add_dependencies(line_service_benchmark compass-rig)
target_compile_definitions(line_service_benchmark PRIVATE COMPASS_RIG_EXE="$<TARGET_FILE:compass-rig>")
