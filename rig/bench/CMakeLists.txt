# Benchmark program (prints figures; not a test): `compass-rig replay` over a generated store.
add_executable(replay_benchmark replay_benchmark.cpp)
target_link_libraries(replay_benchmark PRIVATE compass::rig compass_db_generated_store compass_warnings)
# Benchmark program (prints figures; not a test): `compass-rig verify --trust` over a generated
# store of signed certificates.
add_executable(verify_benchmark verify_benchmark.cpp)
target_link_libraries(verify_benchmark PRIVATE compass::rig compass_db_generated_store compass_warnings)
