// The state behind a RunStore, private to db/: its connection, its cache of prepared
// statements and savepoints, its lock, and how it reads (a lock-free immutable connection is
// checked against the file after every reader call). Shared by the files that implement
// RunStore: run_store.cpp (lifetime, opening), transaction.cpp, writers.cpp, readers.cpp,
// canonical_samples.cpp.
#pragma once

#include <sys/stat.h>

#include <cstdint>
#include <filesystem>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "compass/db/run_store.hpp"
#include "sqlite_handle.hpp"

namespace compass::db {

namespace detail {

/// Identity and last change of a file: whether anything wrote it between two looks.
struct FileStamp {
  bool exists = false;
  std::uint64_t device = 0, inode = 0, size = 0;
  std::int64_t mtime_ns = 0, ctime_ns = 0;
  bool operator==(const FileStamp&) const = default;
};

inline FileStamp stamp_of(const std::string& path) {
  struct stat st {};
  if (::stat(path.c_str(), &st) != 0) return {};
  const auto ns = [](const timespec& t) { return std::int64_t{t.tv_sec} * 1'000'000'000 + t.tv_nsec; };
  return {true, st.st_dev, st.st_ino, static_cast<std::uint64_t>(st.st_size), ns(st.st_mtim), ns(st.st_ctim)};
}

/// Binds a calibration's columns from `method` on (method, fit_status, the 24 coefficients,
/// lambda, quality_json, calibration_json, source, created_utc_ms) from parameter `first`:
/// the same order for a new calibration (writers.cpp) and a copied one (run_record.cpp).
void bind_calibration_columns(Statement& s, int first, const Calibration& c, std::int64_t created_utc_ms);

}  // namespace detail

struct RunStore::Impl {
  detail::Connection conn;
  std::filesystem::path path;
  bool read_only = false;
  int schema_version = 0;
  mutable std::recursive_mutex mutex;
  int depth = 0;  // open Transaction objects
  std::unordered_map<std::string_view, detail::Statement> cache;
  // Savepoint statements of each nesting level n (named spN), prepared once: a group commit
  // opens one per position, and parsing them each time cost a quarter of a small position.
  struct Savepoint {
    detail::Statement open, release, rollback_to;
  };
  std::vector<std::unique_ptr<Savepoint>> savepoints;  // [n - 1]

  Savepoint& savepoint(std::int64_t level) {
    while (savepoints.size() < static_cast<std::size_t>(level)) {
      const std::string name = "sp" + std::to_string(savepoints.size() + 1);
      savepoints.push_back(std::make_unique<Savepoint>(Savepoint{detail::Statement(conn, "SAVEPOINT " + name, true),
                                                                 detail::Statement(conn, "RELEASE " + name, true),
                                                                 detail::Statement(conn, "ROLLBACK TO " + name, true)}));
    }
    return *savepoints[static_cast<std::size_t>(level - 1)];
  }
  void run(detail::Statement& s) {
    detail::StatementUse use(s);
    use->run();
  }

  /// Cached prepared statement for a SQL literal of this file (the key is the literal itself).
  detail::Statement& stmt(std::string_view sql) {
    auto it = cache.find(sql);
    if (it == cache.end()) it = cache.emplace(sql, detail::Statement(conn, sql, true)).first;
    return it->second;
  }
  const std::string& file() const { return conn.file(); }

  /// Set when `conn` reads the file as immutable (no locks): what the file was when opened.
  std::optional<detail::FileStamp> immutable_stamp;
  /// A connection for reading the store at `file`: see reader_access().
  void open_reading(const std::string& file);
  /// An immutable connection takes no locks, so a writer with more rights than this process
  /// (one that can write the directory) could checkpoint into the file under it: a read that
  /// overlapped such a change is not returned.
  void check_unchanged() const {
    if (immutable_stamp && detail::stamp_of(file()) != *immutable_stamp)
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

}  // namespace compass::db
