// Exclusive creation of a new store: the schema committed in a temporary file, then put in
// place with link() or, over an empty file, rename() under a flock() of it (docs/database.md,
// "Durability and crash safety").
#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <string>
#include <system_error>

#include "open_checks.hpp"
#include "schema.hpp"

namespace compass::db::detail {

namespace fs = std::filesystem;

namespace {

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

}  // namespace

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

}  // namespace compass::db::detail
