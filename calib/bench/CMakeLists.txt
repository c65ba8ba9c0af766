# Benchmark programs: they print figures, they are not tests.
add_executable(calib_benchmark calib_benchmark.cpp)
target_link_libraries(calib_benchmark PRIVATE compass::calib compass_warnings)
