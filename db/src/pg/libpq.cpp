// libpq loaded at first use, and the RAII layer over it: see libpq.hpp.
#include "libpq.hpp"

#include <dlfcn.h>

#include <bit>
#include <cstring>
#include <mutex>

#include <fmt/format.h>

#include "compass/db/error.hpp"

namespace compass::db::pg {

const char* to_string(PgErrorKind kind) noexcept {
  switch (kind) {
    case PgErrorKind::unavailable: return "unavailable";
    case PgErrorKind::invalid_argument: return "invalid_argument";
    case PgErrorKind::connection: return "connection";
    case PgErrorKind::authentication: return "authentication";
    case PgErrorKind::foreign_database: return "foreign_database";
    case PgErrorKind::schema_too_new: return "schema_too_new";
    case PgErrorKind::no_line_store: return "no_line_store";
    case PgErrorKind::conflict: return "conflict";
    case PgErrorKind::server: return "server";
  }
  return "unknown";
}

PgError::PgError(PgErrorKind kind, const std::string& message, std::string sqlstate)
    : std::runtime_error(db::printable_one_line(message)), kind_(kind), sqlstate_(std::move(sqlstate)) {}

bool PgError::retryable() const noexcept {
  if (kind_ == PgErrorKind::connection) return true;
  if (kind_ != PgErrorKind::server || sqlstate_.size() != 5) return false;
  const std::string cls = sqlstate_.substr(0, 2);
  // 08 connection exception, 53 insufficient resources, 57P01-57P03 shutdown / crash /
  // cannot connect now, 40001 serialization failure, 40P01 deadlock, 55P03 lock not available.
  return cls == "08" || cls == "53" || sqlstate_ == "57P01" || sqlstate_ == "57P02" || sqlstate_ == "57P03" ||
         sqlstate_ == "40001" || sqlstate_ == "40P01" || sqlstate_ == "55P03";
}

namespace detail {

namespace {

void no_notices(void*, const char*) {}

}  // namespace

const Libpq& libpq() {
  static Libpq lib;
  static std::string error;
  static std::once_flag once;
  std::call_once(once, [] {
    void* handle = ::dlopen("libpq.so.5", RTLD_NOW | RTLD_LOCAL);
    if (handle == nullptr) {
      const char* why = ::dlerror();
      error = fmt::format("cannot load libpq, PostgreSQL's client library ({}); install the libpq5 package",
                          why ? why : "not found");
      return;
    }
#define COMPASS_PQ_LOAD(name)                                                                \
  lib.name = reinterpret_cast<decltype(&::name)>(::dlsym(handle, #name));                     \
  if (lib.name == nullptr && error.empty()) error = "libpq.so.5 has no " #name " (too old a libpq)";
    COMPASS_PQ_FUNCTIONS(COMPASS_PQ_LOAD)
#undef COMPASS_PQ_LOAD
  });
  if (!error.empty()) throw PgError(PgErrorKind::unavailable, error);
  return lib;
}

std::string one_line(std::string_view message) {
  std::string out;
  bool space = false;
  for (char c : message) {
    if (c == '\n' || c == '\r' || c == '\t') {
      space = true;
      continue;
    }
    if (space && !out.empty()) out.push_back(' ');
    space = false;
    out.push_back(c);
  }
  while (!out.empty() && out.back() == ' ') out.pop_back();
  return out;
}

std::string sql_summary(std::string_view sql) {
  std::string out;
  int words = 0;
  bool in_word = false;
  for (char c : sql) {
    const bool blank = c == ' ' || c == '\n' || c == '\t' || c == '(';
    if (blank) {
      if (in_word && ++words == 3) break;
      in_word = false;
      continue;
    }
    if (!in_word && !out.empty()) out.push_back(' ');
    in_word = true;
    out.push_back(c);
  }
  return out;
}

// ---- Params ----

Params& Params::text(std::string_view v) {
  values_.emplace_back(std::string(v));
  lengths_.push_back(static_cast<int>(v.size()));
  formats_.push_back(0);
  return *this;
}
Params& Params::integer(std::int64_t v) { return text(std::to_string(v)); }
Params& Params::real(double v) { return text(fmt::format("{}", v)); }
Params& Params::null() {
  values_.emplace_back(std::nullopt);
  lengths_.push_back(0);
  formats_.push_back(0);
  return *this;
}
Params& Params::binary(std::string_view bytes) {
  values_.emplace_back(std::string(bytes));
  lengths_.push_back(static_cast<int>(bytes.size()));
  formats_.push_back(1);
  return *this;
}
const char* const* Params::values() const {
  pointers_.clear();
  for (const auto& v : values_) pointers_.push_back(v ? v->data() : nullptr);
  return pointers_.data();
}

// ---- Result ----

Result& Result::operator=(Result&& o) noexcept {
  if (this != &o) {
    if (r_) libpq().PQclear(r_);
    r_ = o.r_;
    o.r_ = nullptr;
  }
  return *this;
}
Result::~Result() {
  if (r_) libpq().PQclear(r_);
}
int Result::rows() const { return libpq().PQntuples(r_); }
bool Result::is_null(int row, int col) const { return libpq().PQgetisnull(r_, row, col) == 1; }
std::string_view Result::bytes(int row, int col) const {
  return {libpq().PQgetvalue(r_, row, col), static_cast<std::size_t>(libpq().PQgetlength(r_, row, col))};
}
std::int64_t Result::integer(int row, int col) const { return std::strtoll(libpq().PQgetvalue(r_, row, col), nullptr, 10); }
double Result::real(int row, int col) const { return std::strtod(libpq().PQgetvalue(r_, row, col), nullptr); }
std::optional<std::string> Result::optional_text(int row, int col) const {
  if (is_null(row, col)) return std::nullopt;
  return text(row, col);
}
std::optional<std::int64_t> Result::optional_integer(int row, int col) const {
  if (is_null(row, col)) return std::nullopt;
  return integer(row, col);
}
std::optional<double> Result::optional_real(int row, int col) const {
  if (is_null(row, col)) return std::nullopt;
  return real(row, col);
}
namespace {
template <typename T>
T big_endian(const char* p) {
  T v;
  std::memcpy(&v, p, sizeof v);
  if constexpr (std::endian::native == std::endian::little) {
    auto* b = reinterpret_cast<unsigned char*>(&v);
    for (std::size_t i = 0; i < sizeof v / 2; ++i) std::swap(b[i], b[sizeof v - 1 - i]);
  }
  return v;
}
}  // namespace
std::int64_t Result::binary_int64(int row, int col) const { return big_endian<std::int64_t>(libpq().PQgetvalue(r_, row, col)); }
std::int32_t Result::binary_int32(int row, int col) const { return big_endian<std::int32_t>(libpq().PQgetvalue(r_, row, col)); }
double Result::binary_real(int row, int col) const {
  return std::bit_cast<double>(big_endian<std::uint64_t>(libpq().PQgetvalue(r_, row, col)));
}

// ---- Connection ----

namespace {

/// "line store DB on HOST:PORT" from what libpq would connect to (no password).
std::string name_of(const std::string& conninfo) {
  const Libpq& pq = libpq();
  char* err = nullptr;
  PQconninfoOption* options = pq.PQconninfoParse(conninfo.c_str(), &err);
  if (options == nullptr) {
    std::string why = err ? one_line(err) : "cannot parse it";
    if (err) pq.PQfreemem(err);
    throw PgError(PgErrorKind::invalid_argument, "invalid PostgreSQL connection string: " + why);
  }
  std::string db, host, port, user;
  for (PQconninfoOption* o = options; o->keyword != nullptr; ++o) {
    if (o->val == nullptr) continue;
    if (std::strcmp(o->keyword, "dbname") == 0) db = o->val;
    if (std::strcmp(o->keyword, "host") == 0) host = o->val;
    if (std::strcmp(o->keyword, "port") == 0) port = o->val;
    if (std::strcmp(o->keyword, "user") == 0) user = o->val;
  }
  pq.PQconninfoFree(options);
  if (db.empty()) db = user.empty() ? "(default)" : user;
  if (host.empty()) host = "the local socket";
  return fmt::format("line store {} on {}{}", db, host, port.empty() ? "" : ":" + port);
}

bool is_authentication_failure(const std::string& message) {
  for (const char* what : {"password authentication failed", "authentication failed", "no pg_hba.conf entry",
                           "does not exist", "password is required", "permission denied"})
    if (message.find(what) != std::string::npos) return true;
  return false;
}

}  // namespace

Connection::Connection(const std::string& conninfo) {
  const Libpq& pq = libpq();
  name_ = name_of(conninfo);
  c_ = pq.PQconnectdb(conninfo.c_str());
  if (c_ == nullptr) throw PgError(PgErrorKind::connection, name_ + ": cannot connect (out of memory)");
  if (pq.PQstatus(c_) != CONNECTION_OK) {
    const std::string why = one_line(pq.PQerrorMessage(c_));
    pq.PQfinish(c_);
    c_ = nullptr;
    throw PgError(is_authentication_failure(why) ? PgErrorKind::authentication : PgErrorKind::connection,
                  name_ + ": cannot connect: " + why);
  }
  pq.PQsetNoticeProcessor(c_, no_notices, nullptr);
}

Connection::Connection(Connection&& o) noexcept
    : c_(o.c_), name_(std::move(o.name_)), prepared_(std::move(o.prepared_)) {
  o.c_ = nullptr;
}
Connection& Connection::operator=(Connection&& o) noexcept {
  if (this != &o) {
    if (c_) libpq().PQfinish(c_);
    c_ = o.c_;
    name_ = std::move(o.name_);
    prepared_ = std::move(o.prepared_);
    o.c_ = nullptr;
  }
  return *this;
}
Connection::~Connection() {
  if (c_) libpq().PQfinish(c_);
}

void throw_result(PGconn* c, PGresult* r, const std::string& name, const char* sql) {
  const Libpq& pq = libpq();
  std::string state;
  std::string message;
  if (r != nullptr) {
    if (const char* s = pq.PQresultErrorField(r, PG_DIAG_SQLSTATE)) state = s;
    if (const char* m = pq.PQresultErrorField(r, PG_DIAG_MESSAGE_PRIMARY)) message = m;
    if (message.empty()) message = one_line(pq.PQresultErrorMessage(r));
    pq.PQclear(r);
  }
  if (message.empty()) message = one_line(pq.PQerrorMessage(c));
  // The server gives every error it reports an SQLSTATE; one without is libpq's own: the
  // connection failed under it (a write to a closed socket may leave PQstatus() OK).
  const bool lost = pq.PQstatus(c) != CONNECTION_OK || state.empty() || state.compare(0, 2, "08") == 0;
  throw PgError(lost ? PgErrorKind::connection : PgErrorKind::server,
                fmt::format("{}: {}{}: {}", name, lost ? "connection lost while executing " : "executing ",
                            sql_summary(sql), one_line(message)),
                state);
}

Result Connection::check(PGresult* r, const char* sql) {
  const auto status = r ? libpq().PQresultStatus(r) : PGRES_FATAL_ERROR;
  if (status == PGRES_COMMAND_OK || status == PGRES_TUPLES_OK || status == PGRES_COPY_IN) return Result(r);
  throw_result(c_, r, name_, sql);
}

Result Connection::exec(const char* sql) { return check(libpq().PQexec(c_, sql), sql); }

Result Connection::query(const char* sql, const Params& p) {
  return check(libpq().PQexecParams(c_, sql, p.size(), nullptr, p.values(), p.lengths(), p.formats(), 0), sql);
}

Result Connection::query_binary(const char* sql, const Params& p) {
  return check(libpq().PQexecParams(c_, sql, p.size(), nullptr, p.values(), p.lengths(), p.formats(), 1), sql);
}

Result Connection::prepared(const char* name, const char* sql, const Params& p) {
  const Libpq& pq = libpq();
  bool known = false;
  for (const auto& n : prepared_) known = known || n == name;
  if (!known) {
    check(pq.PQprepare(c_, name, sql, p.size(), nullptr), sql);
    prepared_.emplace_back(name);
  }
  return check(pq.PQexecPrepared(c_, name, p.size(), p.values(), p.lengths(), p.formats(), 0), sql);
}

std::vector<Result> Connection::pipeline(const std::vector<Statement>& statements) {
  const Libpq& pq = libpq();
  const char* const first_sql = statements.empty() ? "" : statements.front().sql;
  if (pq.PQenterPipelineMode(c_) != 1) throw_result(c_, nullptr, name_, first_sql);
  struct Sent {
    const char* sql;
    const char* prepares;  ///< the name a PQsendPrepare defines, else null
  };
  std::vector<Sent> sent;
  std::vector<std::string> preparing;
  bool ok = true;
  for (const Statement& st : statements) {
    const Params& p = *st.params;
    if (st.name != nullptr) {
      bool known = false;
      for (const auto& n : prepared_) known = known || n == st.name;
      for (const auto& n : preparing) known = known || n == st.name;
      if (!known) {
        ok = pq.PQsendPrepare(c_, st.name, st.sql, p.size(), nullptr) == 1;
        if (!ok) break;
        preparing.emplace_back(st.name);
        sent.push_back({st.sql, st.name});
      }
      ok = pq.PQsendQueryPrepared(c_, st.name, p.size(), p.values(), p.lengths(), p.formats(), 0) == 1;
    } else {
      ok = pq.PQsendQueryParams(c_, st.sql, p.size(), nullptr, p.values(), p.lengths(), p.formats(), 0) == 1;
    }
    if (!ok) break;
    sent.push_back({st.sql, nullptr});
  }
  if (ok) ok = pq.PQpipelineSync(c_) == 1;
  if (!ok) {
    (void)pq.PQexitPipelineMode(c_);
    throw_result(c_, nullptr, name_, first_sql);
  }
  std::vector<Result> out;
  PGresult* failure = nullptr;
  const char* failed_sql = nullptr;
  bool lost = false;
  for (const Sent& s : sent) {
    PGresult* r = pq.PQgetResult(c_);
    if (r == nullptr) {
      lost = true;
      failed_sql = s.sql;
      break;
    }
    if (PGresult* end = pq.PQgetResult(c_)) pq.PQclear(end);  // the NULL that ends each command's results
    const auto status = pq.PQresultStatus(r);
    if (failure == nullptr && (status == PGRES_COMMAND_OK || status == PGRES_TUPLES_OK)) {
      if (s.prepares != nullptr) {
        prepared_.emplace_back(s.prepares);
        pq.PQclear(r);
      } else {
        out.emplace_back(r);
      }
    } else if (failure == nullptr) {
      failure = r;
      failed_sql = s.sql;
    } else {
      pq.PQclear(r);  // aborted after the failure
    }
  }
  if (!lost) {
    PGresult* sync = pq.PQgetResult(c_);  // PGRES_PIPELINE_SYNC
    if (sync == nullptr) lost = true; else pq.PQclear(sync);
    if (!lost && pq.PQexitPipelineMode(c_) != 1) lost = true;
  }
  if (failure != nullptr) throw_result(c_, failure, name_, failed_sql);
  if (lost) throw_result(c_, nullptr, name_, failed_sql ? failed_sql : first_sql);
  return out;
}

void Connection::copy_in(const char* copy_sql, std::string_view data) {
  const Libpq& pq = libpq();
  PGresult* r = pq.PQexec(c_, copy_sql);
  if (r == nullptr || pq.PQresultStatus(r) != PGRES_COPY_IN) throw_result(c_, r, name_, copy_sql);
  pq.PQclear(r);
  constexpr std::size_t kChunk = 1 << 18;
  for (std::size_t at = 0; at < data.size(); at += kChunk) {
    const std::size_t n = std::min(kChunk, data.size() - at);
    if (pq.PQputCopyData(c_, data.data() + at, static_cast<int>(n)) != 1) throw_result(c_, nullptr, name_, copy_sql);
  }
  if (pq.PQputCopyEnd(c_, nullptr) != 1) throw_result(c_, nullptr, name_, copy_sql);
  PGresult* end = pq.PQgetResult(c_);
  const bool ok = end != nullptr && pq.PQresultStatus(end) == PGRES_COMMAND_OK;
  if (!ok) {
    // Drain whatever else the command returns before reporting.
    while (PGresult* more = pq.PQgetResult(c_)) pq.PQclear(more);
    throw_result(c_, end, name_, copy_sql);
  }
  pq.PQclear(end);
  while (PGresult* more = pq.PQgetResult(c_)) pq.PQclear(more);
}

bool Connection::in_transaction() const {
  const auto s = libpq().PQtransactionStatus(c_);
  return s == PQTRANS_INTRANS || s == PQTRANS_INERROR || s == PQTRANS_ACTIVE;
}

void Connection::rollback_quietly() noexcept {
  try {
    if (c_ == nullptr || libpq().PQstatus(c_) != CONNECTION_OK || !in_transaction()) return;
    PGresult* r = libpq().PQexec(c_, "ROLLBACK");
    if (r) libpq().PQclear(r);
  } catch (...) {
  }
}

}  // namespace detail
}  // namespace compass::db::pg
