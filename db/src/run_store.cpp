// The run store over SQLite: the RunStore object and how it is opened. A file is checked
// read-only before anything writes to it (open_checks.cpp), created exclusively when missing
// (create_store.cpp), and then opened read-write (WAL, synchronous=FULL, migrated) or for
// reading. Writers, readers, transactions and the samples hash live in writers.cpp,
// readers.cpp, transaction.cpp and canonical_samples.cpp.
#include "compass/db/run_store.hpp"

#include <string>

#include "open_checks.hpp"
#include "schema.hpp"
#include "store_impl.hpp"

namespace compass::db {

namespace fs = std::filesystem;
using namespace detail;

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

}  // namespace compass::db
