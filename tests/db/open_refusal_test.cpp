// Opening anything that is not a healthy run store of a known version is refused with a message
// naming the file, and the file is left byte-for-byte unchanged.
#include <sqlite3.h>

#include <filesystem>
#include <map>

#include <sys/wait.h>
#include <unistd.h>

#include <gtest/gtest.h>

#include "compass/db/run_store.hpp"
#include "raw_sqlite.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

using test::raw_exec;
using test::TempDir;
namespace fs = std::filesystem;

/// A store holding one run of 40 positions x 50 samples, checkpointed into the main file.
fs::path make_store(const TempDir& dir, const std::string& name) {
  const auto file = dir / name;
  auto store = RunStore::open(file);
  const RunId run = test::begin_test_run(store);
  for (int i = 0; i < 40; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, 50));
  return file;
}

/// Every file of a directory with its bytes.
std::map<std::string, std::string> listing(const fs::path& dir) {
  std::map<std::string, std::string> out;
  for (const auto& e : fs::directory_iterator(dir)) out[e.path().filename().string()] = test::read_bytes(e.path());
  return out;
}

/// A message is one line of printable ASCII (the tests' file names are ASCII).
bool printable_line(const std::string& message) {
  for (unsigned char c : message)
    if (c < 0x20 || c >= 0x7F) return false;
  return true;
}

/// Both open modes refuse `file` with `kind`, name it in a printable one-line message, and leave
/// its directory as it was: the file byte for byte, and no -wal, -shm or -journal made beside it.
void expect_refused(const fs::path& file, DbErrorKind kind) {
  const auto before = listing(file.parent_path());
  for (auto mode : {RunStore::Mode::read_write, RunStore::Mode::read_only}) {
    try {
      RunStore::open(file, mode);
      ADD_FAILURE() << file << " was opened";
    } catch (const DbError& e) {
      EXPECT_EQ(e.kind(), kind) << e.what();
      EXPECT_NE(std::string(e.what()).find(file.string()), std::string::npos) << e.what();
      EXPECT_TRUE(printable_line(e.what())) << "not one printable line: " << e.what();
    }
    const auto after = listing(file.parent_path());
    EXPECT_EQ(after.size(), before.size()) << "files were created or removed beside the refused file";
    for (const auto& [name, bytes] : before) {
      const auto it = after.find(name);
      EXPECT_TRUE(it != after.end() && it->second == bytes) << name << " was modified or removed";
    }
  }
}

TEST(RunStoreRefusal, TextFile) {
  TempDir dir;
  const auto file = dir / "notes.txt";
  test::write_bytes(file, std::string(5000, 'x') + "\nheading_deg,pitch_deg,roll_deg\n");
  expect_refused(file, DbErrorKind::not_a_database);
}

TEST(RunStoreRefusal, ShortFile) {
  TempDir dir;
  const auto file = dir / "short.db";
  test::write_bytes(file, "SQLite format 3");
  expect_refused(file, DbErrorKind::not_a_database);
}

TEST(RunStoreRefusal, ForeignSqliteDatabase) {
  TempDir dir;
  const auto file = dir / "inventory.db";
  raw_exec(file, "CREATE TABLE parts(id INTEGER PRIMARY KEY, name TEXT); INSERT INTO parts(name) VALUES ('bolt');");
  expect_refused(file, DbErrorKind::foreign_database);
}

TEST(RunStoreRefusal, OtherApplicationId) {
  TempDir dir;
  const auto file = dir / "other-app.db";
  raw_exec(file, "PRAGMA application_id = 1234; CREATE TABLE t(x); DROP TABLE t;");
  expect_refused(file, DbErrorKind::foreign_database);
}

TEST(RunStoreRefusal, ForeignDatabaseInWalMode) {
  TempDir dir;
  const auto file = dir / "wal-foreign.db";
  raw_exec(file, "PRAGMA journal_mode = WAL; CREATE TABLE runs(id INTEGER PRIMARY KEY);");
  expect_refused(file, DbErrorKind::foreign_database);
}

TEST(RunStoreRefusal, ForeignDatabaseWithAHotJournalOfADeadWriter) {
  TempDir dir;
  const auto file = dir / "hot.db";
  raw_exec(file, "PRAGMA journal_mode = DELETE; CREATE TABLE t(x BLOB); "
                 "WITH RECURSIVE c(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM c WHERE i < 300) "
                 "INSERT INTO t SELECT randomblob(1000) FROM c;");
  // A writer that dies inside a transaction whose pages spilled into the file.
  const pid_t pid = ::fork();
  if (pid == 0) {
    sqlite3* db = nullptr;
    sqlite3_open(file.c_str(), &db);
    sqlite3_exec(db, "PRAGMA cache_size = 2; BEGIN; UPDATE t SET x = randomblob(1000);", nullptr, nullptr, nullptr);
    ::_exit(0);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  ASSERT_TRUE(fs::exists(file.string() + "-journal")) << "no hot journal was produced";
  const std::string journal = test::read_bytes(file.string() + "-journal");
  const std::string before = test::read_bytes(file);
  for (auto mode : {RunStore::Mode::read_write, RunStore::Mode::read_only}) {
    try {
      RunStore::open(file, mode);
      ADD_FAILURE() << "opened";
    } catch (const DbError& e) {
      EXPECT_TRUE(e.kind() == DbErrorKind::damaged || e.kind() == DbErrorKind::foreign_database) << e.what();
      EXPECT_NE(std::string(e.what()).find(file.string()), std::string::npos) << e.what();
    }
  }
  EXPECT_EQ(test::read_bytes(file), before);
  EXPECT_EQ(test::read_bytes(file.string() + "-journal"), journal);
}

TEST(RunStoreRefusal, NewerSchemaVersion) {
  TempDir dir;
  const auto file = make_store(dir, "newer.db");
  raw_exec(file, "PRAGMA user_version = " + std::to_string(kSchemaVersion + 1));
  expect_refused(file, DbErrorKind::schema_too_new);
}

TEST(RunStoreRefusal, StoreWithMissingTable) {
  TempDir dir;
  const auto file = dir / "missing-table.db";
  raw_exec(file, "PRAGMA application_id = " + std::to_string(kApplicationId) +
                     "; PRAGMA user_version = 1; CREATE TABLE runs(id INTEGER PRIMARY KEY);");
  expect_refused(file, DbErrorKind::damaged);
}

TEST(RunStoreRefusal, TruncatedStore) {
  TempDir dir;
  const auto file = make_store(dir, "truncated.db");
  const auto size = fs::file_size(file);
  ASSERT_GT(size, 64u * 1024);
  fs::resize_file(file, (size / 2) / 4096 * 4096);  // page-aligned: looks like a valid size
  expect_refused(file, DbErrorKind::damaged);
  fs::resize_file(file, size / 3 + 123);  // mid-page
  expect_refused(file, DbErrorKind::damaged);
}

TEST(RunStoreRefusal, GarbledPagesInTheMiddle) {
  TempDir dir;
  const auto file = make_store(dir, "garbled.db");
  std::string bytes = test::read_bytes(file);
  std::mt19937 rng(42);
  const std::size_t page = (bytes.size() / 2) / 4096 * 4096;
  for (std::size_t i = page; i < page + 4096; ++i) bytes[i] = static_cast<char>(rng());
  test::write_bytes(file, bytes);
  expect_refused(file, DbErrorKind::damaged);
}

TEST(RunStoreRefusal, GarbledHeader) {
  TempDir dir;
  const auto file = make_store(dir, "garbled-header.db");
  std::string bytes = test::read_bytes(file);
  for (int i = 0; i < 16; ++i) bytes[static_cast<std::size_t>(i)] = static_cast<char>(0xA5);
  test::write_bytes(file, bytes);
  expect_refused(file, DbErrorKind::not_a_database);
}

// The names and statements of a garbled schema reach SQLite's messages: control characters
// and bytes that are not UTF-8 are escaped, the message stays one printable line.
TEST(RunStoreRefusal, GarbledSchemaIsReportedInOnePrintableLine) {
  TempDir dir;
  const auto file = make_store(dir, "garbled-schema.db");
  std::string bytes = test::read_bytes(file);
  const std::string sql = "CREATE TABLE events (";
  const auto at = bytes.find(sql);
  ASSERT_NE(at, std::string::npos);
  const std::string garbage = "\x1b[2J\n\xff\xfe\x01";
  bytes.replace(at + 13, garbage.size(), garbage);  // the table name inside the statement
  test::write_bytes(file, bytes);
  expect_refused(file, DbErrorKind::damaged);
}

TEST(RunStoreRefusal, Directory) {
  TempDir dir;
  try {
    RunStore::open(dir.path());
    ADD_FAILURE() << "a directory was opened";
  } catch (const DbError& e) {
    EXPECT_EQ(e.kind(), DbErrorKind::not_a_database);
  }
}

TEST(RunStoreRefusal, HealthyStoreStillOpensAfterTheChecks) {
  TempDir dir;
  const auto file = make_store(dir, "healthy.db");
  auto store = RunStore::open(file);
  EXPECT_EQ(store.integrity_check(), "ok");
  EXPECT_EQ(store.sample_count(store.runs().at(0).id), 2000u);
}

}  // namespace
}  // namespace compass::db
