// Group commit of positions and events on a writer thread: see record_writer.hpp.
#include "compass/db/record_writer.hpp"

#include <algorithm>
#include <memory>
#include <utility>

namespace compass::db {

namespace {

/// Errors that belong to one record and leave the surrounding transaction usable: the store
/// raised them before writing, or a constraint aborted only the statement.
bool is_refusal(const std::exception_ptr& e) {
  try {
    std::rethrow_exception(e);
  } catch (const DbError& d) {
    switch (d.kind()) {
      case DbErrorKind::duplicate_position:
      case DbErrorKind::invalid_state:
      case DbErrorKind::invalid_argument:
      case DbErrorKind::not_found:
        return true;
      default:
        return false;
    }
  } catch (...) {
    return false;
  }
}

template <typename Id>
auto promise_completion(std::promise<Id>& promise) {
  auto shared = std::make_shared<std::promise<Id>>(std::move(promise));
  return [shared](std::exception_ptr error, Id id) {
    if (error) {
      shared->set_exception(error);
    } else {
      shared->set_value(id);
    }
  };
}

}  // namespace

RecordWriter::RecordWriter(RunStore& store) : RecordWriter(store, Options{}) {}

RecordWriter::RecordWriter(RunStore& store, Options options)
    : store_(store), options_(options), thread_([this] { run(); }) {}

RecordWriter::~RecordWriter() {
  {
    std::lock_guard lock(mutex_);
    stopping_ = true;
  }
  work_.notify_all();
  thread_.join();
}

void RecordWriter::submit(RunId run, Position position, PositionDone done) {
  const std::size_t samples = position.samples.size();
  enqueue(PositionRecord{run, std::move(position), std::move(done)}, samples);
}

std::future<PositionId> RecordWriter::submit(RunId run, Position position) {
  std::promise<PositionId> promise;
  auto future = promise.get_future();
  submit(run, std::move(position), PositionDone(promise_completion(promise)));
  return future;
}

void RecordWriter::submit(Event event, EventDone done) { enqueue(EventRecord{std::move(event), std::move(done)}, 0); }

std::future<EventId> RecordWriter::submit(Event event) {
  std::promise<EventId> promise;
  auto future = promise.get_future();
  submit(std::move(event), EventDone(promise_completion(promise)));
  return future;
}

void RecordWriter::enqueue(Record record, std::size_t samples) {
  std::unique_lock lock(mutex_);
  // A record larger than the whole allowance still goes in once the queue has drained.
  space_.wait(lock, [&] { return queue_.empty() || queued_samples_ + samples <= options_.max_queued_samples; });
  queue_.emplace_back(std::move(record), samples);
  queued_samples_ += samples;
  ++submitted_;
  lock.unlock();
  work_.notify_one();
}

void RecordWriter::flush() {
  std::unique_lock lock(mutex_);
  const std::uint64_t target = submitted_;
  idle_.wait(lock, [&] { return completed_ >= target; });
}

RecordWriter::Stats RecordWriter::stats() const {
  std::lock_guard lock(mutex_);
  return stats_;
}

std::int64_t RecordWriter::write_one(Record& record) {
  if (auto* p = std::get_if<PositionRecord>(&record)) return store_.record_position(p->run, p->position);
  return store_.record_event(std::get<EventRecord>(record).event);
}

void RecordWriter::write_group(std::vector<Record>& group, std::vector<Outcome>& outcomes) {
  try {
    Transaction tx(store_);
    for (std::size_t i = 0; i < group.size(); ++i) {
      try {
        outcomes[i].id = write_one(group[i]);  // a savepoint of tx: all of the position or none
      } catch (...) {
        auto error = std::current_exception();
        if (!is_refusal(error)) throw;
        outcomes[i].error = error;
      }
    }
    tx.commit();  // the one fsync of the group
  } catch (...) {
    const auto error = std::current_exception();
    for (auto& o : outcomes) {
      if (!o.error) {
        o.error = error;
        o.id = 0;
      }
    }
  }
}

void RecordWriter::run() {
  for (;;) {
    std::vector<Record> group;
    std::size_t group_samples = 0;
    {
      std::unique_lock lock(mutex_);
      work_.wait(lock, [&] { return stopping_ || !queue_.empty(); });
      if (queue_.empty()) return;  // stopping, and everything submitted is written
      // Take what is waiting, without waiting for more: a lone record is committed at once.
      while (!queue_.empty() && group.size() < options_.max_records_per_commit &&
             (group.empty() || group_samples + queue_.front().second <= options_.max_samples_per_commit)) {
        group_samples += queue_.front().second;
        group.push_back(std::move(queue_.front().first));
        queue_.pop_front();
      }
    }

    if (options_.before_group) options_.before_group(group.size());
    std::vector<Outcome> outcomes(group.size());
    write_group(group, outcomes);
    std::size_t written = 0;
    for (const auto& o : outcomes) written += o.error ? 0 : 1;

    // Stats first, so a caller woken by a completion already sees them.
    Stats delta;
    delta.commits = written > 0 ? 1 : 0;
    for (std::size_t i = 0; i < group.size(); ++i) {
      if (outcomes[i].error) {
        ++(is_refusal(outcomes[i].error) ? delta.refused : delta.failed);
      } else if (const auto* p = std::get_if<PositionRecord>(&group[i])) {
        ++delta.positions;
        delta.samples += p->position.samples.size();
      } else {
        ++delta.events;
      }
    }
    {
      std::lock_guard lock(mutex_);
      stats_.commits += delta.commits;
      stats_.positions += delta.positions;
      stats_.samples += delta.samples;
      stats_.events += delta.events;
      stats_.refused += delta.refused;
      stats_.failed += delta.failed;
      if (written > 0) stats_.largest_group = std::max(stats_.largest_group, written);
    }
    // Completions, in submission order, after the commit is durable.
    for (std::size_t i = 0; i < group.size(); ++i) {
      try {
        if (auto* p = std::get_if<PositionRecord>(&group[i])) {
          if (p->done) p->done(outcomes[i].error, outcomes[i].id);
        } else if (auto& e = std::get<EventRecord>(group[i]); e.done) {
          e.done(outcomes[i].error, outcomes[i].id);
        }
      } catch (...) {  // a completion must not stop the writer
      }
    }
    {
      std::lock_guard lock(mutex_);
      queued_samples_ -= group_samples;
      completed_ += group.size();
    }
    space_.notify_all();
    idle_.notify_all();
  }
}

}  // namespace compass::db
