// Durable recording off the caller's thread, with group commit.
//
// A RecordWriter owns one thread that writes positions (each with all its samples) and events
// into a RunStore in the order they were submitted. Whatever is queued when the thread is ready
// to write goes into ONE transaction and one fsync (group commit), each position still a
// savepoint of its own:
//
//   * a position is complete or absent, as with RunStore::record_position;
//   * a record the store refuses by itself (duplicate position, run not running, a NaN field,
//     an unknown run) is rolled back alone; the rest of its group is kept;
//   * any other error is an error of the file, not of a record (I/O error, disk full, the file
//     locked by another process beyond the busy timeout, a read-only store) and would fail
//     each record alone too: the group is rolled back and every record of it gets the error;
//   * a record's completion (callback or future) fires only after the transaction that holds it
//     has been committed with synchronous=FULL, i.e. is on disk: an acknowledged record
//     survives a crash or a power cut.
//
// Why: a commit costs one fdatasync (about 0.2 ms on an SSD, milliseconds on a busy disk) no
// matter how few rows it holds, so one commit per position caps a store at a few thousand
// positions per second. Grouping costs a producer nothing when it writes slowly (a lone
// position is committed at once, without waiting for company) and scales the throughput with
// the load when many positions arrive together: several stations of a line, bulk imports,
// generated stores. It also keeps disk stalls off the station's I/O thread, where the table's
// heartbeat runs.
//
// Thread-safety: submit() and flush() may be called from any thread. Completions run on the
// writer thread, in submission order; they must be short, must not throw (a throw is caught
// and ignored) and must not call submit() or flush(), which could wait on the writer thread
// itself: post to your own executor instead. submit() blocks while more than Options::max_queued_samples samples wait
// (back-pressure on a disk that cannot keep up). The destructor commits everything submitted
// before it, then stops the thread.
#pragma once

#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <exception>
#include <functional>
#include <future>
#include <mutex>
#include <thread>
#include <variant>
#include <vector>

#include "compass/db/run_store.hpp"

namespace compass::db {

class RecordWriter {
 public:
  struct Options {
    std::size_t max_records_per_commit = 256;     ///< positions + events in one group
    std::size_t max_samples_per_commit = 20'000;  ///< a group closes before it exceeds this
    std::size_t max_queued_samples = 500'000;     ///< submit() waits beyond this many queued
    /// Called on the writer thread with the number of records of each group once it is taken
    /// from the queue, before its transaction begins. A synchronisation point for tests (hold
    /// the writer there, queue more, let it go); like a completion it must not call submit()
    /// or flush().
    std::function<void(std::size_t records)> before_group;
  };

  struct Stats {
    std::uint64_t commits = 0;    ///< durable transactions written
    std::uint64_t positions = 0;  ///< positions recorded
    std::uint64_t samples = 0;    ///< samples of those positions
    std::uint64_t events = 0;     ///< events recorded
    std::uint64_t refused = 0;    ///< records the store refused (their completion got the DbError)
    std::uint64_t failed = 0;     ///< records not written because their transaction failed
    std::size_t largest_group = 0;  ///< most records committed together
  };

  /// Completion of a position: error is null and id set once it is on disk; otherwise error
  /// holds the DbError (refusal or the failed commit) and nothing of the position was stored.
  using PositionDone = std::function<void(std::exception_ptr error, PositionId id)>;
  using EventDone = std::function<void(std::exception_ptr error, EventId id)>;

  explicit RecordWriter(RunStore& store);
  RecordWriter(RunStore& store, Options options);
  ~RecordWriter();
  RecordWriter(const RecordWriter&) = delete;
  RecordWriter& operator=(const RecordWriter&) = delete;

  void submit(RunId run, Position position, PositionDone done);
  std::future<PositionId> submit(RunId run, Position position);
  void submit(Event event, EventDone done);
  std::future<EventId> submit(Event event);

  /// Blocks until everything submitted before the call has completed (written or refused).
  void flush();
  Stats stats() const;

 private:
  struct PositionRecord {
    RunId run = 0;
    Position position;
    PositionDone done;
  };
  struct EventRecord {
    Event event;
    EventDone done;
  };
  using Record = std::variant<PositionRecord, EventRecord>;
  struct Outcome {
    std::exception_ptr error;
    std::int64_t id = 0;
  };

  void enqueue(Record record, std::size_t samples);
  void run();
  /// Writes the group in one transaction; when it fails, every outcome that is not a refusal
  /// carries the failure.
  void write_group(std::vector<Record>& group, std::vector<Outcome>& outcomes);
  std::int64_t write_one(Record& record);

  RunStore& store_;
  const Options options_;

  mutable std::mutex mutex_;
  std::condition_variable work_;   ///< the queue has records, or stopping_
  std::condition_variable space_;  ///< queued samples went down
  std::condition_variable idle_;   ///< completed_ went up
  std::deque<std::pair<Record, std::size_t>> queue_;  ///< (record, its samples)
  std::size_t queued_samples_ = 0;
  std::uint64_t submitted_ = 0;
  std::uint64_t completed_ = 0;
  bool stopping_ = false;
  Stats stats_;
  std::thread thread_;  ///< last: starts after every other member exists
};

}  // namespace compass::db
