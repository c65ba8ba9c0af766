# db: the run store. Owns the SQLite schema and every SQL statement; <sqlite3.h> stays private.
add_library(compass_db
  src/error.cpp
  src/sqlite_handle.cpp
  src/schema.cpp
  src/names.cpp
  src/open_checks.cpp
  src/create_store.cpp
  src/run_store.cpp
  src/transaction.cpp
  src/writers.cpp
  src/readers.cpp
  src/canonical_samples.cpp
  src/signing.cpp
  src/certificate_payload.cpp
  src/record_writer.cpp
)
add_library(compass::db ALIAS compass_db)
target_include_directories(compass_db PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(compass_db PUBLIC Threads::Threads PRIVATE SQLite::SQLite3 OpenSSL::Crypto compass_warnings)

if(COMPASS_BUILD_BENCHMARKS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/bench/db_benchmark.cpp)
  add_subdirectory(bench)
endif()
