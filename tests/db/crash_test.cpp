// Crash safety on a real file: a writer process is SIGKILLed at random moments (while creating
// the store, beginning the run, in the middle of a position's transaction, while completing);
// afterwards the store must open, pass integrity_check, hold only complete positions with exact
// values, among them every position the writer had reported committed, and a new writer must
// resume the run and finish it with every position exactly once. Twice: a writer committing
// position by position, and one handing every position to a group-commit RecordWriter.
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <map>
#include <random>
#include <set>
#include <sstream>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "compass/db/run_store.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

const char* const kSerial = "KILL-0001";

/// What a writer process is asked to record, and how.
struct Plan {
  int calibration_positions = 16;
  int verification_positions = 8;
  int samples = 20;
  bool group_commit = false;
  int total() const { return calibration_positions + verification_positions; }
};

struct Writer {
  pid_t pid = -1;
  int stdout_fd = -1;  ///< the writer prints "run N" once its run is begun
  std::set<std::pair<int, int>> acknowledged;  ///< (phase, index) of every "pos" line read
  RunId run = 0;                               ///< from its "run N" line
};

/// Starts a writer process. With a `barrier` pipe, the writer waits until its write end is
/// closed (by the test, in every process) before it opens the store.
Writer spawn_writer(const std::filesystem::path& db, const Plan& plan, const std::string& serial = kSerial,
                    const int* barrier = nullptr) {
  int fds[2];
  if (::pipe(fds) != 0) return {};
  const pid_t pid = ::fork();
  if (pid == 0) {
    std::vector<std::string> args = {COMPASS_DB_WRITER,
                                     db.string(),
                                     serial,
                                     std::to_string(plan.calibration_positions),
                                     std::to_string(plan.verification_positions),
                                     std::to_string(plan.samples)};
    if (plan.group_commit) args.push_back("group");
    if (barrier) {
      ::close(barrier[1]);
      args.push_back("wait-fd=" + std::to_string(barrier[0]));
    }
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    ::dup2(fds[1], STDOUT_FILENO);
    ::close(fds[0]);
    ::close(fds[1]);
    ::execv(COMPASS_DB_WRITER, argv.data());
    ::_exit(127);
  }
  ::close(fds[1]);
  return {pid, fds[0], {}, 0};
}

/// Blocks until the writer prints a line starting with `prefix` ("run " once its run is begun,
/// "done" once it is completed); false if it exited first.
bool wait_line(Writer& w, const std::string& prefix) {
  std::string line;
  char c = 0;
  while (::read(w.stdout_fd, &c, 1) == 1) {
    if (c != '\n') {
      line.push_back(c);
      continue;
    }
    if (line.rfind("pos ", 0) == 0) {
      std::istringstream in(line.substr(4));
      int phase = -1, index = -1;
      in >> phase >> index;
      w.acknowledged.insert({phase, index});
    }
    if (line.rfind("run ", 0) == 0) w.run = std::stoll(line.substr(4));
    if (line.rfind(prefix, 0) == 0) return true;
    line.clear();
  }
  return false;
}

int wait_exit(Writer& w) {
  int status = 0;
  ::waitpid(w.pid, &status, 0);
  ::close(w.stdout_fd);
  return status;
}

int wait_exit(Writer&& w) { return wait_exit(w); }

/// Checks the invariants of a store a writer may have died on, among them that every position
/// the writer acknowledged is there; returns how many positions it holds.
std::size_t check_store_after_crash(const std::filesystem::path& db, const Plan& plan,
                                    const std::set<std::pair<int, int>>& acknowledged) {
  auto store = RunStore::open(db);  // must not be refused
  EXPECT_EQ(store.integrity_check(), "ok");
  const auto runs = store.runs(kSerial);
  EXPECT_LE(runs.size(), 1u);
  std::size_t positions = 0;
  std::set<std::pair<int, int>> held;
  for (const auto& run : runs) {
    for (const auto& p : store.positions(run.id)) {
      ++positions;
      held.insert({p.phase == Phase::calibration ? 0 : 1, p.index});
      const auto expected = test::expected_position(p.phase, p.index, plan.samples);
      EXPECT_EQ(p.samples.size(), expected.samples.size()) << "incomplete position " << p.index;
      EXPECT_EQ(p.truth_heading_deg, expected.truth_heading_deg);
      for (std::size_t k = 0; k < std::min(p.samples.size(), expected.samples.size()); ++k)
        EXPECT_TRUE(test::same_sample(p.samples[k], expected.samples[k]));
    }
  }
  for (const auto& a : acknowledged)
    EXPECT_TRUE(held.count(a)) << "acknowledged position " << a.first << " " << a.second << " was lost";
  return positions;
}

void kill_writers_and_resume(const Plan& plan, int trials) {
  test::TempDir dir;
  // An empty store to start most trials from; every fourth trial starts without a file and is
  // killed at any moment (creation, open, begin, recording, completion); the others are killed
  // after a random number of committed positions, inside the next position's transaction.
  const auto empty_store = dir / "template.db";
  RunStore::open(empty_store);
  // Time one undisturbed writer, so kill moments spread over its whole life (from the start,
  // and from the moment its run is begun).
  std::filesystem::copy_file(empty_store, dir / "timing.db");
  const auto t0 = std::chrono::steady_clock::now();
  Writer timing = spawn_writer(dir / "timing.db", plan);
  ASSERT_TRUE(wait_line(timing, "run "));
  const auto t1 = std::chrono::steady_clock::now();
  ASSERT_TRUE(wait_line(timing, "done"));
  const auto t2 = std::chrono::steady_clock::now();
  ASSERT_EQ(wait_exit(timing), 0);
  const auto t3 = std::chrono::steady_clock::now();
  const double life_us = std::chrono::duration<double, std::micro>(t3 - t0).count();
  const double run_us = std::chrono::duration<double, std::micro>(t2 - t1).count();

  std::mt19937_64 rng(20261213);
  std::uniform_real_distribution<double> any_moment(0.0, 1.1 * life_us);
  const int total = plan.total();
  const double commit_us = run_us / total;
  std::uniform_real_distribution<double> commit_moment(0.0, commit_us);
  std::uniform_int_distribution<int> committed_before_kill(1, total - 1);
  int killed_mid_run = 0;
  for (int trial = 0; trial < trials; ++trial) {
    SCOPED_TRACE("trial " + std::to_string(trial));
    const auto db = dir / ("kill-" + std::to_string(trial) + ".db");
    if (trial % 4 != 0) std::filesystem::copy_file(empty_store, db);
    const int kills = 1 + trial % 2;  // odd trials also kill the resuming writer
    bool finished = false;
    for (int k = 0; k < kills && !finished; ++k) {
      Writer w = spawn_writer(db, plan);
      // Every fourth trial: any moment of the writer's life (creation, open, begin); else a
      // moment while it records positions.
      if (trial % 4 == 0) {
        std::this_thread::sleep_for(std::chrono::microseconds(static_cast<long>(any_moment(rng))));
      } else if (wait_line(w, "run ")) {
        // After a random number of committed positions, at a random moment of the next one.
        const int n = committed_before_kill(rng);
        bool alive = true;
        for (int c = 0; c < n && alive; ++c) alive = wait_line(w, "pos ");
        std::this_thread::sleep_for(std::chrono::microseconds(static_cast<long>(commit_moment(rng))));
      }
      ::kill(w.pid, SIGKILL);
      const int status = wait_exit(w);
      ASSERT_TRUE((WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL) ||
                  (WIFEXITED(status) && WEXITSTATUS(status) == 0))
          << "writer failed on its own, status " << status;
      finished = WIFEXITED(status);  // the kill came after the writer had completed the run
      if (!std::filesystem::exists(db)) continue;  // killed before the store was created
      const std::size_t held = check_store_after_crash(db, plan, w.acknowledged);
      const auto latest = RunStore::open(db, RunStore::Mode::read_only).latest_run(kSerial);
      finished = finished || (latest && latest->state == RunState::completed);
      if (held > 0 && held < static_cast<std::size_t>(total)) ++killed_mid_run;
    }
    // Resume to the end.
    if (!finished) {
      ASSERT_EQ(wait_exit(spawn_writer(db, plan)), 0);
    }
    auto store = RunStore::open(db, RunStore::Mode::read_only);
    EXPECT_EQ(store.integrity_check(), "ok");
    const auto runs = store.runs(kSerial);
    ASSERT_EQ(runs.size(), 1u);
    EXPECT_EQ(runs[0].state, RunState::completed);
    std::map<std::pair<Phase, int>, int> seen;
    for (const auto& p : store.positions(runs[0].id)) {
      ++seen[{p.phase, p.index}];
      EXPECT_EQ(p.samples.size(), static_cast<std::size_t>(plan.samples));
    }
    EXPECT_EQ(seen.size(), static_cast<std::size_t>(total));
    for (const auto& [key, count] : seen) EXPECT_EQ(count, 1);
    for (int i = 0; i < plan.calibration_positions; ++i) EXPECT_EQ((seen[{Phase::calibration, i}]), 1);
    for (int i = 0; i < plan.verification_positions; ++i) EXPECT_EQ((seen[{Phase::verification, i}]), 1);
    EXPECT_EQ(store.sample_count(runs[0].id), static_cast<std::size_t>(total * plan.samples));
  }
  // The kills must actually have hit writers in the middle of their runs.
  EXPECT_GE(killed_mid_run, trials / 3) << "life " << life_us << " us";
  std::printf("killed %d writers in the middle of a run (writer life %.0f ms)\n", killed_mid_run,
              life_us / 1000.0);
}

}  // namespace

// A kill during a checkpoint: SQLite writes page 1 (whose header holds the new page count)
// before the pages that extend the file, so the file is shorter than its header says while the
// WAL still holds every committed frame. That store is whole and must open, not be refused.
TEST(RunStoreCrash, AKillDuringACheckpointLeavesAShortFileThatRecoversFromItsWal) {
  test::TempDir dir;
  const auto db = dir / "checkpoint.db";
  RunStore::open(db);  // created, checkpointed: the file holds the schema only
  constexpr int kPositions = 30;
  const pid_t pid = ::fork();
  if (pid == 0) {  // a writer that dies with everything in its WAL
    auto store = RunStore::open(db);
    const RunId run = test::begin_test_run(store, kSerial);
    for (int i = 0; i < kPositions; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, 20));
    ::_exit(0);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  ASSERT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0);
  // The first step of the checkpoint that never finished: the newest page 1 of the WAL.
  const std::string wal = test::read_bytes(db.string() + "-wal");
  ASSERT_GT(wal.size(), 32u);
  const auto be32 = [](const std::string& b, std::size_t at) {
    return (std::uint32_t(static_cast<unsigned char>(b[at])) << 24) |
           (std::uint32_t(static_cast<unsigned char>(b[at + 1])) << 16) |
           (std::uint32_t(static_cast<unsigned char>(b[at + 2])) << 8) | std::uint32_t(static_cast<unsigned char>(b[at + 3]));
  };
  const std::size_t page_size = be32(wal, 8);
  std::string page1;
  for (std::size_t at = 32; at + 24 + page_size <= wal.size(); at += 24 + page_size)
    if (be32(wal, at) == 1) page1 = wal.substr(at + 24, page_size);
  ASSERT_EQ(page1.size(), page_size);
  std::string file = test::read_bytes(db);
  const std::uintmax_t claimed = std::uintmax_t{be32(page1, 28)} * page_size;
  ASSERT_GT(claimed, file.size()) << "the positions did not grow the store";
  file.replace(0, page_size, page1);
  test::write_bytes(db, file);

  auto store = RunStore::open(db);
  EXPECT_EQ(store.integrity_check(), "ok");
  const auto runs = store.runs(kSerial);
  ASSERT_EQ(runs.size(), 1u);
  const auto positions = store.positions(runs[0].id);
  ASSERT_EQ(positions.size(), static_cast<std::size_t>(kPositions));
  for (const auto& p : positions) {
    const auto expected = test::expected_position(Phase::calibration, p.index, 20);
    ASSERT_EQ(p.samples.size(), expected.samples.size());
    for (std::size_t k = 0; k < p.samples.size(); ++k) EXPECT_TRUE(test::same_sample(p.samples[k], expected.samples[k]));
  }
}

TEST(RunStoreCrash, SigkilledWriterLeavesAConsistentResumableStore) { kill_writers_and_resume(Plan{}, 32); }

// Group commit: every position is queued at once and committed four to a transaction; a kill
// must never lose a position whose completion was reported, nor leave part of one.
TEST(RunStoreCrash, SigkilledGroupCommitWriterLosesNoAcknowledgedPosition) {
  Plan plan;
  plan.calibration_positions = 46;
  plan.verification_positions = 30;
  plan.group_commit = true;
  kill_writers_and_resume(plan, 24);
}

// Several stations starting together on a store that does not exist yet (or is an empty file,
// in odd rounds): exactly one of them
// creates it, every other one opens that same file, and every run is there and complete. (A
// creator that renamed its file over one another process had already opened left that process
// writing into an unlinked file, sharing -wal and -shm by name with the others.)
TEST(RunStoreCreation, EightWritersStartingTogetherOnAMissingStoreAllKeepTheirRuns) {
  constexpr int kWriters = 8;
  constexpr int kRounds = 6;
  Plan plan;
  plan.calibration_positions = 2;
  plan.verification_positions = 1;
  plan.samples = 5;
  for (int round = 0; round < kRounds; ++round) {
    SCOPED_TRACE("round " + std::to_string(round));
    test::TempDir dir;
    const auto db = dir / "shared.db";
    if (round % 2 == 1) test::write_bytes(db, "");
    int barrier[2];
    ASSERT_EQ(::pipe(barrier), 0);
    std::vector<Writer> writers;
    for (int k = 0; k < kWriters; ++k)
      writers.push_back(spawn_writer(db, plan, "ST-" + std::to_string(k), barrier));
    ::close(barrier[0]);
    ::close(barrier[1]);  // every writer starts now
    std::map<std::string, RunId> run_of;
    for (int k = 0; k < kWriters; ++k) {
      auto& w = writers[static_cast<std::size_t>(k)];
      EXPECT_TRUE(wait_line(w, "done")) << "writer " << k << " did not finish";
      const int status = wait_exit(w);
      EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << "writer " << k << " status " << status;
      run_of["ST-" + std::to_string(k)] = w.run;
    }
    auto store = RunStore::open(db, RunStore::Mode::read_only);
    EXPECT_EQ(store.integrity_check(), "ok");
    const auto runs = store.runs();
    EXPECT_EQ(runs.size(), static_cast<std::size_t>(kWriters));
    for (const auto& [serial, id] : run_of) {
      const auto run = store.run(id);
      ASSERT_TRUE(run) << serial << ": run " << id << " is not in the store";
      EXPECT_EQ(run->unit_serial, serial);
      EXPECT_EQ(run->state, RunState::completed) << serial;
      EXPECT_EQ(store.positions(id).size(), static_cast<std::size_t>(plan.total())) << serial;
      EXPECT_EQ(store.sample_count(id), static_cast<std::size_t>(plan.total() * plan.samples)) << serial;
    }
    int leftovers = 0;  // nothing but the store and its WAL companions
    for (const auto& e : std::filesystem::directory_iterator(dir.path()))
      leftovers += e.path().filename().string().rfind("shared.db", 0) != 0;
    EXPECT_EQ(leftovers, 0);
    if (HasFailure()) break;
  }
}

}  // namespace compass::db
