// The run's way to the store, kept off the I/O thread that carries the table's heartbeat.
//
// Positions and events go to the shared db::RecordWriter (group commit on its thread): an event
// is queued and forgotten (a failure to record it is kept and surfaces at the next check()), a
// position is awaited until it is on disk. Every other store call (runs, calibrations,
// certificates, reads, the report files) runs as a query on the recorder's own thread, after
// everything queued before it has been written, and completes back on the awaiting
// coroutine's executor. The I/O thread never waits for SQLite, a lock or an fsync.
//
// Thread safety: event(), record_position(), query() and check() are called from the engine's
// executor; the work runs on the writer's and the recorder's threads. One Recorder per engine;
// several engines may share one RecordWriter (one per store).
#pragma once

#include <exception>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <type_traits>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/async_result.hpp>
#include <boost/asio/awaitable.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/thread_pool.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "compass/db/record_writer.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig {

class Recorder {
 public:
  /// What a query of a void function completes with.
  struct Done {};

  Recorder(boost::asio::any_io_executor executor, db::RunStore& store, db::RecordWriter& writer);
  ~Recorder();  ///< waits for a query in flight (there is none once every query was awaited)
  Recorder(const Recorder&) = delete;
  Recorder& operator=(const Recorder&) = delete;

  /// Forgets the record failure of an earlier run.
  void start_run();

  /// Queues the event behind everything submitted before; never waits for the disk.
  void event(db::Event event);
  /// Resumes once the position is on disk; throws its DbError (nothing of it stored).
  boost::asio::awaitable<db::PositionId> record_position(db::RunId run, const db::Position& position);
  /// Runs `work(store)` on the recorder's thread, after every record queued before has been
  /// written; completes with its result (Done for void) or rethrows what it threw.
  template <class F>
  auto query(F work);
  /// Waits (off the I/O thread) until every record queued before has been written, then throws
  /// std::runtime_error if one of the run's events could not be recorded.
  boost::asio::awaitable<void> check();
  /// Waits until every record queued before has been written.
  boost::asio::awaitable<void> drain();
  /// The first event of this run that could not be recorded ("" if none).
  std::string failure() const;

  const db::RunStore& store() const noexcept { return store_; }

 private:
  struct FailureSlot {
    std::mutex mutex;
    std::string first;
  };

  boost::asio::any_io_executor executor_;
  db::RunStore& store_;
  db::RecordWriter& writer_;
  std::shared_ptr<FailureSlot> failure_;  ///< shared with the writer's completions
  boost::asio::thread_pool worker_{1};    ///< last: joined while everything above exists
};

template <class F>
auto Recorder::query(F work) {
  namespace asio = boost::asio;
  using Raw = std::invoke_result_t<F&, db::RunStore&>;
  using R = std::conditional_t<std::is_void_v<Raw>, Done, Raw>;
  // Not a coroutine itself (see ModbusLink::run_on_worker): the work runs on worker_ and the
  // result is handed back on the awaiting coroutine's executor, which a work guard keeps alive.
  auto initiation = [this, work = std::move(work)](auto handler) mutable {
    auto guard = asio::make_work_guard(asio::get_associated_executor(handler, executor_));
    asio::post(worker_, [this, work = std::move(work), handler = std::move(handler), guard = std::move(guard)]() mutable {
      std::exception_ptr error;
      R result{};
      try {
        writer_.flush();
        if constexpr (std::is_void_v<Raw>) {
          work(store_);
        } else {
          result = work(store_);
        }
      } catch (...) {
        error = std::current_exception();
      }
      auto ex = asio::get_associated_executor(handler, executor_);
      asio::post(ex, [handler = std::move(handler), error, result = std::move(result)]() mutable {
        std::move(handler)(error, std::move(result));
      });
      guard.reset();
    });
  };
  return asio::async_initiate<const asio::use_awaitable_t<>&, void(std::exception_ptr, R)>(std::move(initiation),
                                                                                           asio::use_awaitable);
}

}  // namespace compass::rig
