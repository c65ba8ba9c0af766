# Benchmark programs (print figures; not tests). The store's benchmark depends on db alone, and on
# calib for the forward sensor model that generates its data; never on the app.
add_library(compass_db_generated_store STATIC generated_store.cpp)
target_include_directories(compass_db_generated_store PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(compass_db_generated_store PUBLIC compass::db compass::calib CLI11::CLI11 PRIVATE compass_warnings)

add_executable(db_benchmark db_benchmark.cpp)
target_link_libraries(db_benchmark PRIVATE compass_db_generated_store compass::db compass::calib compass_warnings)
