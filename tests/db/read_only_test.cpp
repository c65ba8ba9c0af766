// Stores this process cannot write: a directory it may not write (as an unprivileged user, since
// root ignores permission bits) and a read-only mount (a bind mount in a mount namespace of its
// own). Readers must see every committed transaction or fail with one clear line, never show
// stale data, and never create anything beside the store; a writer must be refused in one line
// that names the file and the cause.
//
// Each case runs in a child process that first makes sure it really cannot create a file in the
// store's directory, then reports what it read as text for the test to compare.
#include <fcntl.h>
#include <grp.h>
#include <sched.h>
#include <sys/mount.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <functional>
#include <map>
#include <string>

#include <gtest/gtest.h>

#include "compass/db/run_store.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

namespace fs = std::filesystem;
using test::TempDir;

constexpr int kSkip = 77;  ///< exit status of a child that could not set up the condition
constexpr uid_t kNobody = 65534;

enum class Denial {
  directory_permissions,  ///< the directory is 0555 and the reader is not its owner nor root
  read_only_mount,        ///< the directory is a read-only bind mount
};

std::string describe(Denial d) { return d == Denial::directory_permissions ? "permissions" : "read-only mount"; }

struct ChildReport {
  bool skipped = false;
  std::string text;  ///< what the child printed: its report, or why it skipped
};

/// Writes the whole string to fd (the child's report).
void write_all(int fd, const std::string& s) {
  std::size_t done = 0;
  while (done < s.size()) {
    const ssize_t n = ::write(fd, s.data() + done, s.size() - done);
    if (n <= 0) return;
    done += static_cast<std::size_t>(n);
  }
}

/// In the child: makes `dir` unwritable for this process, or returns why it cannot.
std::string deny_writes(const fs::path& dir, Denial how) {
  if (how == Denial::directory_permissions) {
    if (::geteuid() == 0) {  // root ignores permission bits: read as nobody
      if (::setgroups(0, nullptr) != 0 || ::setgid(kNobody) != 0 || ::setuid(kNobody) != 0)
        return std::string("cannot become an unprivileged user: ") + std::strerror(errno);
    }
    return {};
  }
  if (::geteuid() != 0) {
    const uid_t uid = ::geteuid();
    const gid_t gid = ::getegid();
    if (::unshare(CLONE_NEWUSER | CLONE_NEWNS) != 0)
      return std::string("no user and mount namespace: ") + std::strerror(errno);
    auto put = [](const char* file, const std::string& text) {
      const int fd = ::open(file, O_WRONLY);
      if (fd < 0) return false;
      const bool ok = ::write(fd, text.data(), text.size()) == static_cast<ssize_t>(text.size());
      ::close(fd);
      return ok;
    };
    if (!put("/proc/self/setgroups", "deny") || !put("/proc/self/uid_map", "0 " + std::to_string(uid) + " 1") ||
        !put("/proc/self/gid_map", "0 " + std::to_string(gid) + " 1"))
      return "cannot map the user namespace";
  } else if (::unshare(CLONE_NEWNS) != 0) {
    return std::string("no mount namespace: ") + std::strerror(errno);
  }
  if (::mount(nullptr, "/", nullptr, MS_REC | MS_PRIVATE, nullptr) != 0 ||
      ::mount(dir.c_str(), dir.c_str(), nullptr, MS_BIND, nullptr) != 0 ||
      ::mount(nullptr, dir.c_str(), nullptr, MS_REMOUNT | MS_BIND | MS_RDONLY, nullptr) != 0)
    return std::string("cannot make a read-only bind mount: ") + std::strerror(errno);
  return {};
}

/// Runs `body` in a child process that cannot write `dir` and returns what it reported. The
/// directory is 0555 for the duration (both kinds of denial), and the child checks that it
/// really cannot create a file there before it runs `body`.
ChildReport run_denied(const fs::path& dir, Denial how, const std::function<std::string()>& body) {
  fs::permissions(dir, fs::perms::owner_read | fs::perms::owner_exec | fs::perms::group_read | fs::perms::group_exec |
                           fs::perms::others_read | fs::perms::others_exec);
  int fds[2];
  if (::pipe(fds) != 0) return {true, "no pipe"};
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::close(fds[0]);
    std::string result = deny_writes(dir, how);
    int status = 0;
    if (!result.empty()) {
      status = kSkip;
    } else {
      const fs::path probe = dir / "probe";
      const int fd = ::open(probe.c_str(), O_CREAT | O_EXCL | O_WRONLY, 0644);
      if (fd >= 0) {
        ::close(fd);
        ::unlink(probe.c_str());
        result = "SETUP FAILED: the directory is still writable";
      } else {
        try {
          result = body();
        } catch (const std::exception& e) {
          result = std::string("exception: ") + e.what();
        }
      }
    }
    write_all(fds[1], result);
    ::close(fds[1]);
    ::_exit(status);
  }
  ::close(fds[1]);
  std::string text;
  char buf[4096];
  for (ssize_t n; (n = ::read(fds[0], buf, sizeof buf)) > 0;) text.append(buf, static_cast<std::size_t>(n));
  ::close(fds[0]);
  int status = 0;
  ::waitpid(pid, &status, 0);
  fs::permissions(dir, fs::perms::owner_all | fs::perms::group_read | fs::perms::group_exec | fs::perms::others_read |
                           fs::perms::others_exec);
  return {WIFEXITED(status) && WEXITSTATUS(status) == kSkip, text};
}

std::map<std::string, std::string> listing(const fs::path& dir) {
  std::map<std::string, std::string> out;
  for (const auto& e : fs::directory_iterator(dir)) out[e.path().filename().string()] = test::read_bytes(e.path());
  return out;
}

/// What a reader sees of a store: its runs, positions, samples, their hash and the integrity.
std::string read_report(const RunStore& store) {
  std::string out;
  for (const auto& run : store.runs()) {
    out += "run " + std::to_string(run.id) + " " + run.unit_serial + " " + to_string(run.state) + " positions " +
           std::to_string(store.positions(run.id).size()) + " samples " + std::to_string(store.sample_count(run.id)) +
           " sha " + store.samples_sha256(run.id) + "\n";
  }
  return out + "integrity " + store.integrity_check();
}

std::string read_report(const fs::path& file) { return read_report(RunStore::open_read_only(file)); }

/// The error a call gives: "kind: message", or "no error".
std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const DbError& e) {
    return std::string(to_string(e.kind())) + ": " + e.what();
  }
  return "no error";
}

constexpr int kPositions = 6;
constexpr int kSamples = 8;

/// A closed store (WAL checkpointed and removed) holding one run of kPositions positions.
fs::path closed_store(const TempDir& dir, std::string& expected) {
  const auto file = dir / "line.db";
  auto store = RunStore::open(file);
  const RunId run = test::begin_test_run(store);
  for (int i = 0; i < kPositions; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, kSamples));
  store.set_run_state(run, RunState::completed);
  expected = read_report(store);
  return file;
}

/// A store whose writer died with transactions in its WAL: the main file holds the run's first
/// two positions, the WAL the rest and the completion. Leaves -wal and -shm.
fs::path store_with_pending_wal(const TempDir& dir, std::string& expected) {
  const auto file = dir / "pending.db";
  RunId run = 0;
  {
    auto store = RunStore::open(file);
    run = test::begin_test_run(store);
    for (int i = 0; i < 2; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, kSamples));
  }  // closed: checkpointed into the file
  const pid_t pid = ::fork();
  if (pid == 0) {
    auto store = RunStore::open(file);
    for (int i = 2; i < kPositions; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, kSamples));
    store.set_run_state(run, RunState::completed);
    ::_exit(0);  // dies without closing: no checkpoint
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  // The expected view, from a copy: a reader here would leave files of its own.
  const auto copy_dir = dir.path().parent_path() / (dir.path().filename().string() + "-copy");
  fs::create_directories(copy_dir);
  for (const char* suffix : {"", "-wal", "-shm"})
    fs::copy_file(file.string() + suffix, copy_dir / (file.filename().string() + suffix));
  expected = read_report(copy_dir / file.filename());
  fs::remove_all(copy_dir);
  return file;
}

class ReadOnlyStore : public ::testing::TestWithParam<Denial> {};

TEST_P(ReadOnlyStore, AClosedStoreIsReadInFullAndNothingIsCreatedBesideIt) {
  TempDir dir;
  std::string expected;
  const auto file = closed_store(dir, expected);
  ASSERT_NE(expected.find("positions 6 samples 48"), std::string::npos) << expected;
  const auto before = listing(dir.path());
  ASSERT_EQ(before.size(), 1u);
  const auto report = run_denied(dir.path(), GetParam(), [&] { return read_report(file); });
  if (report.skipped) GTEST_SKIP() << describe(GetParam()) << ": " << report.text;
  EXPECT_EQ(report.text, expected);
  EXPECT_EQ(listing(dir.path()), before);
}

TEST_P(ReadOnlyStore, APendingWalIsReadThroughItsShmIndex) {
  TempDir dir;
  std::string expected;
  const auto file = store_with_pending_wal(dir, expected);
  ASSERT_GT(fs::file_size(file.string() + "-wal"), 0u);
  ASSERT_TRUE(fs::exists(file.string() + "-shm"));
  ASSERT_NE(expected.find("completed positions 6 samples 48"), std::string::npos) << expected;
  const auto before = listing(dir.path());
  const auto report = run_denied(dir.path(), GetParam(), [&] { return read_report(file); });
  if (report.skipped) GTEST_SKIP() << describe(GetParam()) << ": " << report.text;
  EXPECT_EQ(report.text, expected);  // the WAL's transactions included
  EXPECT_EQ(listing(dir.path()).size(), before.size());
  EXPECT_EQ(test::read_bytes(file), before.at("pending.db"));
  EXPECT_EQ(test::read_bytes(file.string() + "-wal"), before.at("pending.db-wal"));
}

TEST_P(ReadOnlyStore, APendingWalWithoutShmIsAClearErrorNotStaleData) {
  TempDir dir;
  std::string expected;
  const auto file = store_with_pending_wal(dir, expected);
  fs::remove(file.string() + "-shm");
  const auto before = listing(dir.path());
  const auto report = run_denied(dir.path(), GetParam(), [&] {
    return error_of([&] { read_report(file); });
  });
  if (report.skipped) GTEST_SKIP() << describe(GetParam()) << ": " << report.text;
  EXPECT_EQ(report.text.rfind("read_only: " + file.string() + ": cannot read the run store here", 0), 0u) << report.text;
  EXPECT_NE(report.text.find(file.string() + "-wal"), std::string::npos) << report.text;
  EXPECT_EQ(report.text.find('\n'), std::string::npos) << report.text;
  EXPECT_EQ(listing(dir.path()), before);
}

TEST_P(ReadOnlyStore, AShmLeftWithoutWalDoesNotStopAReader) {
  TempDir dir;
  std::string expected;
  const auto file = closed_store(dir, expected);
  test::write_bytes(file.string() + "-shm", std::string(32768, '\0'));  // a reader's leftover
  const auto before = listing(dir.path());
  const auto report = run_denied(dir.path(), GetParam(), [&] { return read_report(file); });
  if (report.skipped) GTEST_SKIP() << describe(GetParam()) << ": " << report.text;
  EXPECT_EQ(report.text, expected);
  EXPECT_EQ(listing(dir.path()), before);
}

TEST_P(ReadOnlyStore, AWriterIsRefusedInOneLineNamingTheFileAndTheCause) {
  TempDir dir;
  std::string expected;
  const auto file = closed_store(dir, expected);
  const auto before = listing(dir.path());
  const auto report = run_denied(dir.path(), GetParam(), [&] {
    return error_of([&] {
      auto store = RunStore::open(file);
      test::begin_test_run(store, "U-0002");
    });
  });
  if (report.skipped) GTEST_SKIP() << describe(GetParam()) << ": " << report.text;
  EXPECT_EQ(report.text.rfind("read_only: " + file.string() + ": the run store is read-only: ", 0), 0u) << report.text;
  for (const char* sql : {"INSERT", "SELECT", "PRAGMA", "\n"}) EXPECT_EQ(report.text.find(sql), std::string::npos) << report.text;
  EXPECT_EQ(listing(dir.path()), before);
}

TEST_P(ReadOnlyStore, ANewStoreCannotBeCreatedAndTheMessageSaysWhy) {
  TempDir dir;
  const auto file = dir / "new.db";
  const auto report = run_denied(dir.path(), GetParam(), [&] { return error_of([&] { RunStore::open(file); }); });
  if (report.skipped) GTEST_SKIP() << describe(GetParam()) << ": " << report.text;
  EXPECT_EQ(report.text.rfind("read_only: " + file.string() + ": cannot create the run store: the directory ", 0), 0u)
      << report.text;
  EXPECT_TRUE(fs::is_empty(dir.path()));
}

INSTANTIATE_TEST_SUITE_P(Denials, ReadOnlyStore,
                         ::testing::Values(Denial::directory_permissions, Denial::read_only_mount),
                         [](const auto& info) {
                           return info.param == Denial::directory_permissions ? std::string("DirectoryPermissions")
                                                                              : std::string("ReadOnlyMount");
                         });

// A file that is not writable in a directory that is: readers use ordinary shared reads; a
// writer is refused in one line.
TEST(ReadOnlyStoreFile, AReadOnlyFileIsReadAndRefusedToWriters) {
  TempDir dir;
  std::string expected;
  const auto file = closed_store(dir, expected);
  fs::permissions(file, fs::perms::owner_read | fs::perms::group_read | fs::perms::others_read);
  fs::permissions(dir.path(), fs::perms::all);  // a directory everyone may write
  const std::string before = test::read_bytes(file);
  int fds[2];
  ASSERT_EQ(::pipe(fds), 0);
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::close(fds[0]);
    std::string result;
    if (::geteuid() == 0 && (::setgroups(0, nullptr) != 0 || ::setgid(kNobody) != 0 || ::setuid(kNobody) != 0)) {
      result = "SETUP FAILED: cannot become an unprivileged user";
    } else {
      result = read_report(file) + "\n" + error_of([&] { RunStore::open(file); });
    }
    write_all(fds[1], result);
    ::_exit(0);
  }
  ::close(fds[1]);
  std::string text;
  char buf[4096];
  for (ssize_t n; (n = ::read(fds[0], buf, sizeof buf)) > 0;) text.append(buf, static_cast<std::size_t>(n));
  ::close(fds[0]);
  ::waitpid(pid, nullptr, 0);
  EXPECT_EQ(text.rfind(expected + "\n", 0), 0u) << text;
  EXPECT_NE(text.find("read_only: " + file.string() + ": the run store is read-only: the file is not writable"),
            std::string::npos)
      << text;
  EXPECT_EQ(test::read_bytes(file), before);
}

}  // namespace
}  // namespace compass::db
