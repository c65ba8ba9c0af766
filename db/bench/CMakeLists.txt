# Benchmark program (prints figures; not a test): durable inserts and replay throughput.
add_executable(db_benchmark db_benchmark.cpp)
target_link_libraries(db_benchmark PRIVATE compass::db compass::calib compass::rig compass_warnings)
