#include "sqlite_handle.hpp"

#include <cctype>
#include <string>
#include <utility>
#include <vector>

namespace compass::db::detail {

std::string sql_summary(std::string_view sql) {
  std::vector<std::string> words;
  std::string word;
  for (char c : sql) {
    if (std::isspace(static_cast<unsigned char>(c)) || c == '(' || c == ',' || c == ';') {
      if (!word.empty()) words.push_back(std::move(word));
      word.clear();
      if (c == '(' || c == ';') words.emplace_back(1, c);
    } else {
      word.push_back(c);
    }
  }
  if (!word.empty()) words.push_back(std::move(word));
  std::string out;
  if (!words.empty() && (words[0] == "SELECT" || words[0] == "WITH")) {
    out = words[0];
    for (std::size_t k = 1; k + 1 < words.size(); ++k)
      if (words[k] == "FROM") {
        out += " FROM " + words[k + 1];
        break;
      }
  } else {
    for (std::size_t k = 0; k < words.size() && k < 3 && words[k] != "(" && words[k] != ";"; ++k)
      out += (k ? " " : "") + words[k];
  }
  if (out.size() > 60) out = out.substr(0, 57) + "...";
  return out;
}

namespace {

const char* read_only_cause(int code) {
  switch (code) {
    case SQLITE_READONLY_DIRECTORY: return "its directory is not writable";
    case SQLITE_READONLY_ROLLBACK: return "a hot journal left by another program needs rolling back";
    case SQLITE_READONLY_DBMOVED: return "the file was moved or deleted while it was open";
    case SQLITE_READONLY_RECOVERY:
    case SQLITE_READONLY_CANTLOCK:
    case SQLITE_READONLY_CANTINIT: return "its -shm index cannot be written";
    default: return "the file is not writable, or the store was opened read-only";
  }
}

}  // namespace

void throw_sqlite(sqlite3* db, int rc, const std::string& file, std::string_view what,
                  DbErrorKind kind) {
  const int extended = db != nullptr ? sqlite3_extended_errcode(db) : rc;
  const char* msg = db != nullptr ? sqlite3_errmsg(db) : sqlite3_errstr(rc);
  const int code = (extended & 0xff) == (rc & 0xff) ? extended : rc;
  const int primary = code & 0xff;
  if (kind == DbErrorKind::sqlite) {
    if (primary == SQLITE_NOTADB) kind = DbErrorKind::not_a_database;
    if (primary == SQLITE_CORRUPT) kind = DbErrorKind::damaged;
    if (primary == SQLITE_READONLY) kind = DbErrorKind::read_only;
  }
  if (primary == SQLITE_READONLY)
    throw DbError(kind,
                  file + ": the run store is read-only: " + read_only_cause(code) + " (sqlite code " +
                      std::to_string(code) + ")",
                  code);
  throw DbError(kind,
                file + ": " + std::string(what) + ": " + (msg ? msg : "unknown error") +
                    " (sqlite code " + std::to_string(code) + ")",
                code);
}

Connection::Connection(const std::string& file, int flags, const std::string& uri) : file_(file) {
  // NOMUTEX: a connection is only ever used under its owner's lock (RunStore's mutex, or one
  // thread for the opening checks), so SQLite's own per-call mutex would only cost time (a
  // lock and unlock per column read).
  const std::string& target = uri.empty() ? file : uri;
  const int rc =
      sqlite3_open_v2(target.c_str(), &db_, flags | SQLITE_OPEN_EXRESCODE | SQLITE_OPEN_NOMUTEX, nullptr);
  if (rc != SQLITE_OK) {
    std::string msg = db_ ? sqlite3_errmsg(db_) : sqlite3_errstr(rc);
    sqlite3_close_v2(db_);
    db_ = nullptr;
    DbErrorKind kind = DbErrorKind::sqlite;
    if ((rc & 0xff) == SQLITE_NOTADB) kind = DbErrorKind::not_a_database;
    throw DbError(kind, file + ": cannot open: " + msg + " (sqlite code " + std::to_string(rc) + ")",
                  rc);
  }
}

Connection::Connection(Connection&& other) noexcept
    : db_(std::exchange(other.db_, nullptr)), file_(std::move(other.file_)) {}

Connection& Connection::operator=(Connection&& other) noexcept {
  if (this != &other) {
    close();
    db_ = std::exchange(other.db_, nullptr);
    file_ = std::move(other.file_);
  }
  return *this;
}

Connection::~Connection() { close(); }

void Connection::close() noexcept {
  if (db_ != nullptr) {
    sqlite3_close_v2(db_);
    db_ = nullptr;
  }
}

void Connection::exec(const char* sql) const {
  char* err = nullptr;
  const int rc = sqlite3_exec(db_, sql, nullptr, nullptr, &err);
  sqlite3_free(err);
  if (rc != SQLITE_OK) throw_sqlite(db_, rc, file_, "executing " + sql_summary(sql));
}

std::int64_t Connection::query_int(const char* sql) const {
  Statement s(*this, sql, false);
  if (!s.step()) throw DbError(DbErrorKind::sqlite, file_ + ": no result from " + sql_summary(sql));
  return s.column_int(0);
}

Statement::Statement(const Connection& connection, std::string_view sql, bool persistent)
    : db_(connection.get()), file_(&connection.file()) {
  const int rc = sqlite3_prepare_v3(db_, sql.data(), static_cast<int>(sql.size()),
                                    persistent ? SQLITE_PREPARE_PERSISTENT : 0, &stmt_, nullptr);
  if (rc != SQLITE_OK) throw_sqlite(db_, rc, *file_, "preparing " + sql_summary(sql));
}

Statement::Statement(Statement&& other) noexcept
    : stmt_(std::exchange(other.stmt_, nullptr)), db_(other.db_), file_(other.file_) {}

Statement& Statement::operator=(Statement&& other) noexcept {
  if (this != &other) {
    sqlite3_finalize(stmt_);
    stmt_ = std::exchange(other.stmt_, nullptr);
    db_ = other.db_;
    file_ = other.file_;
  }
  return *this;
}

Statement::~Statement() { sqlite3_finalize(stmt_); }

namespace {
void check_bind(int rc, sqlite3* db, const std::string* file) {
  if (rc != SQLITE_OK) throw_sqlite(db, rc, *file, "binding a parameter");
}
}  // namespace

void Statement::bind(int index, double value) {
  check_bind(sqlite3_bind_double(stmt_, index, value), db_, file_);
}
void Statement::bind(int index, std::int64_t value) {
  check_bind(sqlite3_bind_int64(stmt_, index, value), db_, file_);
}
void Statement::bind(int index, std::string_view value) {
  // An empty view may have no data pointer; SQLite would store that as NULL, not ''.
  check_bind(sqlite3_bind_text64(stmt_, index, value.data() ? value.data() : "", value.size(), SQLITE_TRANSIENT,
                                 SQLITE_UTF8),
             db_, file_);
}
void Statement::bind(int index, std::optional<double> value) {
  if (value) bind(index, *value); else bind_null(index);
}
void Statement::bind(int index, std::optional<std::int64_t> value) {
  if (value) bind(index, *value); else bind_null(index);
}
void Statement::bind_null(int index) { check_bind(sqlite3_bind_null(stmt_, index), db_, file_); }
void Statement::bind_blob(int index, const void* data, std::size_t size) {
  check_bind(sqlite3_bind_blob64(stmt_, index, size > 0 ? data : "", size, SQLITE_TRANSIENT), db_, file_);
}

bool Statement::step() {
  const int rc = sqlite3_step(stmt_);
  if (rc == SQLITE_ROW) return true;
  if (rc == SQLITE_DONE) return false;
  throw_sqlite(db_, rc, *file_, "executing " + sql_summary(sqlite3_sql(stmt_)));
}

void Statement::run() {
  while (step()) {
  }
}

void Statement::reset() noexcept {
  sqlite3_reset(stmt_);
  sqlite3_clear_bindings(stmt_);
}

double Statement::column_double(int col) const { return sqlite3_column_double(stmt_, col); }
std::int64_t Statement::column_int(int col) const { return sqlite3_column_int64(stmt_, col); }
std::string Statement::column_text(int col) const {
  const auto* p = reinterpret_cast<const char*>(sqlite3_column_text(stmt_, col));
  const int n = sqlite3_column_bytes(stmt_, col);
  return p ? std::string(p, static_cast<std::size_t>(n)) : std::string();
}
bool Statement::column_is_null(int col) const {
  return sqlite3_column_type(stmt_, col) == SQLITE_NULL;
}
std::optional<double> Statement::column_optional_double(int col) const {
  if (column_is_null(col)) return std::nullopt;
  return column_double(col);
}
std::optional<std::int64_t> Statement::column_optional_int(int col) const {
  if (column_is_null(col)) return std::nullopt;
  return column_int(col);
}
std::optional<std::string> Statement::column_optional_text(int col) const {
  if (column_is_null(col)) return std::nullopt;
  return column_text(col);
}
std::string_view Statement::column_bytes(int col) const {
  const void* p = sqlite3_column_blob(stmt_, col);
  const int n = sqlite3_column_bytes(stmt_, col);
  return p ? std::string_view(static_cast<const char*>(p), static_cast<std::size_t>(n)) : std::string_view();
}

}  // namespace compass::db::detail
