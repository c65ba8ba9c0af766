// What lies on disk and the open-time checks, private to db/: the header read without SQLite,
// the identity and integrity checks through a read-only connection that creates nothing
// beside a file it refuses, and how a reader reaches a file it may not write
// (docs/database.md, "Opening a file" and "Stores this process cannot write").
#include "open_checks.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <cctype>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <system_error>

#include "schema.hpp"

namespace compass::db::detail {

namespace fs = std::filesystem;

namespace {

constexpr std::uintmax_t kQuickCheckMaxBytes = 256ull * 1024 * 1024;
const std::string kRefuse = "; refusing to open it as a run store (the file was not modified)";

std::uint32_t be32(const unsigned char* p) {
  return (std::uint32_t{p[0]} << 24) | (std::uint32_t{p[1]} << 16) | (std::uint32_t{p[2]} << 8) | p[3];
}

}  // namespace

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

int write_access_error(const fs::path& path) {
  return ::faccessat(AT_FDCWD, path.c_str(), W_OK, AT_EACCESS) == 0 ? 0 : errno;
}

OnDisk on_disk(const std::string& file) {
  return {stamp_of(file), stamp_of(file + "-wal"), stamp_of(file + "-shm"), stamp_of(file + "-journal")};
}

namespace {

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

}  // namespace

Connection read_connection(const std::string& file, ReadAccess access) {
  if (access == ReadAccess::shared) return Connection(file, SQLITE_OPEN_READONLY);
  return Connection(file, SQLITE_OPEN_READONLY | SQLITE_OPEN_URI, file_uri(file) + "?immutable=1");
}

namespace {

[[noreturn]] void throw_unreadable_wal(const std::string& file) {
  throw DbError(DbErrorKind::read_only,
                file + ": cannot read the run store here: its write-ahead log " + file +
                    "-wal holds transactions not yet in the file, " + file +
                    "-shm is missing and the directory is not writable; copy the store with its -wal "
                    "to a writable directory (or open it once where it can be written)");
}

}  // namespace

ReadAccess reader_access(const std::string& file, const OnDisk& d) {
  if (write_access_error(directory_of(file)) == 0) return ReadAccess::shared;
  if (d.wal.exists && d.shm.exists) return ReadAccess::shared;  // opened read-only; a writer may use them
  if (d.wal_pending()) throw_unreadable_wal(file);            // immutable would miss transactions
  if (d.journal_hot()) return ReadAccess::shared;             // refused: only a writer can roll it back
  return ReadAccess::immutable;
}

namespace {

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

}  // namespace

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

namespace {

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

}  // namespace

void check_identity(const std::string& file, const Header& h) {
  if (h.application_id != kApplicationId) {
    if (h.application_id == 0 && h.user_version == 0 && h.empty_schema) return;  // blank: adopted
    throw_foreign(file, h.application_id);
  }
  if (h.user_version > kSchemaVersion) throw_too_new(file, h.user_version);
}

namespace {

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
      for (const auto& table : detail::required_tables(result.user_version)) {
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

}  // namespace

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

}  // namespace compass::db::detail
