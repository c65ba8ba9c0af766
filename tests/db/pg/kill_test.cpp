// Sync interrupted at any moment: `compass-rig sync` SIGKILLed at random points, and the server
// stopped (immediate shutdown, as a crash) in the middle of a sync and started again. Each time
// the line store must hold only complete runs, each exactly once, and a rerun must complete it.
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <map>
#include <random>
#include <thread>

#include "line_store_support.hpp"

namespace compass::db {
namespace {

using test::UnitRun;

struct Child {
  pid_t pid = -1;
  int out = -1;  ///< its stdout
  int err = -1;  ///< its stderr
};

/// Starts `compass-rig sync` on `stores`.
Child spawn_sync(const std::vector<std::filesystem::path>& stores, const std::string& conninfo) {
  std::vector<std::string> args = {COMPASS_RIG_EXE, "sync"};
  for (const auto& s : stores) args.insert(args.end(), {"--db", s.string()});
  args.insert(args.end(), {"--pg", conninfo});
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  int out[2], err[2];
  if (::pipe(out) != 0 || ::pipe(err) != 0) return {};
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::dup2(out[1], STDOUT_FILENO);
    ::dup2(err[1], STDERR_FILENO);
    ::close(out[0]);
    ::close(out[1]);
    ::close(err[0]);
    ::close(err[1]);
    ::execv(COMPASS_RIG_EXE, argv.data());
    ::_exit(127);
  }
  ::close(out[1]);
  ::close(err[1]);
  return {pid, out[0], err[0]};
}

/// Reads lines from `fd` until `lines` lines starting with "copied " were read; false at EOF.
bool read_copied_lines(int fd, int lines) {
  std::string buffer;
  int seen = 0;
  char c;
  while (seen < lines) {
    const ssize_t n = ::read(fd, &c, 1);
    if (n <= 0) return false;
    buffer.push_back(c);
    if (c == '\n') {
      if (buffer.rfind("copied ", 0) == 0) ++seen;
      buffer.clear();
    }
  }
  return true;
}

std::string read_all(int fd) {
  std::string out;
  char buf[4096];
  for (ssize_t n; (n = ::read(fd, buf, sizeof buf)) > 0;) out.append(buf, static_cast<std::size_t>(n));
  return out;
}

int wait_exit(pid_t pid) {
  int status = 0;
  ::waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

std::vector<std::filesystem::path> make_stores(const test::TempDir& dir, int stores, int runs) {
  std::vector<std::filesystem::path> files;
  for (int s = 0; s < stores; ++s) {
    const std::string station = "st" + std::to_string(s + 1);
    files.push_back(dir / (station + ".db"));
    auto store = RunStore::open(files.back());
    for (int k = 0; k < runs; ++k) {
      UnitRun u;
      u.serial = station + "-" + std::to_string(k);
      u.seed = static_cast<std::uint64_t>(1000 * s + k);
      u.signed_certificate = k % 2 == 0;
      test::record_station_run(store, station, u);
    }
  }
  return files;
}

/// Every run in the line store is complete and hashes to its station's samples; returns how
/// many there are.
std::int64_t check_consistent(const std::string& conninfo, const std::vector<std::filesystem::path>& stores) {
  std::optional<pg::LineStore> connected;
  try {
    connected.emplace(pg::LineStore::connect(conninfo));
  } catch (const pg::PgError& e) {
    // Killed before the schema's transaction committed: nothing at all is there.
    EXPECT_EQ(e.kind(), pg::PgErrorKind::no_line_store) << e.what();
    EXPECT_EQ(test::pg_exec(conninfo, "SELECT count(*) FROM pg_class WHERE relnamespace = "
                                                   "'public'::regnamespace"),
              "0");
    return 0;
  }
  const auto& line = *connected;
  EXPECT_TRUE(line.incomplete_runs().empty());
  // Samples have no key of their own (the run's key guards them): none is there twice.
  EXPECT_EQ(test::pg_exec(conninfo, "SELECT count(*) FROM (SELECT 1 FROM samples GROUP BY run_id, phase, idx, ordinal "
                                    "HAVING count(*) > 1) d"),
            "0");
  std::map<std::string, const std::filesystem::path*> by_id;
  std::vector<RunStore> open;
  for (const auto& s : stores) open.push_back(RunStore::open_read_only(s));
  for (const auto& r : line.line_data().runs) {
    const RunStore* store = nullptr;
    for (const auto& o : open)
      if (o.store_id() == r.store_id) store = &o;
    if (store == nullptr) {
      ADD_FAILURE() << "a run of an unknown store " << r.store_id;
      continue;
    }
    EXPECT_EQ(line.samples_sha256(r.line_run_id), store->samples_sha256(r.run_id)) << r.unit_serial;
    EXPECT_TRUE(r.certificate.has_value()) << r.unit_serial << ": copied without its certificate";
  }
  return line.counts().runs;
}

TEST(LineSyncKill, SyncKilledAtRandomMomentsLeavesOnlyWholeRunsAndARerunCompletesIt) {
  COMPASS_REQUIRE_POSTGRES();
  test::TempDir dir;
  const auto stores = make_stores(dir, 3, 10);
  std::mt19937 rng(20261215);
  constexpr int kTrials = 8;
  int killed_mid_sync = 0;
  for (int trial = 0; trial < kTrials; ++trial) {
    const std::string conninfo = test::shared_server().create_database();
    // Up to two kills per trial, each after a random number of copied runs plus a random delay.
    for (int kill = 0; kill < 2; ++kill) {
      Child child = spawn_sync(stores, conninfo);
      ASSERT_GT(child.pid, 0);
      const int after = std::uniform_int_distribution<int>(0, 12)(rng);
      const bool running = read_copied_lines(child.out, after);
      // Where exactly the kill lands inside the next run's transaction (or between runs).
      std::this_thread::sleep_for(std::chrono::microseconds(std::uniform_int_distribution<int>(0, 20000)(rng)));
      ::kill(child.pid, SIGKILL);
      const int code = wait_exit(child.pid);
      ::close(child.out);
      ::close(child.err);
      killed_mid_sync += running && code == 128 + SIGKILL;
      const std::int64_t runs = check_consistent(conninfo, stores);
      EXPECT_LE(runs, 30);
      if (HasFailure()) return;
    }
    pg::Replicator replicator(conninfo);
    std::size_t copied = 0;
    for (const auto& s : stores) copied += replicator.sync_once(s).copied.size();
    EXPECT_EQ(check_consistent(conninfo, stores), 30) << "trial " << trial;
    for (const auto& s : stores) test::expect_line_store_holds(conninfo, s);
    EXPECT_EQ(test::shared_server().exec(conninfo, "SELECT count(*) FROM (SELECT DISTINCT store_id, local_run_id FROM runs) k"),
              "30");
    for (const auto& s : stores) EXPECT_EQ(replicator.sync_once(s).copied.size(), 0u);
  }
  EXPECT_GE(killed_mid_sync, kTrials) << "too few kills landed while sync was copying";
}

TEST(LineSyncKill, TheServerStoppedDuringASyncThenStartedAgainLosesNothingAndDoublesNothing) {
  COMPASS_REQUIRE_POSTGRES();
  test::PgServer server;  // its own: this test stops it
  const std::string conninfo = server.create_database();
  test::TempDir dir;
  const auto stores = make_stores(dir, 2, 8);
  for (int round = 0; round < 2; ++round) {
    Child child = spawn_sync(stores, conninfo);
    ASSERT_GT(child.pid, 0);
    if (round == 0) {
      ASSERT_TRUE(read_copied_lines(child.out, 3));
      // Hold the sync where it is, take the server down as a crash would, let the sync go on.
      ::kill(child.pid, SIGSTOP);
      server.stop(true);
      ::kill(child.pid, SIGCONT);
      read_all(child.out);
      const std::string err = read_all(child.err);
      EXPECT_EQ(wait_exit(child.pid), 75) << err;
      EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
      EXPECT_NE(err.find("run sync again later"), std::string::npos) << err;
      server.start();
      EXPECT_LT(check_consistent(conninfo, stores), 16);
    } else {
      const std::string out = read_all(child.out);
      const std::string err = read_all(child.err);
      EXPECT_EQ(wait_exit(child.pid), 0) << err;
      EXPECT_NE(out.find("already in the line store"), std::string::npos) << out;
    }
    ::close(child.out);
    ::close(child.err);
  }
  EXPECT_EQ(check_consistent(conninfo, stores), 16);
  for (const auto& s : stores) test::expect_line_store_holds(conninfo, s);
}

}  // namespace
}  // namespace compass::db
