// Thin RAII over the SQLite C API, private to db/: a connection, prepared statements, and the
// translation of SQLite result codes into DbError with the database file in the message.
#pragma once

#include <sqlite3.h>

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>

#include "compass/db/error.hpp"

namespace compass::db::detail {

/// Throws DbError(kind) "<file>: <what>: <sqlite message> (sqlite code N)"; a read-only
/// failure (SQLITE_READONLY and its extended codes) becomes DbError(read_only) "<file>: the run
/// store is read-only: <cause> (sqlite code N)", without the statement.
[[noreturn]] void throw_sqlite(sqlite3* db, int rc, const std::string& file, std::string_view what,
                               DbErrorKind kind = DbErrorKind::sqlite);

/// A short one-line name of a statement for messages ("INSERT INTO positions", "SELECT FROM
/// runs"), never the whole text.
std::string sql_summary(std::string_view sql);

class Connection {
 public:
  Connection() = default;
  /// sqlite3_open_v2 with `flags`; throws on failure (the handle is closed again). `uri`, when
  /// given, is what is opened (a file: URI with parameters, with SQLITE_OPEN_URI in `flags`);
  /// `file` names the store in messages either way.
  Connection(const std::string& file, int flags, const std::string& uri = {});
  Connection(Connection&& other) noexcept;
  Connection& operator=(Connection&& other) noexcept;
  Connection(const Connection&) = delete;
  Connection& operator=(const Connection&) = delete;
  ~Connection();

  sqlite3* get() const noexcept { return db_; }
  const std::string& file() const noexcept { return file_; }
  /// Runs one or more statements without results; throws on failure.
  void exec(const char* sql) const;
  /// Runs a statement returning a single integer (PRAGMA user_version, COUNT(*), ...).
  std::int64_t query_int(const char* sql) const;
  void close() noexcept;

 private:
  sqlite3* db_ = nullptr;
  std::string file_;
};

/// A prepared statement; reset() after each use keeps it ready for the next.
class Statement {
 public:
  Statement() = default;
  Statement(const Connection& connection, std::string_view sql, bool persistent);
  Statement(Statement&& other) noexcept;
  Statement& operator=(Statement&& other) noexcept;
  Statement(const Statement&) = delete;
  Statement& operator=(const Statement&) = delete;
  ~Statement();

  void bind(int index, double value);
  void bind(int index, std::int64_t value);
  void bind(int index, int value) { bind(index, static_cast<std::int64_t>(value)); }
  void bind(int index, std::string_view value);
  void bind(int index, const char* value) { bind(index, std::string_view(value)); }
  void bind(int index, const std::string& value) { bind(index, std::string_view(value)); }
  void bind(int index, std::optional<double> value);
  void bind(int index, std::optional<std::int64_t> value);
  void bind_null(int index);
  void bind_blob(int index, const void* data, std::size_t size);

  /// Steps once: true if a row is available, false when done. Errors throw; the extended
  /// result code is kept in the exception.
  bool step();
  /// Steps a statement that returns no rows.
  void run();
  void reset() noexcept;

  double column_double(int col) const;
  std::int64_t column_int(int col) const;
  std::string column_text(int col) const;
  bool column_is_null(int col) const;
  std::optional<double> column_optional_double(int col) const;
  std::optional<std::int64_t> column_optional_int(int col) const;
  std::optional<std::string> column_optional_text(int col) const;
  /// The column's bytes, without conversion (a BLOB's bytes; NULL gives an empty view). Valid
  /// until the next step or reset.
  std::string_view column_bytes(int col) const;

 private:
  sqlite3_stmt* stmt_ = nullptr;
  sqlite3* db_ = nullptr;
  const std::string* file_ = nullptr;
};

/// Resets a statement on scope exit (bindings are rebound on each use).
class StatementUse {
 public:
  explicit StatementUse(Statement& s) : s_(s) {}
  ~StatementUse() { s_.reset(); }
  StatementUse(const StatementUse&) = delete;
  StatementUse& operator=(const StatementUse&) = delete;
  Statement* operator->() { return &s_; }
  Statement& operator*() { return s_; }

 private:
  Statement& s_;
};

}  // namespace compass::db::detail
