// The run store over SQLite: open-time checks that refuse foreign, damaged or newer files
// without writing to them, the durable write path (WAL, synchronous=FULL, one transaction per
// call), and the readers used by export, replay, report and verify.
#include "compass/db/run_store.hpp"

#include <algorithm>
#include <array>
#include <cctype>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <fstream>
#include <mutex>
#include <optional>
#include <unordered_map>

#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include "canonical_samples.hpp"
#include "schema.hpp"
#include "sqlite_handle.hpp"

namespace compass::db {

namespace fs = std::filesystem;
using detail::Connection;
using detail::Statement;
using detail::StatementUse;

// ---------------------------------------------------------------- names

namespace {

template <typename E, std::size_t N>
E from_name(std::string_view name, const std::array<E, N>& values, const char* what) {
  for (E v : values)
    if (name == to_string(v)) return v;
  throw DbError(DbErrorKind::invalid_argument,
                std::string("unknown ") + what + " '" + std::string(name) + "' in the run store");
}

constexpr std::array kRunStates{RunState::running, RunState::interrupted, RunState::completed,
                                RunState::failed, RunState::aborted};
constexpr std::array kPhases{Phase::calibration, Phase::verification};
constexpr std::array kSources{Source::run, Source::replay};
constexpr std::array kLevels{EventLevel::debug, EventLevel::info, EventLevel::warning,
                             EventLevel::error};
constexpr std::array kVerdicts{Verdict::pass, Verdict::fail};

}  // namespace

const char* to_string(RunState s) noexcept {
  switch (s) {
    case RunState::running: return "running";
    case RunState::interrupted: return "interrupted";
    case RunState::completed: return "completed";
    case RunState::failed: return "failed";
    case RunState::aborted: return "aborted";
  }
  return "unknown";
}
const char* to_string(Phase p) noexcept {
  return p == Phase::calibration ? "calibration" : "verification";
}
const char* to_string(Source s) noexcept { return s == Source::run ? "run" : "replay"; }
const char* to_string(EventLevel l) noexcept {
  switch (l) {
    case EventLevel::debug: return "debug";
    case EventLevel::info: return "info";
    case EventLevel::warning: return "warning";
    case EventLevel::error: return "error";
  }
  return "unknown";
}
const char* to_string(Verdict v) noexcept { return v == Verdict::pass ? "pass" : "fail"; }

RunState run_state_from_string(std::string_view n) { return from_name(n, kRunStates, "run state"); }
Phase phase_from_string(std::string_view n) { return from_name(n, kPhases, "phase"); }
Source source_from_string(std::string_view n) { return from_name(n, kSources, "source"); }
EventLevel event_level_from_string(std::string_view n) { return from_name(n, kLevels, "event level"); }
Verdict verdict_from_string(std::string_view n) { return from_name(n, kVerdicts, "verdict"); }

std::int64_t now_utc_ms() {
  using namespace std::chrono;
  return duration_cast<milliseconds>(system_clock::now().time_since_epoch()).count();
}

// ---------------------------------------------------------------- implementation state

namespace {

/// Identity and last change of a file: whether anything wrote it between two looks.
struct FileStamp {
  bool exists = false;
  std::uint64_t device = 0, inode = 0, size = 0;
  std::int64_t mtime_ns = 0, ctime_ns = 0;
  bool operator==(const FileStamp&) const = default;
};

FileStamp stamp_of(const std::string& path) {
  struct stat st {};
  if (::stat(path.c_str(), &st) != 0) return {};
  const auto ns = [](const timespec& t) { return std::int64_t{t.tv_sec} * 1'000'000'000 + t.tv_nsec; };
  return {true, st.st_dev, st.st_ino, static_cast<std::uint64_t>(st.st_size), ns(st.st_mtim), ns(st.st_ctim)};
}

}  // namespace

struct RunStore::Impl {
  Connection conn;
  fs::path path;
  bool read_only = false;
  int schema_version = 0;
  mutable std::recursive_mutex mutex;
  int depth = 0;  // open Transaction objects
  std::unordered_map<std::string_view, Statement> cache;
  // Savepoint statements of each nesting level n (named spN), prepared once: a group commit
  // opens one per position, and parsing them each time cost a quarter of a small position.
  struct Savepoint {
    Statement open, release, rollback_to;
  };
  std::vector<std::unique_ptr<Savepoint>> savepoints;  // [n - 1]

  Savepoint& savepoint(std::int64_t level) {
    while (savepoints.size() < static_cast<std::size_t>(level)) {
      const std::string name = "sp" + std::to_string(savepoints.size() + 1);
      savepoints.push_back(std::make_unique<Savepoint>(Savepoint{Statement(conn, "SAVEPOINT " + name, true),
                                                                 Statement(conn, "RELEASE " + name, true),
                                                                 Statement(conn, "ROLLBACK TO " + name, true)}));
    }
    return *savepoints[static_cast<std::size_t>(level - 1)];
  }
  void run(Statement& s) {
    StatementUse use(s);
    use->run();
  }

  /// Cached prepared statement for a SQL literal of this file (the key is the literal itself).
  Statement& stmt(std::string_view sql) {
    auto it = cache.find(sql);
    if (it == cache.end()) it = cache.emplace(sql, Statement(conn, sql, true)).first;
    return it->second;
  }
  const std::string& file() const { return conn.file(); }

  /// Set when `conn` reads the file as immutable (no locks): what the file was when opened.
  std::optional<FileStamp> immutable_stamp;
  /// A connection for reading the store at `file`: see reader_access().
  void open_reading(const std::string& file);
  /// An immutable connection takes no locks, so a writer with more rights than this process
  /// (one that can write the directory) could checkpoint into the file under it: a read that
  /// overlapped such a change is not returned.
  void check_unchanged() const {
    if (immutable_stamp && stamp_of(file()) != *immutable_stamp)
      throw DbError(DbErrorKind::sqlite, file() + ": the run store was changed by another process while it was read "
                                                  "without locks (its directory is not writable here); read it again");
  }
  /// Runs a reader under the store's lock; see check_unchanged().
  template <typename F>
  auto read(F&& f) -> decltype(f()) {
    std::lock_guard lock(mutex);
    auto result = f();
    check_unchanged();
    return result;
  }

  void require_writable() const {
    if (read_only)
      throw DbError(DbErrorKind::read_only, file() + ": the run store was opened read-only");
  }
};

RunStore::RunStore(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
RunStore::RunStore(RunStore&&) noexcept = default;
RunStore& RunStore::operator=(RunStore&&) noexcept = default;
RunStore::~RunStore() {
  if (impl_) {  // finalize statements before the connection closes
    impl_->cache.clear();
    impl_->savepoints.clear();
  }
}

const fs::path& RunStore::path() const noexcept { return impl_->path; }
int RunStore::schema_version() const { return impl_->schema_version; }

// ---------------------------------------------------------------- transactions

Transaction::Transaction(RunStore& store) : store_(store) {
  auto& impl = *store_.impl_;
  impl.mutex.lock();
  try {
    impl.require_writable();
    if (impl.depth == 0) {
      impl.run(impl.stmt("BEGIN IMMEDIATE"));
      outermost_ = true;
    } else {
      savepoint_ = impl.depth;
      impl.run(impl.savepoint(savepoint_).open);
    }
  } catch (...) {
    impl.mutex.unlock();
    throw;
  }
  ++impl.depth;
}

void Transaction::commit() {
  auto& impl = *store_.impl_;
  if (done_) throw DbError(DbErrorKind::invalid_state, impl.file() + ": transaction committed twice");
  if (outermost_) {
    impl.run(impl.stmt("COMMIT"));
  } else {
    impl.run(impl.savepoint(savepoint_).release);
  }
  done_ = true;
}

Transaction::~Transaction() {
  auto& impl = *store_.impl_;
  if (!done_) {
    sqlite3* db = impl.conn.get();
    if (!sqlite3_get_autocommit(db)) {  // SQLite may already have rolled back (e.g. on I/O error)
      if (outermost_) {
        sqlite3_exec(db, "ROLLBACK", nullptr, nullptr, nullptr);
      } else {
        const std::string sp = "sp" + std::to_string(savepoint_);
        sqlite3_exec(db, ("ROLLBACK TO " + sp + "; RELEASE " + sp).c_str(), nullptr, nullptr, nullptr);
      }
    }
  }
  --impl.depth;
  impl.mutex.unlock();
}

// ---------------------------------------------------------------- opening

namespace {

constexpr std::uintmax_t kQuickCheckMaxBytes = 256ull * 1024 * 1024;
const std::string kRefuse = "; refusing to open it as a run store (the file was not modified)";

std::uint32_t be32(const unsigned char* p) {
  return (std::uint32_t{p[0]} << 24) | (std::uint32_t{p[1]} << 16) | (std::uint32_t{p[2]} << 8) | p[3];
}

std::string errno_text(int err) { return std::error_code(err, std::generic_category()).message(); }

void configure(const Connection& c, bool writable) {
  sqlite3_busy_timeout(c.get(), 5000);
  c.exec("PRAGMA foreign_keys = ON");
  if (writable) {
    c.exec("PRAGMA journal_mode = WAL");
    c.exec("PRAGMA synchronous = FULL");
  }
}

bool nonempty_file(const fs::path& p) {
  std::error_code ec;
  return fs::exists(p, ec) && fs::file_size(p, ec) > 0;
}

fs::path directory_of(const fs::path& path) { return path.has_parent_path() ? path.parent_path() : fs::path("."); }

/// 0 if this process may write `path` (effective ids, read-only mounts included), else errno.
int write_access_error(const fs::path& path) {
  return ::faccessat(AT_FDCWD, path.c_str(), W_OK, AT_EACCESS) == 0 ? 0 : errno;
}

/// The store file and the companions SQLite keeps beside it, at one moment.
struct OnDisk {
  FileStamp main, wal, shm, journal;
  bool wal_pending() const { return wal.exists && wal.size > 0; }  ///< committed frames not yet in the file
  bool journal_hot() const { return journal.exists && journal.size > 0; }
  bool operator==(const OnDisk&) const = default;
};

OnDisk on_disk(const std::string& file) {
  return {stamp_of(file), stamp_of(file + "-wal"), stamp_of(file + "-shm"), stamp_of(file + "-journal")};
}

/// How a read-only connection reaches the file.
enum class ReadAccess {
  /// An ordinary read-only SQLite connection: takes its locks and reads the WAL through the
  /// -shm index, so it sees what concurrent writers commit; SQLite creates -wal and -shm if
  /// they are missing, and a read-only connection leaves them behind.
  shared,
  /// immutable=1: the main file alone, without locks; creates nothing. Exact only while the
  /// WAL holds nothing and nothing writes the file.
  immutable,
};

std::string file_uri(const std::string& file) {
  static constexpr char kHex[] = "0123456789ABCDEF";
  std::string uri = "file:";
  for (unsigned char c : fs::absolute(file).string()) {
    if (std::isalnum(c) || c == '/' || c == '-' || c == '.' || c == '_' || c == '~') {
      uri.push_back(static_cast<char>(c));
    } else {
      uri += '%';
      uri.push_back(kHex[c >> 4]);
      uri.push_back(kHex[c & 0xF]);
    }
  }
  return uri;
}

Connection read_connection(const std::string& file, ReadAccess access) {
  if (access == ReadAccess::shared) return Connection(file, SQLITE_OPEN_READONLY);
  return Connection(file, SQLITE_OPEN_READONLY | SQLITE_OPEN_URI, file_uri(file) + "?immutable=1");
}

[[noreturn]] void throw_unreadable_wal(const std::string& file) {
  throw DbError(DbErrorKind::read_only,
                file + ": cannot read the run store here: its write-ahead log " + file +
                    "-wal holds transactions not yet in the file, " + file +
                    "-shm is missing and the directory is not writable; copy the store with its -wal "
                    "to a writable directory (or open it once where it can be written)");
}

/// Access for a reader that must see every committed transaction while writers may be at work:
/// shared wherever SQLite can do that here; immutable only where nothing can be missed that
/// way (no WAL content) and SQLite could not open the file otherwise (the directory is not
/// writable, so it cannot create -wal or -shm).
ReadAccess reader_access(const std::string& file, const OnDisk& d) {
  if (write_access_error(directory_of(file)) == 0) return ReadAccess::shared;
  if (d.wal.exists && d.shm.exists) return ReadAccess::shared;  // opened read-only; a writer may use them
  if (d.wal_pending()) throw_unreadable_wal(file);            // immutable would miss transactions
  if (d.journal_hot()) return ReadAccess::shared;             // refused: only a writer can roll it back
  return ReadAccess::immutable;
}

/// Access for the open-time checks, which must leave a refused file exactly as they found it,
/// with no -wal or -shm made beside it: immutable whenever the main file is all there is
/// (inspect() then makes sure nothing wrote it meanwhile), shared otherwise (the companions
/// are already there, or a hot journal must be reported).
ReadAccess inspection_access(const std::string& file, const OnDisk& d) {
  if (d.wal_pending() || (d.wal.exists && d.shm.exists) || d.journal_hot()) {
    if (d.wal_pending() && !d.shm.exists && write_access_error(directory_of(file)) != 0) throw_unreadable_wal(file);
    return ReadAccess::shared;
  }
  return ReadAccess::immutable;
}

/// What the first page says about the database, read without SQLite.
struct Header {
  std::int32_t application_id = 0;
  std::int32_t user_version = 0;
  bool empty_schema = false;  ///< sqlite_master holds nothing (page 1 is an empty table leaf)
};

/// Header-level checks on raw bytes: nothing has opened the file through SQLite yet.
/// `wal_pending`: a non-empty -wal file lies beside it, whose frames SQLite will read first.
Header check_header(const std::string& file, std::uintmax_t size, bool wal_pending) {
  unsigned char header[108] = {};
  {
    errno = 0;
    std::ifstream in(file, std::ios::binary);
    if (!in) {
      const int err = errno;
      throw DbError(err == EACCES ? DbErrorKind::read_only : DbErrorKind::sqlite,
                    file + ": cannot read the file" + (err ? " (" + errno_text(err) + ")" : std::string()));
    }
    in.read(reinterpret_cast<char*>(header), sizeof header);
    if (size < 100 || in.gcount() < 100)
      throw DbError(DbErrorKind::not_a_database,
                    file + ": not an SQLite database (only " + std::to_string(size) + " bytes)" + kRefuse);
  }
  if (std::memcmp(header, "SQLite format 3\0", 16) != 0)
    throw DbError(DbErrorKind::not_a_database, file + ": not an SQLite database" + kRefuse);
  std::uint32_t page_size = (std::uint32_t{header[16]} << 8) | header[17];
  if (page_size == 1) page_size = 65536;
  if (page_size < 512 || (page_size & (page_size - 1)) != 0)
    throw DbError(DbErrorKind::damaged, file + ": damaged SQLite header (page size " +
                                            std::to_string(page_size) + ")" + kRefuse);
  const std::uint32_t change_counter = be32(header + 24);
  const std::uint32_t page_count = be32(header + 28);
  const std::uint32_t valid_for = be32(header + 92);
  // A file shorter than its header says is truncated, unless a WAL is pending: a checkpoint
  // writes page 1 (with the new page count) before the pages that extend the file, so a crash
  // during one leaves exactly that, and SQLite recovers it from the WAL. inspect() then checks
  // the recovered content.
  if (size % page_size != 0 ||
      (!wal_pending && valid_for == change_counter && std::uintmax_t{page_count} * page_size > size))
    throw DbError(DbErrorKind::damaged,
                  file + ": damaged or truncated SQLite file (" + std::to_string(size) +
                      " bytes, header says " + std::to_string(std::uintmax_t{page_count} * page_size) +
                      ")" + kRefuse);
  Header h;
  h.user_version = static_cast<std::int32_t>(be32(header + 60));
  h.application_id = static_cast<std::int32_t>(be32(header + 68));
  h.empty_schema = header[100] == 0x0D && header[103] == 0 && header[104] == 0;
  return h;
}

[[noreturn]] void throw_foreign(const std::string& file, std::int32_t app_id) {
  throw DbError(DbErrorKind::foreign_database,
                file + ": an SQLite database of another application (application_id " + std::to_string(app_id) +
                    ", not compass-rig's " + std::to_string(kApplicationId) + ")" + kRefuse);
}

[[noreturn]] void throw_too_new(const std::string& file, int version) {
  throw DbError(DbErrorKind::schema_too_new,
                file + ": run store schema version " + std::to_string(version) +
                    " is newer than this compass-rig supports (" + std::to_string(kSchemaVersion) +
                    "); use a newer compass-rig" + kRefuse);
}

/// The identity refusals decided on the header alone, before SQLite reads anything (and so
/// before it could make -wal or -shm files): valid while no WAL is pending, since the WAL may
/// hold a newer first page.
void check_identity(const std::string& file, const Header& h) {
  if (h.application_id != kApplicationId) {
    if (h.application_id == 0 && h.user_version == 0 && h.empty_schema) return;  // blank: adopted
    throw_foreign(file, h.application_id);
  }
  if (h.user_version > kSchemaVersion) throw_too_new(file, h.user_version);
}

struct Inspection {
  int user_version = 0;
  bool empty = false;  // an SQLite file without tables, application_id or version: treat as new
};

/// The read-only checks through SQLite on one connection; throws the refusal for anything but
/// a run store of a version this build can handle.
Inspection inspect_through(const std::string& file, std::uintmax_t size, ReadAccess access) {
  Inspection result;
  try {
    Connection ro = read_connection(file, access);
    sqlite3_busy_timeout(ro.get(), 5000);
    const auto app_id = static_cast<std::int32_t>(ro.query_int("PRAGMA application_id"));
    result.user_version = static_cast<int>(ro.query_int("PRAGMA user_version"));
    const auto objects = ro.query_int("SELECT count(*) FROM sqlite_master");
    if (app_id != kApplicationId) {
      if (app_id == 0 && result.user_version == 0 && objects == 0) {
        result.empty = true;
        return result;
      }
      throw_foreign(file, app_id);
    }
    if (result.user_version > kSchemaVersion) throw_too_new(file, result.user_version);
    if (result.user_version >= 1) {
      for (const auto& table : detail::required_tables()) {
        Statement s(ro, "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?1", false);
        s.bind(1, table);
        if (!s.step() || s.column_int(0) != 1)
          throw DbError(DbErrorKind::damaged, file + ": damaged run store (table '" + table + "' is missing)" + kRefuse);
      }
    }
    if (size <= kQuickCheckMaxBytes) {
      Statement s(ro, "PRAGMA quick_check(5)", false);
      std::string problems;
      while (s.step()) {
        const std::string line = s.column_text(0);
        if (line != "ok") problems += (problems.empty() ? "" : "; ") + line;
      }
      if (!problems.empty())
        throw DbError(DbErrorKind::damaged, file + ": damaged run store (" + problems + ")" + kRefuse);
    }
  } catch (const DbError& e) {
    const int code = e.sqlite_code();
    if (code == SQLITE_READONLY_ROLLBACK)
      throw DbError(DbErrorKind::damaged,
                    file + ": another program left an unfinished transaction in it (hot journal " + file +
                        "-journal) that only a writer can roll back" + kRefuse,
                    code);
    const int primary = code & 0xff;
    if (code != 0 && (primary == SQLITE_NOTADB || primary == SQLITE_CORRUPT))
      throw DbError(DbErrorKind::damaged, std::string(e.what()) + kRefuse, code);
    throw;
  }
  return result;
}

/// Read-only inspection through SQLite. Done on an immutable connection when the main file is
/// all there is, so that nothing is created beside a file that is refused; since that
/// connection takes no locks, the result counts only if nothing changed the files meanwhile
/// (a writer that started during the checks), else the checks run again.
Inspection inspect(const std::string& file, std::uintmax_t size) {
  constexpr int kImmutableAttempts = 3;
  for (int attempt = 0;; ++attempt) {
    const OnDisk before = on_disk(file);
    const ReadAccess access = attempt < kImmutableAttempts ? inspection_access(file, before) : ReadAccess::shared;
    if (access == ReadAccess::shared) return inspect_through(file, size, access);
    try {
      const Inspection found = inspect_through(file, size, access);
      if (on_disk(file) == before) return found;
    } catch (const DbError&) {
      if (on_disk(file) == before) throw;
    }
  }
}

void fsync_directory_of(const fs::path& path) {
  const fs::path dir = path.has_parent_path() ? path.parent_path() : fs::path(".");
  const int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY);
  if (fd >= 0) {
    ::fsync(fd);
    ::close(fd);
  }
}


/// Writes a complete, fully migrated, checkpointed store into `tmp` (a new file).
void build_store_file(const fs::path& path, const fs::path& tmp) {
  const fs::path tmp_wal = tmp.string() + "-wal";
  const fs::path tmp_shm = tmp.string() + "-shm";
  std::error_code ec;
  // Created here rather than by SQLite, for a plain reason when the directory is not writable.
  const int fd = ::open(tmp.c_str(), O_CREAT | O_EXCL | O_WRONLY | O_CLOEXEC, 0644);
  if (fd < 0) {
    const int err = errno;
    const fs::path dir = path.has_parent_path() ? path.parent_path() : fs::path(".");
    throw DbError(err == EACCES || err == EROFS || err == EPERM ? DbErrorKind::read_only : DbErrorKind::sqlite,
                  path.string() + ": cannot create the run store: the directory " + dir.string() +
                      " is not writable (" + errno_text(err) + ")");
  }
  ::close(fd);
  try {
    // Born in WAL mode: no later journal-mode switch (a rollback-journal write) can be
    // interrupted on the real file.
    Connection c(tmp.string(), SQLITE_OPEN_READWRITE);
    c.exec("PRAGMA journal_mode = WAL");
    c.exec("PRAGMA synchronous = FULL");
    c.exec("BEGIN IMMEDIATE");
    detail::migrate(c, 0);
    c.exec("COMMIT");
    c.exec("PRAGMA wal_checkpoint(TRUNCATE)");
    c.close();  // the last connection checkpoints and removes the WAL
    if (nonempty_file(tmp_wal))
      throw DbError(DbErrorKind::sqlite, path.string() + ": cannot create the run store (WAL not checkpointed)");
  } catch (...) {
    fs::remove(tmp, ec);
    fs::remove(tmp_wal, ec);
    fs::remove(tmp_shm, ec);
    throw;
  }
  fs::remove(tmp_wal, ec);
  fs::remove(tmp_shm, ec);
}

/// Creates a new, fully migrated store at `path` (missing or empty) without ever exposing a
/// half-created file, and exclusively: when several processes do this at once, exactly one
/// store ends up under `path` and every process opens that one.
///
/// The schema is committed in a temporary file of the same directory first. A missing `path`
/// is then made with link(), which fails if anything has appeared there meanwhile (the file of
/// a faster process: this one is discarded). An empty `path` (created by hand, or by a program
/// that opened it) is replaced by rename() under an exclusive flock() on that empty file, after
/// checking that `path` still is that same empty file: processes that waited for the lock find
/// it replaced and keep the new store. (A plain rename over `path` would let a process that had
/// already opened a store there keep writing into an unlinked file while sharing -wal and -shm
/// by name with the others.) A crash leaves at most the temporary file behind.
void create_store_file(const fs::path& path) {
  static std::atomic<unsigned> counter{0};
  fs::path tmp = path;
  tmp += ".creating-" + std::to_string(::getpid()) + "-" + std::to_string(counter++);
  std::error_code ec;
  fs::remove(tmp, ec);
  fs::remove(fs::path(tmp.string() + "-journal"), ec);
  build_store_file(path, tmp);

  if (::link(tmp.c_str(), path.c_str()) == 0) {
    fs::remove(tmp, ec);
    fsync_directory_of(path);
    return;
  }
  const int link_error = errno;
  if (link_error != EEXIST) {
    fs::remove(tmp, ec);
    throw DbError(DbErrorKind::sqlite, path.string() + ": cannot create the run store: " + errno_text(link_error));
  }
  // Something is there already: a store another process has just created, or an empty file.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) {
    fs::remove(tmp, ec);
    return;  // gone again: the caller's checks report what is (not) there
  }
  bool replaced = false;
  int rename_error = 0;
  if (::flock(fd, LOCK_EX) == 0) {
    struct stat held {}, named {};
    if (::fstat(fd, &held) == 0 && ::stat(path.c_str(), &named) == 0 && held.st_dev == named.st_dev &&
        held.st_ino == named.st_ino && held.st_size == 0 && !nonempty_file(path.string() + "-wal") &&
        !nonempty_file(path.string() + "-journal")) {
      if (::rename(tmp.c_str(), path.c_str()) == 0) {
        replaced = true;
        fsync_directory_of(path);
      } else {
        rename_error = errno;
      }
    }
  }
  ::close(fd);  // releases the lock: whoever waited finds `path` replaced
  if (!replaced) fs::remove(tmp, ec);
  if (rename_error != 0)
    throw DbError(DbErrorKind::sqlite, path.string() + ": cannot create the run store: " + errno_text(rename_error));
}

}  // namespace

void RunStore::Impl::open_reading(const std::string& file) {
  const OnDisk now = on_disk(file);
  const ReadAccess access = reader_access(file, now);
  conn = read_connection(file, access);
  configure(conn, false);
  if (access == ReadAccess::immutable) immutable_stamp = now.main;
}

RunStore RunStore::open(const fs::path& path, Mode mode) {
  const std::string file = path.string();
  std::error_code ec;
  const bool exists = fs::exists(path, ec);
  if (exists && !fs::is_regular_file(path, ec))
    throw DbError(DbErrorKind::not_a_database, file + ": not a regular file; cannot be a run store");
  if (ec) throw DbError(DbErrorKind::sqlite, file + ": " + ec.message());
  const std::uintmax_t size = exists ? fs::file_size(path, ec) : 0;
  const bool fresh = size == 0 && !nonempty_file(file + "-wal") && !nonempty_file(file + "-journal");

  auto impl = std::make_unique<Impl>();
  impl->path = path;
  impl->read_only = mode == Mode::read_only;

  if (fresh) {
    if (mode == Mode::read_only) throw DbError(DbErrorKind::not_found, file + ": no such run store");
    create_store_file(path);
  }
  const bool wal_pending = nonempty_file(file + "-wal");
  const Header header = check_header(file, fs::file_size(path, ec), wal_pending);
  if (!wal_pending) check_identity(file, header);
  const Inspection found = inspect(file, fs::file_size(path, ec));
  const int version = found.empty ? 0 : found.user_version;

  if (mode == Mode::read_only) {
    impl->open_reading(file);
    impl->schema_version = version;
    return RunStore(std::move(impl));
  }

  // A store this process cannot write is refused here, in one line, rather than by the first
  // statement that tries (SQLite would open it read-only without a word).
  if (const int err = write_access_error(path); err != 0)
    throw DbError(DbErrorKind::read_only,
                  file + ": the run store is read-only: the file is not writable (" + errno_text(err) + ")");
  if (const int err = write_access_error(directory_of(path)); err != 0)
    throw DbError(DbErrorKind::read_only, file + ": the run store is read-only: its directory " +
                                              directory_of(path).string() + " is not writable (" + errno_text(err) +
                                              "), and SQLite keeps " + file + "-wal and -shm there");
  impl->conn = Connection(file, SQLITE_OPEN_READWRITE);
  if (sqlite3_db_readonly(impl->conn.get(), "main") == 1)
    throw DbError(DbErrorKind::read_only, file + ": the run store is read-only: SQLite could open it for reading only");
  configure(impl->conn, true);
  if (version < kSchemaVersion) {
    impl->conn.exec("BEGIN IMMEDIATE");
    try {
      // Re-read under the write lock: another process may have created or migrated it.
      const auto current = static_cast<int>(impl->conn.query_int("PRAGMA user_version"));
      if (current < kSchemaVersion) detail::migrate(impl->conn, current);
      impl->conn.exec("COMMIT");
    } catch (...) {
      sqlite3_exec(impl->conn.get(), "ROLLBACK", nullptr, nullptr, nullptr);
      throw;
    }
  }
  impl->schema_version = static_cast<int>(impl->conn.query_int("PRAGMA user_version"));
  return RunStore(std::move(impl));
}

RunStore RunStore::open_read_only(const fs::path& path) { return open(path, Mode::read_only); }

RunStore RunStore::open_reader() const {
  if (impl_->path == ":memory:")
    throw DbError(DbErrorKind::invalid_argument, "an in-memory store has no file for a second reader");
  auto impl = std::make_unique<Impl>();
  impl->path = impl_->path;
  impl->read_only = true;
  impl->open_reading(impl_->path.string());
  impl->schema_version = impl_->schema_version;
  return RunStore(std::move(impl));
}

RunStore RunStore::open_memory() {
  auto impl = std::make_unique<Impl>();
  impl->path = ":memory:";
  impl->conn = Connection(":memory:", SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE);
  configure(impl->conn, false);
  impl->conn.exec("BEGIN");
  detail::migrate(impl->conn, 0);
  impl->conn.exec("COMMIT");
  impl->schema_version = kSchemaVersion;
  return RunStore(std::move(impl));
}

// ---------------------------------------------------------------- helpers

namespace {

void require_finite(double v, const char* field, const std::string& file) {
  if (!std::isfinite(v))
    throw DbError(DbErrorKind::invalid_argument,
                  file + ": " + field + " is not a finite number; nothing was stored");
}

std::int64_t or_now(std::int64_t t) { return t != 0 ? t : now_utc_ms(); }

constexpr int kUniqueViolation = SQLITE_CONSTRAINT_UNIQUE;
constexpr int kForeignKeyViolation = SQLITE_CONSTRAINT_FOREIGNKEY;

std::int64_t id_of(Statement& s, std::string_view key) {
  s.bind(1, key);
  return s.step() ? s.column_int(0) : 0;
}

}  // namespace

// ---------------------------------------------------------------- writers

void RunStore::upsert_station(const Station& station) {
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "INSERT INTO stations (station_id, description, created_utc_ms) VALUES (?1, ?2, ?3) "
      "ON CONFLICT (station_id) DO UPDATE SET description = excluded.description"));
  s->bind(1, station.station_id);
  s->bind(2, station.description);
  s->bind(3, now_utc_ms());
  s->run();
  tx.commit();
}

void RunStore::upsert_unit(const Unit& unit) {
  if (unit.serial.empty())
    throw DbError(DbErrorKind::invalid_argument, impl_->file() + ": a unit needs a serial number");
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "INSERT INTO units (serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms) "
      "VALUES (?1, ?2, ?3, ?4, ?4) ON CONFLICT (serial) DO UPDATE SET "
      "model = CASE WHEN excluded.model <> '' THEN excluded.model ELSE model END, "
      "firmware = CASE WHEN excluded.firmware <> '' THEN excluded.firmware ELSE firmware END, "
      "last_seen_utc_ms = excluded.last_seen_utc_ms"));
  s->bind(1, unit.serial);
  s->bind(2, unit.model);
  s->bind(3, unit.firmware);
  s->bind(4, now_utc_ms());
  s->run();
  tx.commit();
}

RunId RunStore::begin_run(const NewRun& run) {
  const auto& file = impl_->file();
  require_finite(run.north_offset_deg, "north_offset_deg", file);
  require_finite(run.max_heading_error_deg, "max_heading_error_deg", file);
  Transaction tx(*this);
  std::int64_t unit_id = 0;
  std::int64_t station_id = 0;
  {
    StatementUse s(impl_->stmt("SELECT id FROM units WHERE serial = ?1"));
    unit_id = id_of(*s, run.unit_serial);
  }
  {
    StatementUse s(impl_->stmt("SELECT id FROM stations WHERE station_id = ?1"));
    station_id = id_of(*s, run.station_id);
  }
  if (unit_id == 0)
    throw DbError(DbErrorKind::not_found, file + ": unit '" + run.unit_serial + "' is not in the run store");
  if (station_id == 0)
    throw DbError(DbErrorKind::not_found, file + ": station '" + run.station_id + "' is not in the run store");
  StatementUse s(impl_->stmt(
      "INSERT INTO runs (unit_id, station_id, state, started_utc_ms, software_version, git_revision, "
      "config_text, config_sha256, operator_name, method, north_offset_deg, max_heading_error_deg) "
      "VALUES (?1, ?2, 'running', ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)"));
  s->bind(1, unit_id);
  s->bind(2, station_id);
  s->bind(3, or_now(run.started_utc_ms));
  s->bind(4, run.software_version);
  s->bind(5, run.git_revision);
  s->bind(6, run.config_text);
  s->bind(7, sha256_hex(run.config_text));
  if (run.operator_name.empty()) s->bind_null(8); else s->bind(8, run.operator_name);
  s->bind(9, run.method);
  s->bind(10, run.north_offset_deg);
  s->bind(11, run.max_heading_error_deg);
  s->run();
  const RunId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

PositionId RunStore::record_position(RunId run, const Position& p) {
  const auto& file = impl_->file();
  for (double v : {p.commanded_heading_deg, p.commanded_pitch_deg, p.commanded_roll_deg,
                   p.truth_heading_deg, p.truth_pitch_deg, p.truth_roll_deg, p.settle_time_ms})
    require_finite(v, "a position angle or settle time", file);
  for (const auto& s : p.samples) {
    for (double v : s.mag_raw_uT) require_finite(v, "mag_raw_uT", file);
    for (double v : s.accel_raw_mps2) require_finite(v, "accel_raw_mps2", file);
    require_finite(s.temperature_degC, "temperature_degC", file);
    if (s.unit_heading_deg) require_finite(*s.unit_heading_deg, "unit_heading_deg", file);
  }
  if (p.index < 0) throw DbError(DbErrorKind::invalid_argument, file + ": negative position index");

  Transaction tx(*this);
  {
    StatementUse st(impl_->stmt("SELECT state FROM runs WHERE id = ?1"));
    st->bind(1, run);
    if (!st->step())
      throw DbError(DbErrorKind::not_found, file + ": run " + std::to_string(run) + " does not exist");
    const std::string state = st->column_text(0);
    if (state != "running")
      throw DbError(DbErrorKind::invalid_state, file + ": run " + std::to_string(run) + " is " + state +
                                                    ", not running; position not recorded");
  }
  PositionId position_id = 0;
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO positions (run_id, phase, idx, commanded_heading_deg, commanded_pitch_deg, "
        "commanded_roll_deg, truth_heading_deg, truth_pitch_deg, truth_roll_deg, settle_time_ms, "
        "recorded_utc_ms, sample_count) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)"));
    s->bind(1, run);
    s->bind(2, to_string(p.phase));
    s->bind(3, p.index);
    s->bind(4, p.commanded_heading_deg);
    s->bind(5, p.commanded_pitch_deg);
    s->bind(6, p.commanded_roll_deg);
    s->bind(7, p.truth_heading_deg);
    s->bind(8, p.truth_pitch_deg);
    s->bind(9, p.truth_roll_deg);
    s->bind(10, p.settle_time_ms);
    s->bind(11, or_now(p.recorded_utc_ms));
    s->bind(12, static_cast<std::int64_t>(p.samples.size()));
    try {
      s->run();
    } catch (const DbError& e) {
      if (e.sqlite_code() == kUniqueViolation)
        throw DbError(DbErrorKind::duplicate_position,
                      file + ": run " + std::to_string(run) + " already holds " + to_string(p.phase) +
                          " position " + std::to_string(p.index) + "; not recorded twice",
                      e.sqlite_code());
      throw;
    }
    position_id = sqlite3_last_insert_rowid(impl_->conn.get());
  }
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO samples (position_id, ordinal, sequence, device_time_ms, host_monotonic_ns, "
        "mag_x_uT, mag_y_uT, mag_z_uT, accel_x_mps2, accel_y_mps2, accel_z_mps2, temperature_degC, "
        "unit_heading_deg) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)"));
    std::int64_t ordinal = 0;
    for (const auto& sample : p.samples) {
      s->bind(1, position_id);
      s->bind(2, ordinal++);
      s->bind(3, sample.sequence);
      s->bind(4, sample.device_time_ms);
      s->bind(5, sample.host_monotonic_ns);
      for (int k = 0; k < 3; ++k) s->bind(6 + k, sample.mag_raw_uT[static_cast<std::size_t>(k)]);
      for (int k = 0; k < 3; ++k) s->bind(9 + k, sample.accel_raw_mps2[static_cast<std::size_t>(k)]);
      s->bind(12, sample.temperature_degC);
      s->bind(13, sample.unit_heading_deg);
      s->run();
      s->reset();
    }
  }
  tx.commit();
  return position_id;
}

EventId RunStore::record_event(const Event& event) {
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "INSERT INTO events (run_id, time_utc_ms, level, kind, detail) VALUES (?1, ?2, ?3, ?4, ?5)"));
  s->bind(1, event.run_id);
  s->bind(2, or_now(event.time_utc_ms));
  s->bind(3, to_string(event.level));
  s->bind(4, event.kind);
  s->bind(5, event.detail);
  try {
    s->run();
  } catch (const DbError& e) {
    if (e.sqlite_code() == kForeignKeyViolation)
      throw DbError(DbErrorKind::not_found,
                    impl_->file() + ": event refers to run " + std::to_string(event.run_id.value_or(0)) +
                        ", which does not exist",
                    e.sqlite_code());
    throw;
  }
  const EventId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

CalibrationId RunStore::store_calibration(const Calibration& c) {
  const auto& file = impl_->file();
  for (double v : c.mag_matrix) require_finite(v, "mag_matrix", file);
  for (double v : c.mag_offset_uT) require_finite(v, "mag_offset_uT", file);
  for (double v : c.accel_matrix) require_finite(v, "accel_matrix", file);
  for (double v : c.accel_offset_mps2) require_finite(v, "accel_offset_mps2", file);
  if (c.lambda) require_finite(*c.lambda, "lambda", file);
  static const std::string sql = [] {
    std::string cols = "run_id, method, fit_status";
    std::string vals = "?1, ?2, ?3";
    int n = 4;
    for (const auto& col : detail::calibration_coefficient_columns()) {
      cols += ", " + col;
      vals += ", ?" + std::to_string(n++);
    }
    cols += ", lambda, quality_json, calibration_json, source, created_utc_ms";
    for (int k = 0; k < 5; ++k) vals += ", ?" + std::to_string(n++);
    return "INSERT INTO calibrations (" + cols + ") VALUES (" + vals + ")";
  }();
  Transaction tx(*this);
  if (c.source == Source::run) {
    StatementUse e(impl_->stmt("SELECT id FROM calibrations WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1"));
    e->bind(1, c.run_id);
    if (e->step())
      throw DbError(DbErrorKind::duplicate_record,
                    file + ": run " + std::to_string(c.run_id) + " already has its own calibration (" +
                        std::to_string(e->column_int(0)) +
                        "); a second one is not stored (a recomputed one is stored with source replay)");
  }
  StatementUse s(impl_->stmt(sql));
  s->bind(1, c.run_id);
  s->bind(2, c.method);
  s->bind(3, c.fit_status);
  int n = 4;
  for (double v : c.mag_matrix) s->bind(n++, v);
  for (double v : c.mag_offset_uT) s->bind(n++, v);
  for (double v : c.accel_matrix) s->bind(n++, v);
  for (double v : c.accel_offset_mps2) s->bind(n++, v);
  s->bind(n++, c.lambda);
  s->bind(n++, c.quality_json);
  s->bind(n++, c.calibration_json);
  s->bind(n++, to_string(c.source));
  s->bind(n++, or_now(c.created_utc_ms));
  try {
    s->run();
  } catch (const DbError& e) {
    if (e.sqlite_code() == kForeignKeyViolation)
      throw DbError(DbErrorKind::not_found,
                    file + ": calibration refers to run " + std::to_string(c.run_id) + ", which does not exist",
                    e.sqlite_code());
    throw;
  }
  const CalibrationId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

CertificateId RunStore::store_certificate(const Certificate& c) {
  const auto& file = impl_->file();
  for (double v : {c.limit_deg, c.peak_error_deg, c.rms_error_deg, c.mean_error_deg})
    require_finite(v, "a certificate figure", file);
  if (c.samples_sha256.size() != 64 ||
      c.samples_sha256.find_first_not_of("0123456789abcdef") != std::string::npos)
    throw DbError(DbErrorKind::invalid_argument,
                  file + ": samples_sha256 must be 64 lower-case hex digits");
  if (c.signature.has_value() != c.key_fingerprint.has_value() || (c.signature && !c.payload))
    throw DbError(DbErrorKind::invalid_argument,
                  file + ": a certificate's signature goes with its payload and its key fingerprint");
  if (c.signature && c.signature->size() != kEd25519SignatureBytes)
    throw DbError(DbErrorKind::invalid_argument, file + ": an Ed25519 signature is 64 bytes, not " +
                                                     std::to_string(c.signature->size()));
  if (c.key_fingerprint) {
    const std::string& f = *c.key_fingerprint;
    const bool printable = std::all_of(f.begin(), f.end(), [](char ch) { return ch > 0x20 && ch < 0x7F; });
    if (f.empty() || f.size() > 128 || !printable)
      throw DbError(DbErrorKind::invalid_argument,
                    file + ": a key fingerprint is 1 to 128 printable ASCII characters without spaces");
  }
  Transaction tx(*this);
  {
    StatementUse s(impl_->stmt("SELECT run_id, source FROM calibrations WHERE id = ?1"));
    s->bind(1, c.calibration_id);
    if (!s->step())
      throw DbError(DbErrorKind::not_found,
                    file + ": calibration " + std::to_string(c.calibration_id) + " does not exist");
    if (s->column_int(0) != c.run_id)
      throw DbError(DbErrorKind::invalid_argument,
                    file + ": calibration " + std::to_string(c.calibration_id) + " belongs to run " +
                        std::to_string(s->column_int(0)) + ", not run " + std::to_string(c.run_id));
    if (c.source == Source::run && source_from_string(s->column_text(1)) != Source::run)
      throw DbError(DbErrorKind::invalid_argument,
                    file + ": a run's own certificate rests on the run's own calibration, not on calibration " +
                        std::to_string(c.calibration_id) + " (a replay)");
  }
  if (c.source == Source::run) {
    StatementUse e(impl_->stmt("SELECT id FROM certificates WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1"));
    e->bind(1, c.run_id);
    if (e->step())
      throw DbError(DbErrorKind::duplicate_record,
                    file + ": run " + std::to_string(c.run_id) + " already has its own certificate (" +
                        std::to_string(e->column_int(0)) +
                        "); a second one is not stored (a recomputed one is stored with source replay)");
  }
  StatementUse s(impl_->stmt(
      "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, "
      "rms_error_deg, mean_error_deg, samples_sha256, detail_json, source, created_utc_ms, payload, signature, "
      "key_fingerprint) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)"));
  s->bind(1, c.run_id);
  s->bind(2, c.calibration_id);
  s->bind(3, to_string(c.verdict));
  s->bind(4, c.limit_deg);
  s->bind(5, c.peak_error_deg);
  s->bind(6, c.rms_error_deg);
  s->bind(7, c.mean_error_deg);
  s->bind(8, c.samples_sha256);
  s->bind(9, c.detail_json);
  s->bind(10, to_string(c.source));
  s->bind(11, or_now(c.created_utc_ms));
  if (c.payload) s->bind(12, *c.payload); else s->bind_null(12);
  if (c.signature) s->bind_blob(13, c.signature->data(), c.signature->size()); else s->bind_null(13);
  if (c.key_fingerprint) s->bind(14, *c.key_fingerprint); else s->bind_null(14);
  s->run();
  const CertificateId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

void RunStore::set_run_state(RunId run, RunState state, std::string_view detail) {
  const auto& file = impl_->file();
  Transaction tx(*this);
  RunState current;
  {
    StatementUse s(impl_->stmt("SELECT state FROM runs WHERE id = ?1"));
    s->bind(1, run);
    if (!s->step())
      throw DbError(DbErrorKind::not_found, file + ": run " + std::to_string(run) + " does not exist");
    current = run_state_from_string(s->column_text(0));
  }
  const bool allowed = current == RunState::running ||
                       (current == RunState::interrupted &&
                        (state == RunState::running || state == RunState::interrupted || is_final(state)));
  if (!allowed)
    throw DbError(DbErrorKind::invalid_state, file + ": run " + std::to_string(run) + " is " +
                                                  to_string(current) + "; it cannot become " +
                                                  to_string(state));
  StatementUse s(impl_->stmt(
      "UPDATE runs SET state = ?2, state_detail = ?3, ended_utc_ms = ?4 WHERE id = ?1"));
  s->bind(1, run);
  s->bind(2, to_string(state));
  s->bind(3, detail);
  s->bind(4, is_final(state) ? std::optional<std::int64_t>(now_utc_ms()) : std::nullopt);
  s->run();
  tx.commit();
}

int RunStore::mark_running_interrupted(std::string_view unit_serial) {
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "UPDATE runs SET state = 'interrupted' WHERE state = 'running' AND "
      "(?1 = '' OR unit_id = (SELECT id FROM units WHERE serial = ?1))"));
  s->bind(1, unit_serial);
  s->run();
  const int n = sqlite3_changes(impl_->conn.get());
  tx.commit();
  return n;
}

// ---------------------------------------------------------------- readers

namespace {

constexpr const char* kRunColumns =
    "r.id, u.serial, st.station_id, r.state, r.state_detail, r.started_utc_ms, r.ended_utc_ms, "
    "r.software_version, r.git_revision, r.config_text, r.config_sha256, "
    "coalesce(r.operator_name, ''), r.method, r.north_offset_deg, r.max_heading_error_deg "
    "FROM runs r JOIN units u ON u.id = r.unit_id JOIN stations st ON st.id = r.station_id ";

Run read_run(const Statement& s) {
  Run r;
  r.id = s.column_int(0);
  r.unit_serial = s.column_text(1);
  r.station_id = s.column_text(2);
  r.state = run_state_from_string(s.column_text(3));
  r.state_detail = s.column_text(4);
  r.started_utc_ms = s.column_int(5);
  r.ended_utc_ms = s.column_optional_int(6);
  r.software_version = s.column_text(7);
  r.git_revision = s.column_text(8);
  r.config_text = s.column_text(9);
  r.config_sha256 = s.column_text(10);
  r.operator_name = s.column_text(11);
  r.method = s.column_text(12);
  r.north_offset_deg = s.column_double(13);
  r.max_heading_error_deg = s.column_double(14);
  return r;
}

Unit read_unit(const Statement& s) {
  return Unit{s.column_text(0), s.column_text(1), s.column_text(2), s.column_int(3), s.column_int(4)};
}

}  // namespace

std::optional<Station> RunStore::station(std::string_view station_id) const {
  return impl_->read([&]() -> std::optional<Station> {
    StatementUse s(impl_->stmt("SELECT station_id, description FROM stations WHERE station_id = ?1"));
    s->bind(1, station_id);
    if (!s->step()) return std::nullopt;
    return Station{s->column_text(0), s->column_text(1)};
  });
}

std::optional<Unit> RunStore::unit(std::string_view serial) const {
  return impl_->read([&]() -> std::optional<Unit> {
    StatementUse s(impl_->stmt(
        "SELECT serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms FROM units WHERE serial = ?1"));
    s->bind(1, serial);
    if (!s->step()) return std::nullopt;
    return read_unit(*s);
  });
}

std::vector<Unit> RunStore::units() const {
  return impl_->read([&]() -> std::vector<Unit> {
    StatementUse s(impl_->stmt(
        "SELECT serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms FROM units ORDER BY serial"));
    std::vector<Unit> out;
    while (s->step()) out.push_back(read_unit(*s));
    return out;
  });
}

std::optional<Run> RunStore::run(RunId id) const {
  return impl_->read([&]() -> std::optional<Run> {
    static const std::string sql = std::string("SELECT ") + kRunColumns + "WHERE r.id = ?1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, id);
    if (!s->step()) return std::nullopt;
    return read_run(*s);
  });
}

std::vector<Run> RunStore::runs(std::string_view unit_serial) const {
  return impl_->read([&]() -> std::vector<Run> {
    static const std::string sql =
        std::string("SELECT ") + kRunColumns + "WHERE (?1 = '' OR u.serial = ?1) ORDER BY r.id";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, unit_serial);
    std::vector<Run> out;
    while (s->step()) out.push_back(read_run(*s));
    return out;
  });
}

std::optional<Run> RunStore::latest_run(std::string_view unit_serial,
                                        std::optional<RunState> state) const {
  return impl_->read([&]() -> std::optional<Run> {
    static const std::string sql = std::string("SELECT ") + kRunColumns +
                                   "WHERE u.serial = ?1 AND (?2 = '' OR r.state = ?2) "
                                   "ORDER BY r.id DESC LIMIT 1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, unit_serial);
    s->bind(2, state ? to_string(*state) : "");
    if (!s->step()) return std::nullopt;
    return read_run(*s);
  });
}

std::optional<Run> RunStore::find_unfinished_run(std::string_view unit_serial) const {
  return impl_->read([&]() -> std::optional<Run> {
    static const std::string sql = std::string("SELECT ") + kRunColumns +
                                   "WHERE u.serial = ?1 AND r.state IN ('running', 'interrupted') "
                                   "ORDER BY r.id DESC LIMIT 1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, unit_serial);
    if (!s->step()) return std::nullopt;
    return read_run(*s);
  });
}

ResumePoint RunStore::resume_point(RunId run) const {
  return impl_->read([&]() -> ResumePoint {
    if (!this->run(run))
      throw DbError(DbErrorKind::not_found, impl_->file() + ": run " + std::to_string(run) + " does not exist");
    ResumePoint rp;
    rp.run_id = run;
    StatementUse s(impl_->stmt("SELECT phase, idx FROM positions WHERE run_id = ?1 ORDER BY phase, idx"));
    s->bind(1, run);
    while (s->step()) {
      const auto idx = static_cast<std::int32_t>(s->column_int(1));
      if (phase_from_string(s->column_text(0)) == Phase::calibration)
        rp.calibration_indices.push_back(idx);
      else
        rp.verification_indices.push_back(idx);
    }
    if (!rp.calibration_indices.empty()) rp.last_calibration_index = rp.calibration_indices.back();
    if (!rp.verification_indices.empty()) rp.last_verification_index = rp.verification_indices.back();
    return rp;
  });
}

std::vector<Position> RunStore::positions(RunId run, std::optional<Phase> phase) const {
  return impl_->read([&]() -> std::vector<Position> {
    const char* const first = phase ? to_string(*phase) : "calibration";
    const char* const last = phase ? to_string(*phase) : "verification";
    std::vector<Position> out;
    {
      StatementUse s(impl_->stmt(
          "SELECT id, phase, idx, commanded_heading_deg, commanded_pitch_deg, commanded_roll_deg, "
          "truth_heading_deg, truth_pitch_deg, truth_roll_deg, settle_time_ms, recorded_utc_ms, sample_count "
          "FROM positions WHERE run_id = ?1 AND phase BETWEEN ?2 AND ?3 ORDER BY phase, idx"));
      s->bind(1, run);
      s->bind(2, first);
      s->bind(3, last);
      while (s->step()) {
        Position p;
        p.id = s->column_int(0);
        p.phase = phase_from_string(s->column_text(1));
        p.index = static_cast<std::int32_t>(s->column_int(2));
        p.commanded_heading_deg = s->column_double(3);
        p.commanded_pitch_deg = s->column_double(4);
        p.commanded_roll_deg = s->column_double(5);
        p.truth_heading_deg = s->column_double(6);
        p.truth_pitch_deg = s->column_double(7);
        p.truth_roll_deg = s->column_double(8);
        p.settle_time_ms = s->column_double(9);
        p.recorded_utc_ms = s->column_int(10);
        p.samples.reserve(static_cast<std::size_t>(std::max<std::int64_t>(0, s->column_int(11))));
        out.push_back(std::move(p));
      }
    }
    // The samples in the same (phase, idx, ordinal) order, only their own columns per row.
    StatementUse s(impl_->stmt(
        "SELECT s.position_id, s.sequence, s.device_time_ms, s.host_monotonic_ns, s.mag_x_uT, s.mag_y_uT, "
        "s.mag_z_uT, s.accel_x_mps2, s.accel_y_mps2, s.accel_z_mps2, s.temperature_degC, s.unit_heading_deg "
        "FROM positions p JOIN samples s ON s.position_id = p.id "
        "WHERE p.run_id = ?1 AND p.phase BETWEEN ?2 AND ?3 ORDER BY p.phase, p.idx, s.ordinal"));
    s->bind(1, run);
    s->bind(2, first);
    s->bind(3, last);
    std::size_t k = 0;
    while (s->step()) {
      const PositionId id = s->column_int(0);
      while (k < out.size() && out[k].id != id) ++k;
      if (k == out.size())
        throw DbError(DbErrorKind::damaged, impl_->file() + ": samples of run " + std::to_string(run) +
                                                " out of position order");
      Sample x;
      x.sequence = s->column_int(1);
      x.device_time_ms = s->column_int(2);
      x.host_monotonic_ns = s->column_int(3);
      x.mag_raw_uT = {s->column_double(4), s->column_double(5), s->column_double(6)};
      x.accel_raw_mps2 = {s->column_double(7), s->column_double(8), s->column_double(9)};
      x.temperature_degC = s->column_double(10);
      x.unit_heading_deg = s->column_optional_double(11);
      out[k].samples.push_back(x);
    }
    return out;
  });
}

std::size_t RunStore::sample_count(RunId run) const {
  return impl_->read([&]() -> std::size_t {
    StatementUse s(impl_->stmt(
        "SELECT count(*) FROM samples s JOIN positions p ON p.id = s.position_id WHERE p.run_id = ?1"));
    s->bind(1, run);
    s->step();
    return static_cast<std::size_t>(s->column_int(0));
  });
}

namespace {

const std::string& calibration_select() {
  static const std::string sql = [] {
    std::string cols = "SELECT id, run_id, method, fit_status";
    for (const auto& c : detail::calibration_coefficient_columns()) cols += ", " + c;
    return cols + ", lambda, quality_json, calibration_json, source, created_utc_ms FROM calibrations ";
  }();
  return sql;
}

Calibration read_calibration(const Statement& s) {
  Calibration c;
  c.id = s.column_int(0);
  c.run_id = s.column_int(1);
  c.method = s.column_text(2);
  c.fit_status = s.column_text(3);
  int n = 4;
  for (double& v : c.mag_matrix) v = s.column_double(n++);
  for (double& v : c.mag_offset_uT) v = s.column_double(n++);
  for (double& v : c.accel_matrix) v = s.column_double(n++);
  for (double& v : c.accel_offset_mps2) v = s.column_double(n++);
  c.lambda = s.column_optional_double(n++);
  c.quality_json = s.column_text(n++);
  c.calibration_json = s.column_text(n++);
  c.source = source_from_string(s.column_text(n++));
  c.created_utc_ms = s.column_int(n++);
  return c;
}

Certificate read_certificate(const Statement& s) {
  Certificate c;
  c.id = s.column_int(0);
  c.run_id = s.column_int(1);
  c.calibration_id = s.column_int(2);
  c.verdict = verdict_from_string(s.column_text(3));
  c.limit_deg = s.column_double(4);
  c.peak_error_deg = s.column_double(5);
  c.rms_error_deg = s.column_double(6);
  c.mean_error_deg = s.column_double(7);
  c.samples_sha256 = s.column_text(8);
  c.detail_json = s.column_text(9);
  c.source = source_from_string(s.column_text(10));
  c.created_utc_ms = s.column_int(11);
  c.payload = s.column_optional_text(12);
  if (!s.column_is_null(13)) c.signature = std::string(s.column_bytes(13));
  c.key_fingerprint = s.column_optional_text(14);
  return c;
}

/// The certificate columns; a version-1 store (read-only, not migrated) has no signature ones.
const char* certificate_select(int schema_version) {
  return schema_version >= 2
             ? "SELECT id, run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, mean_error_deg, "
               "samples_sha256, detail_json, source, created_utc_ms, payload, signature, key_fingerprint "
               "FROM certificates "
             : "SELECT id, run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, mean_error_deg, "
               "samples_sha256, detail_json, source, created_utc_ms, NULL, NULL, NULL FROM certificates ";
}

}  // namespace

std::vector<Calibration> RunStore::calibrations(RunId run) const {
  return impl_->read([&]() -> std::vector<Calibration> {
    static const std::string sql = calibration_select() + "WHERE run_id = ?1 ORDER BY id";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, run);
    std::vector<Calibration> out;
    while (s->step()) out.push_back(read_calibration(*s));
    return out;
  });
}

std::optional<Calibration> RunStore::calibration(CalibrationId id) const {
  return impl_->read([&]() -> std::optional<Calibration> {
    static const std::string sql = calibration_select() + "WHERE id = ?1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, id);
    if (!s->step()) return std::nullopt;
    return read_calibration(*s);
  });
}

std::vector<Certificate> RunStore::certificates(RunId run) const {
  return impl_->read([&]() -> std::vector<Certificate> {
    static const std::string sql[2] = {std::string(certificate_select(1)) + "WHERE run_id = ?1 ORDER BY id",
                                       std::string(certificate_select(2)) + "WHERE run_id = ?1 ORDER BY id"};
    StatementUse s(impl_->stmt(sql[impl_->schema_version >= 2 ? 1 : 0]));
    s->bind(1, run);
    std::vector<Certificate> out;
    while (s->step()) out.push_back(read_certificate(*s));
    return out;
  });
}

std::optional<Calibration> RunStore::run_calibration(RunId run) const {
  return impl_->read([&]() -> std::optional<Calibration> {
    static const std::string sql = calibration_select() + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, run);
    if (!s->step()) return std::nullopt;
    return read_calibration(*s);
  });
}

std::optional<Certificate> RunStore::run_certificate(RunId run) const {
  return impl_->read([&]() -> std::optional<Certificate> {
    static const std::string sql[2] = {
        std::string(certificate_select(1)) + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1",
        std::string(certificate_select(2)) + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1"};
    StatementUse s(impl_->stmt(sql[impl_->schema_version >= 2 ? 1 : 0]));
    s->bind(1, run);
    if (!s->step()) return std::nullopt;
    return read_certificate(*s);
  });
}

std::vector<Event> RunStore::events(std::optional<RunId> run) const {
  return impl_->read([&]() -> std::vector<Event> {
    StatementUse s(impl_->stmt(
        "SELECT id, run_id, time_utc_ms, level, kind, detail FROM events "
        "WHERE ?1 IS NULL OR run_id = ?1 ORDER BY id"));
    s->bind(1, run);
    std::vector<Event> out;
    while (s->step()) {
      Event e;
      e.id = s->column_int(0);
      e.run_id = s->column_optional_int(1);
      e.time_utc_ms = s->column_int(2);
      e.level = event_level_from_string(s->column_text(3));
      e.kind = s->column_text(4);
      e.detail = s->column_text(5);
      out.push_back(std::move(e));
    }
    return out;
  });
}

std::string RunStore::samples_sha256(RunId run, std::optional<Phase> phase) const {
  return impl_->read([&]() -> std::string {
    if (!this->run(run))
      throw DbError(DbErrorKind::not_found, impl_->file() + ": run " + std::to_string(run) + " does not exist");
    // The same rows, in the same order, as positions(run, phase) and canonical_samples_text(),
    // serialized as they are stepped: no Sample is built. As in positions(), the positions
    // first, then only the samples' own columns.
    const char* const first = phase ? to_string(*phase) : "calibration";
    const char* const last = phase ? to_string(*phase) : "verification";
    struct Where {
      PositionId id;
      Phase phase;
      std::int32_t index;
      std::array<double, 3> truth;
    };
    std::vector<Where> where;
    {
      StatementUse s(impl_->stmt(
          "SELECT id, phase, idx, truth_heading_deg, truth_pitch_deg, truth_roll_deg FROM positions "
          "WHERE run_id = ?1 AND phase BETWEEN ?2 AND ?3 ORDER BY phase, idx"));
      s->bind(1, run);
      s->bind(2, first);
      s->bind(3, last);
      while (s->step())
        where.push_back({s->column_int(0), s->column_bytes(1) == "calibration" ? Phase::calibration : Phase::verification,
                         static_cast<std::int32_t>(s->column_int(2)),
                         {s->column_double(3), s->column_double(4), s->column_double(5)}});
    }
    StatementUse s(impl_->stmt(
        "SELECT s.position_id, s.sequence, s.device_time_ms, s.host_monotonic_ns, s.mag_x_uT, s.mag_y_uT, "
        "s.mag_z_uT, s.accel_x_mps2, s.accel_y_mps2, s.accel_z_mps2, s.temperature_degC, s.unit_heading_deg "
        "FROM positions p JOIN samples s ON s.position_id = p.id "
        "WHERE p.run_id = ?1 AND p.phase BETWEEN ?2 AND ?3 ORDER BY p.phase, p.idx, s.ordinal"));
    s->bind(1, run);
    s->bind(2, first);
    s->bind(3, last);
    detail::CanonicalSamples canonical(phase);
    detail::CanonicalSamples::Row row;
    std::size_t k = 0;
    bool started = false;
    while (s->step()) {
      const PositionId id = s->column_int(0);
      if (!started || where[k].id != id) {
        if (started) ++k;
        while (k < where.size() && where[k].id != id) ++k;
        if (k == where.size())
          throw DbError(DbErrorKind::damaged,
                        impl_->file() + ": samples of run " + std::to_string(run) + " out of position order");
        started = true;
        row.phase = where[k].phase;
        row.index = where[k].index;
        row.truth = where[k].truth;
        row.ordinal = 0;
      }
      row.sequence = s->column_int(1);
      row.device_time_ms = s->column_int(2);
      row.host_monotonic_ns = s->column_int(3);
      row.mag_raw_uT = {s->column_double(4), s->column_double(5), s->column_double(6)};
      row.accel_raw_mps2 = {s->column_double(7), s->column_double(8), s->column_double(9)};
      row.temperature_degC = s->column_double(10);
      row.unit_heading_deg = s->column_optional_double(11);
      canonical.add(row);
      ++row.ordinal;
    }
    return canonical.sha256_hex();
  });
}

std::string RunStore::integrity_check() const {
  return impl_->read([&]() -> std::string {
    Statement s(impl_->conn, "PRAGMA integrity_check", false);
    std::string result;
    while (s.step()) result += (result.empty() ? "" : "; ") + s.column_text(0);
    return result;
  });
}

}  // namespace compass::db
