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
  src/run_record.cpp
)
add_library(compass::db ALIAS compass_db)
target_include_directories(compass_db PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(compass_db PUBLIC Threads::Threads PRIVATE SQLite::SQLite3 OpenSSL::Crypto nlohmann_json::nlohmann_json
  compass_warnings)


# db/pg: the line-wide PostgreSQL store (schema, migrations, sync, readers). libpq is loaded at
# first use (src/pg/libpq.hpp), so only its headers are needed here and no component that
# links this library gets libpq in its include path or its start-up.
find_path(COMPASS_LIBPQ_INCLUDE_DIR libpq-fe.h PATH_SUFFIXES postgresql REQUIRED)
add_library(compass_db_pg
  src/pg/libpq.cpp
  src/pg/pg_schema.cpp
  src/pg/line_store.cpp
  src/pg/replicator.cpp
)
add_library(compass::db_pg ALIAS compass_db_pg)
target_include_directories(compass_db_pg PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_include_directories(compass_db_pg SYSTEM PRIVATE ${COMPASS_LIBPQ_INCLUDE_DIR})
target_link_libraries(compass_db_pg PUBLIC compass::db Threads::Threads PRIVATE fmt::fmt ${CMAKE_DL_LIBS} compass_warnings)

if(COMPASS_BUILD_BENCHMARKS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/bench/db_benchmark.cpp)
  add_subdirectory(bench)
endif()
