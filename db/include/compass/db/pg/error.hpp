// Errors of the line-wide PostgreSQL store.
//
// Every failure throws PgError: a one-line message naming the line store (never its password)
// and saying what to do; kind() classifies it, sqlstate() carries PostgreSQL's SQLSTATE when
// the server reported one, and retryable() tells a caller that syncs continuously whether to
// back off and try again (the server is unreachable, restarting, or the connection was lost) or
// to stop and report (a foreign or newer database, a store identity clash, a rejected statement).
#pragma once

#include <stdexcept>
#include <string>

namespace compass::db::pg {

enum class PgErrorKind {
  unavailable,       ///< libpq cannot be loaded (the libpq5 package is missing)
  invalid_argument,  ///< a connection string libpq cannot parse, a bad request
  connection,        ///< cannot connect, or the connection was lost: retry later
  authentication,    ///< the server refused the credentials or the database does not exist
  foreign_database,  ///< a database holding other tables and no line store
  schema_too_new,    ///< a line store written by a newer compass-rig
  no_line_store,     ///< a read (report, verify, export) on a database without a line store
  conflict,          ///< a run in the line store differs from the store's run of the same key
  server,            ///< a statement failed (see sqlstate())
};

const char* to_string(PgErrorKind kind) noexcept;

class PgError : public std::runtime_error {
 public:
  PgError(PgErrorKind kind, const std::string& message, std::string sqlstate = {});
  PgErrorKind kind() const noexcept { return kind_; }
  /// Five-character SQLSTATE when the server reported one, else empty.
  const std::string& sqlstate() const noexcept { return sqlstate_; }
  /// True when trying again later may succeed: connection failures, a server shutting down or
  /// starting up, serialization failures and deadlocks, insufficient resources.
  bool retryable() const noexcept;

 private:
  PgErrorKind kind_;
  std::string sqlstate_;
};

}  // namespace compass::db::pg
