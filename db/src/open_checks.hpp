// What lies on disk and the open-time checks, private to db/ (open_checks.cpp,
// create_store.cpp): used by RunStore::open() before anything writes to a file.
#pragma once

#include <cstdint>
#include <filesystem>
#include <string>

#include "sqlite_handle.hpp"
#include "store_impl.hpp"

namespace compass::db::detail {

/// "Permission denied" and the like, for errno `err`.
std::string errno_text(int err);
/// Busy timeout and foreign keys; WAL with synchronous=FULL for a writer.
void configure(const Connection& c, bool writable);
bool nonempty_file(const std::filesystem::path& p);
std::filesystem::path directory_of(const std::filesystem::path& path);
/// 0 if this process may write `path` (effective ids, read-only mounts included), else errno.
int write_access_error(const std::filesystem::path& path);

/// The store file and the companions SQLite keeps beside it, at one moment.
struct OnDisk {
  FileStamp main, wal, shm, journal;
  bool wal_pending() const { return wal.exists && wal.size > 0; }  ///< committed frames not yet in the file
  bool journal_hot() const { return journal.exists && journal.size > 0; }
  bool operator==(const OnDisk&) const = default;
};

OnDisk on_disk(const std::string& file);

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

Connection read_connection(const std::string& file, ReadAccess access);
/// Access for a reader that must see every committed transaction while writers may be at work:
/// shared wherever SQLite can do that here; immutable only where nothing can be missed that
/// way (no WAL content) and SQLite could not open the file otherwise (the directory is not
/// writable, so it cannot create -wal or -shm).
ReadAccess reader_access(const std::string& file, const OnDisk& d);

/// What the first page says about the database, read without SQLite.
struct Header {
  std::int32_t application_id = 0;
  std::int32_t user_version = 0;
  bool empty_schema = false;  ///< sqlite_master holds nothing (page 1 is an empty table leaf)
};

/// Header-level checks on raw bytes: nothing has opened the file through SQLite yet.
/// `wal_pending`: a non-empty -wal file lies beside it, whose frames SQLite will read first.
Header check_header(const std::string& file, std::uintmax_t size, bool wal_pending);
/// The identity refusals decided on the header alone, before SQLite reads anything (and so
/// before it could make -wal or -shm files): valid while no WAL is pending, since the WAL may
/// hold a newer first page.
void check_identity(const std::string& file, const Header& h);

struct Inspection {
  int user_version = 0;
  bool empty = false;  // an SQLite file without tables, application_id or version: treat as new
};

/// Read-only inspection through SQLite. Done on an immutable connection when the main file is
/// all there is, so that nothing is created beside a file that is refused; since that
/// connection takes no locks, the result counts only if nothing changed the files meanwhile
/// (a writer that started during the checks), else the checks run again.
Inspection inspect(const std::string& file, std::uintmax_t size);

/// Creates a new, fully migrated store at `path` (missing or empty), exclusively: see
/// create_store.cpp.
void create_store_file(const std::filesystem::path& path);

}  // namespace compass::db::detail
