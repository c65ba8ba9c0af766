// The group-commit writer on real store files: every submitted record is written exactly once
// and in order, a completion means another connection can read the record, records waiting
// together share one commit, a refused record is rolled back alone, and a store that cannot be
// written fails every record without touching the file.
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <future>
#include <limits>
#include <map>
#include <mutex>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "compass/db/record_writer.hpp"
#include "test_support.hpp"

using namespace compass::db;

namespace {

constexpr int kSamples = 12;

DbErrorKind kind_of(std::future<PositionId>& f) {
  try {
    f.get();
  } catch (const DbError& e) {
    return e.kind();
  }
  ADD_FAILURE() << "the record was not refused";
  return DbErrorKind::sqlite;
}

void expect_position_intact(const Position& stored, Phase phase, int index, int samples) {
  const Position expected = test::expected_position(phase, index, samples);
  ASSERT_EQ(stored.samples.size(), expected.samples.size()) << "position " << index;
  EXPECT_EQ(stored.truth_heading_deg, expected.truth_heading_deg);
  for (std::size_t k = 0; k < expected.samples.size(); ++k)
    EXPECT_TRUE(test::same_sample(stored.samples[k], expected.samples[k])) << "position " << index << " sample " << k;
}

}  // namespace

TEST(RecordWriter, WritesEveryPositionOfConcurrentProducersOnceAndInOrder) {
  test::TempDir dir;
  auto store = RunStore::open(dir / "w.db");
  constexpr int kProducers = 4;
  constexpr int kPerProducer = 40;
  std::vector<RunId> runs;
  for (int p = 0; p < kProducers; ++p) runs.push_back(test::begin_test_run(store, "U-" + std::to_string(p)));

  std::map<RunId, std::vector<PositionId>> completed_ids;  // per run, in completion order
  std::mutex m;
  {
    RecordWriter writer(store);
    std::vector<std::thread> producers;
    for (int p = 0; p < kProducers; ++p) {
      producers.emplace_back([&, p] {
        for (int i = 0; i < kPerProducer; ++i) {
          writer.submit(runs[static_cast<std::size_t>(p)], test::expected_position(Phase::calibration, i, kSamples),
                        [&, run = runs[static_cast<std::size_t>(p)]](std::exception_ptr error, PositionId id) {
                          EXPECT_FALSE(error);
                          std::lock_guard lock(m);
                          completed_ids[run].push_back(id);
                        });
        }
      });
    }
    for (auto& t : producers) t.join();
    writer.flush();
    const auto stats = writer.stats();
    EXPECT_EQ(stats.positions, static_cast<std::uint64_t>(kProducers * kPerProducer));
    EXPECT_EQ(stats.samples, static_cast<std::uint64_t>(kProducers * kPerProducer * kSamples));
    EXPECT_EQ(stats.refused + stats.failed, 0u);
    EXPECT_GE(stats.commits, 1u);
    EXPECT_LE(stats.commits, stats.positions);
  }
  for (RunId run : runs) {
    const auto stored = store.positions(run);
    ASSERT_EQ(stored.size(), static_cast<std::size_t>(kPerProducer));
    ASSERT_EQ(completed_ids[run].size(), stored.size());
    for (int i = 0; i < kPerProducer; ++i) {
      const auto& p = stored[static_cast<std::size_t>(i)];
      EXPECT_EQ(p.index, i);
      // Completions of one producer arrive in its submission order, with the stored ids.
      EXPECT_EQ(completed_ids[run][static_cast<std::size_t>(i)], p.id);
      expect_position_intact(p, Phase::calibration, i, kSamples);
    }
  }
  EXPECT_EQ(store.integrity_check(), "ok");
}

TEST(RecordWriter, CompletionComesOnlyOnceAnotherConnectionCanReadThePosition) {
  test::TempDir dir;
  const auto file = dir / "visible.db";
  auto store = RunStore::open(file);
  const RunId run = test::begin_test_run(store);
  constexpr int kPositions = 12;
  std::atomic<int> visible{0};
  std::atomic<int> completions{0};
  {
    RecordWriter writer(store);
    for (int i = 0; i < kPositions; ++i) {
      writer.submit(run, test::expected_position(Phase::verification, i, kSamples),
                    [&, i](std::exception_ptr error, PositionId) {
                      ++completions;
                      if (error) return;
                      // A separate connection (as a crash-restarted process would have) sees it.
                      const auto reader = RunStore::open(file, RunStore::Mode::read_only);
                      for (const auto& p : reader.positions(run, Phase::verification))
                        if (p.index == i && p.samples.size() == static_cast<std::size_t>(kSamples)) ++visible;
                    });
    }
  }
  EXPECT_EQ(completions.load(), kPositions);
  EXPECT_EQ(visible.load(), kPositions);
}

// The writer is held before the commit of its first group (of the one record queued so far)
// until the rest is queued: those must then share one commit, whatever the machine's load.
TEST(RecordWriter, RecordsThatWaitTogetherShareOneCommit) {
  test::TempDir dir;
  const auto file = dir / "group.db";
  auto store = RunStore::open(file);
  const RunId run = test::begin_test_run(store);
  constexpr int kPositions = 30;
  std::mutex m;
  std::condition_variable changed;
  std::vector<std::size_t> groups;  // sizes, as the writer took them
  bool release = false;
  RecordWriter::Options options;
  options.before_group = [&](std::size_t records) {
    std::unique_lock lock(m);
    groups.push_back(records);
    changed.notify_all();
    changed.wait(lock, [&] { return release; });
  };
  RecordWriter writer(store, options);
  std::vector<std::future<PositionId>> futures;
  futures.push_back(writer.submit(run, test::expected_position(Phase::calibration, 0, kSamples)));
  {
    std::unique_lock lock(m);
    changed.wait(lock, [&] { return !groups.empty(); });  // the writer holds a group of one
  }
  for (int i = 1; i < kPositions; ++i)
    futures.push_back(writer.submit(run, test::expected_position(Phase::calibration, i, kSamples)));
  for (auto& f : futures)
    EXPECT_EQ(f.wait_for(std::chrono::seconds(0)), std::future_status::timeout) << "completed before its commit";
  EXPECT_EQ(RunStore::open(file, RunStore::Mode::read_only).positions(run).size(), 0u);
  {
    std::lock_guard lock(m);
    release = true;
  }
  changed.notify_all();
  for (auto& f : futures) EXPECT_GT(f.get(), 0);
  EXPECT_EQ(groups, (std::vector<std::size_t>{1, kPositions - 1}));
  const auto stats = writer.stats();
  EXPECT_EQ(stats.commits, 2u);
  EXPECT_EQ(stats.largest_group, static_cast<std::size_t>(kPositions - 1));
  EXPECT_EQ(store.positions(run).size(), static_cast<std::size_t>(kPositions));
}

TEST(RecordWriter, ARefusedRecordIsRolledBackAloneAndItsGroupIsKept) {
  test::TempDir dir;
  auto store = RunStore::open(dir / "refuse.db");
  const RunId run = test::begin_test_run(store);
  store.record_position(run, test::expected_position(Phase::calibration, 5, kSamples));  // already there
  RecordWriter writer(store);
  std::future<PositionId> ok0, duplicate, nan, ok1, unknown_run;
  std::future<EventId> event_ok, event_unknown_run;
  {
    Transaction hold(store);  // all of them in one or two groups (see above)
    ok0 = writer.submit(run, test::expected_position(Phase::calibration, 0, kSamples));
    duplicate = writer.submit(run, test::expected_position(Phase::calibration, 5, kSamples));
    Position bad = test::expected_position(Phase::calibration, 6, kSamples);
    bad.samples[3].mag_raw_uT[1] = std::numeric_limits<double>::quiet_NaN();
    nan = writer.submit(run, bad);
    event_ok = writer.submit(Event{0, run, 0, EventLevel::warning, "retry", "turntable busy"});
    event_unknown_run = writer.submit(Event{0, run + 99, 0, EventLevel::info, "x", ""});
    unknown_run = writer.submit(run + 99, test::expected_position(Phase::calibration, 7, kSamples));
    ok1 = writer.submit(run, test::expected_position(Phase::calibration, 1, kSamples));
  }
  EXPECT_GT(ok0.get(), 0);
  EXPECT_GT(ok1.get(), 0);
  EXPECT_GT(event_ok.get(), 0);
  EXPECT_EQ(kind_of(duplicate), DbErrorKind::duplicate_position);
  EXPECT_EQ(kind_of(nan), DbErrorKind::invalid_argument);
  EXPECT_EQ(kind_of(unknown_run), DbErrorKind::not_found);
  try {
    event_unknown_run.get();
    ADD_FAILURE() << "an event of an unknown run was stored";
  } catch (const DbError& e) {
    EXPECT_EQ(e.kind(), DbErrorKind::not_found);
  }
  const auto stats = writer.stats();
  EXPECT_EQ(stats.refused, 4u);
  EXPECT_EQ(stats.failed, 0u);
  EXPECT_EQ(stats.positions, 2u);
  EXPECT_EQ(stats.events, 1u);

  const auto stored = store.positions(run);
  ASSERT_EQ(stored.size(), 3u);  // 0, 1 and the earlier 5; nothing of 6 or 7
  EXPECT_EQ(stored[0].index, 0);
  EXPECT_EQ(stored[1].index, 1);
  EXPECT_EQ(stored[2].index, 5);
  for (const auto& p : stored) expect_position_intact(p, Phase::calibration, p.index, kSamples);
  EXPECT_EQ(store.sample_count(run), 3u * kSamples);
  EXPECT_EQ(store.events(run).size(), 1u);
}

TEST(RecordWriter, AStoreThatCannotBeWrittenFailsEveryRecordAndKeepsTheFile) {
  test::TempDir dir;
  const auto file = dir / "ro.db";
  RunId run = 0;
  {
    auto store = RunStore::open(file);
    run = test::begin_test_run(store);
  }
  const std::string before = test::read_bytes(file);
  auto store = RunStore::open(file, RunStore::Mode::read_only);
  std::vector<std::future<PositionId>> futures;
  {
    RecordWriter writer(store);
    for (int i = 0; i < 5; ++i)
      futures.push_back(writer.submit(run, test::expected_position(Phase::calibration, i, kSamples)));
    writer.flush();
    const auto stats = writer.stats();
    EXPECT_EQ(stats.failed, 5u);
    EXPECT_EQ(stats.positions, 0u);
    EXPECT_EQ(stats.commits, 0u);
  }
  for (auto& f : futures) EXPECT_EQ(kind_of(f), DbErrorKind::read_only);
  EXPECT_EQ(store.positions(run).size(), 0u);
  EXPECT_EQ(test::read_bytes(file), before);
}

TEST(RecordWriter, DestructionWritesEverythingSubmittedBeforeIt) {
  test::TempDir dir;
  auto store = RunStore::open(dir / "drain.db");
  const RunId run = test::begin_test_run(store);
  std::atomic<int> done{0};
  {
    RecordWriter writer(store);
    for (int i = 0; i < 150; ++i)
      writer.submit(run, test::expected_position(Phase::calibration, i, 4), [&](std::exception_ptr e, PositionId) {
        if (!e) ++done;
      });
  }
  EXPECT_EQ(done.load(), 150);
  EXPECT_EQ(store.positions(run).size(), 150u);
}

TEST(RecordWriter, BackPressureBoundsTheQueueAndStillTakesAnOversizedPosition) {
  test::TempDir dir;
  auto store = RunStore::open(dir / "bp.db");
  const RunId run = test::begin_test_run(store);
  RecordWriter::Options options;
  options.max_queued_samples = 50;      // two or three positions of 20
  options.max_samples_per_commit = 40;  // groups of at most two
  RecordWriter writer(store, options);
  std::vector<std::future<PositionId>> futures;
  for (int i = 0; i < 40; ++i)
    futures.push_back(writer.submit(run, test::expected_position(Phase::calibration, i, 20)));
  futures.push_back(writer.submit(run, test::expected_position(Phase::calibration, 40, 120)));  // > both limits
  for (auto& f : futures) EXPECT_GT(f.get(), 0);
  const auto stats = writer.stats();
  EXPECT_EQ(stats.positions, 41u);
  EXPECT_LE(stats.largest_group, 2u);
  EXPECT_GE(stats.commits, 21u);
  EXPECT_EQ(store.sample_count(run), 40u * 20 + 120);
}

TEST(RecordWriter, AThrowingCompletionDoesNotStopTheWriter) {
  test::TempDir dir;
  auto store = RunStore::open(dir / "throw.db");
  const RunId run = test::begin_test_run(store);
  RecordWriter writer(store);
  writer.submit(run, test::expected_position(Phase::calibration, 0, 3),
                [](std::exception_ptr, PositionId) { throw std::runtime_error("careless callback"); });
  auto later = writer.submit(run, test::expected_position(Phase::calibration, 1, 3));
  EXPECT_GT(later.get(), 0);
  EXPECT_EQ(store.positions(run).size(), 2u);
}
