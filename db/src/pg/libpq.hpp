// libpq behind a thin RAII layer, private to db/: the library loaded at first use, a
// connection, results, parameters, binary COPY in, and libpq's errors as PgError.
//
// libpq is loaded with dlopen("libpq.so.5") when the first connection is made rather than
// linked: linked, it brings 23 shared objects (Kerberos, LDAP, GnuTLS, OpenSSL...) into every
// start of compass-rig, whose start-up is kept to a few milliseconds (docs/cli-packaging.md).
// Values always travel as parameters (PQexecParams / PQexecPrepared) or COPY data, never in
// the SQL text.
#pragma once

#include <libpq-fe.h>

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "compass/db/pg/error.hpp"

namespace compass::db::pg::detail {

#define COMPASS_PQ_FUNCTIONS(X)                                                                              \
  X(PQconnectdb) X(PQfinish) X(PQstatus) X(PQerrorMessage) X(PQexec) X(PQexecParams) X(PQprepare)            \
  X(PQexecPrepared) X(PQresultStatus) X(PQresultErrorField) X(PQresultErrorMessage) X(PQclear) X(PQntuples)  \
  X(PQnfields) X(PQgetvalue) X(PQgetisnull) X(PQgetlength) X(PQputCopyData) X(PQputCopyEnd) X(PQgetResult)  \
  X(PQsetNoticeProcessor) X(PQdb) X(PQhost) X(PQport) X(PQtransactionStatus) X(PQconninfoParse)             \
  X(PQconninfoFree) X(PQlibVersion) X(PQfreemem) X(PQenterPipelineMode) X(PQexitPipelineMode)                \
  X(PQpipelineSync) X(PQsendPrepare) X(PQsendQueryPrepared) X(PQsendQueryParams)

/// The libpq functions this project calls.
struct Libpq {
#define COMPASS_PQ_MEMBER(name) decltype(&::name) name = nullptr;
  COMPASS_PQ_FUNCTIONS(COMPASS_PQ_MEMBER)
#undef COMPASS_PQ_MEMBER
};

/// libpq, loaded once; PgError(unavailable) if it cannot be.
const Libpq& libpq();

/// Text of `message` on one line: libpq's multi-line messages joined, trailing space dropped.
std::string one_line(std::string_view message);

/// Parameters of one statement, in text format except binary ones (bytea).
class Params {
 public:
  Params& text(std::string_view v);
  Params& integer(std::int64_t v);
  Params& real(double v);  ///< the shortest text that reads back to the same double
  Params& null();
  Params& optional_text(const std::optional<std::string>& v) { return v ? text(*v) : null(); }
  Params& optional_integer(const std::optional<std::int64_t>& v) { return v ? integer(*v) : null(); }
  Params& optional_real(const std::optional<double>& v) { return v ? real(*v) : null(); }
  Params& binary(std::string_view bytes);
  Params& optional_binary(const std::optional<std::string>& v) { return v ? binary(*v) : null(); }

  int size() const { return static_cast<int>(values_.size()); }
  /// Pointers for libpq, valid while this object lives and is not changed.
  const char* const* values() const;
  const int* lengths() const { return lengths_.data(); }
  const int* formats() const { return formats_.data(); }

 private:
  std::vector<std::optional<std::string>> values_;
  std::vector<int> lengths_, formats_;
  mutable std::vector<const char*> pointers_;
};

class Result {
 public:
  Result() = default;
  explicit Result(PGresult* r) : r_(r) {}
  Result(Result&& o) noexcept : r_(o.r_) { o.r_ = nullptr; }
  Result& operator=(Result&& o) noexcept;
  Result(const Result&) = delete;
  Result& operator=(const Result&) = delete;
  ~Result();

  PGresult* get() const { return r_; }
  int rows() const;
  bool is_null(int row, int col) const;
  std::string_view bytes(int row, int col) const;  ///< the value as sent (text, or binary)
  std::string text(int row, int col) const { return std::string(bytes(row, col)); }
  std::int64_t integer(int row, int col) const;       ///< text format
  double real(int row, int col) const;                ///< text format
  std::optional<std::string> optional_text(int row, int col) const;
  std::optional<std::int64_t> optional_integer(int row, int col) const;
  std::optional<double> optional_real(int row, int col) const;
  // Binary-format columns (Connection::query_binary): big-endian network order.
  std::int64_t binary_int64(int row, int col) const;
  std::int32_t binary_int32(int row, int col) const;
  double binary_real(int row, int col) const;

 private:
  PGresult* r_ = nullptr;
};

class Connection {
 public:
  /// Connects; PgError(invalid_argument / connection / authentication) naming the server.
  explicit Connection(const std::string& conninfo);
  Connection(Connection&&) noexcept;
  Connection& operator=(Connection&&) noexcept;
  Connection(const Connection&) = delete;
  Connection& operator=(const Connection&) = delete;
  ~Connection();

  /// "line store DB on HOST:PORT".
  const std::string& name() const { return name_; }
  PGconn* get() const { return c_; }

  /// Runs a statement without parameters (one or more, e.g. a migration).
  Result exec(const char* sql);
  /// Runs a statement with parameters ($1, $2, ...), text results.
  Result query(const char* sql, const Params& params);
  /// The same with binary results (exact doubles without parsing).
  Result query_binary(const char* sql, const Params& params);
  /// A named prepared statement (prepared on first use on this connection), text results.
  Result prepared(const char* name, const char* sql, const Params& params);
  /// One statement of a pipeline: a named prepared statement (prepared on first use), or with
  /// a null `name` an unnamed one (BEGIN, COMMIT).
  struct Statement {
    const char* name;
    const char* sql;
    const Params* params;
  };
  /// Sends every statement in one round trip (libpq's pipeline mode) and returns their results
  /// in order. The first failure throws as its statement alone would; the server runs none of
  /// the statements after it (they are aborted up to the pipeline's end).
  std::vector<Result> pipeline(const std::vector<Statement>& statements);
  /// COPY ... FROM STDIN with `data` (the whole COPY stream).
  void copy_in(const char* copy_sql, std::string_view data);

  /// ROLLBACK if a transaction is open; never throws (the connection may be gone).
  void rollback_quietly() noexcept;
  bool in_transaction() const;

 private:
  Result check(PGresult* r, const char* sql);
  PGconn* c_ = nullptr;
  std::string name_;
  std::vector<std::string> prepared_;
};

/// PgError of a failed result (kind from its SQLSTATE) or of the connection.
[[noreturn]] void throw_result(PGconn* c, PGresult* r, const std::string& name, const char* sql);

/// "INSERT INTO runs", "COPY samples": the first words of a statement for messages.
std::string sql_summary(std::string_view sql);

}  // namespace compass::db::pg::detail
