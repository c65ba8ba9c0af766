#include "compass/db/error.hpp"

namespace compass::db {

const char* to_string(DbErrorKind kind) noexcept {
  switch (kind) {
    case DbErrorKind::sqlite: return "sqlite";
    case DbErrorKind::not_a_database: return "not_a_database";
    case DbErrorKind::foreign_database: return "foreign_database";
    case DbErrorKind::schema_too_new: return "schema_too_new";
    case DbErrorKind::damaged: return "damaged";
    case DbErrorKind::read_only: return "read_only";
    case DbErrorKind::not_found: return "not_found";
    case DbErrorKind::duplicate_position: return "duplicate_position";
    case DbErrorKind::invalid_state: return "invalid_state";
    case DbErrorKind::invalid_argument: return "invalid_argument";
  }
  return "unknown";
}

DbError::DbError(DbErrorKind kind, const std::string& message, int sqlite_code)
    : std::runtime_error(message), kind_(kind), sqlite_code_(sqlite_code) {}

}  // namespace compass::db
