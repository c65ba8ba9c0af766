// Store access off the I/O thread (recorder.hpp).
#include "compass/rig/station/recorder.hpp"

#include <stdexcept>

#include <fmt/format.h>

namespace compass::rig {

namespace asio = boost::asio;

Recorder::Recorder(asio::any_io_executor executor, db::RunStore& store, db::RecordWriter& writer)
    : executor_(std::move(executor)), store_(store), writer_(writer), failure_(std::make_shared<FailureSlot>()) {}

Recorder::~Recorder() { worker_.join(); }

void Recorder::start_run() { failure_ = std::make_shared<FailureSlot>(); }

void Recorder::event(db::Event event) {
  std::string kind = event.kind;
  // Queued behind the positions, in order; a failure surfaces at the next check().
  writer_.submit(std::move(event), [slot = failure_, kind = std::move(kind)](std::exception_ptr error, db::EventId) {
    if (!error) return;
    std::lock_guard lock(slot->mutex);
    if (!slot->first.empty()) return;
    try {
      std::rethrow_exception(error);
    } catch (const std::exception& x) {
      slot->first = fmt::format("recording the {} event failed: {}", kind, x.what());
    } catch (...) {
      slot->first = fmt::format("recording the {} event failed", kind);
    }
  });
}

asio::awaitable<db::PositionId> Recorder::record_position(db::RunId run, const db::Position& position) {
  // Not a coroutine itself: the completion comes on the writer's thread and is handed back on
  // the awaiting coroutine's executor.
  auto initiation = [this, run, &position](auto handler) {
    auto ex = asio::get_associated_executor(handler, executor_);
    auto guard = asio::make_work_guard(ex);
    auto shared = std::make_shared<decltype(handler)>(std::move(handler));
    writer_.submit(run, position, [shared, ex, guard](std::exception_ptr error, db::PositionId id) mutable {
      asio::post(ex, [shared, error, id]() mutable { std::move (*shared)(error, id); });
      guard.reset();
    });
  };
  return asio::async_initiate<const asio::use_awaitable_t<>&, void(std::exception_ptr, db::PositionId)>(
      std::move(initiation), asio::use_awaitable);
}

asio::awaitable<void> Recorder::check() {
  (void)co_await query([](db::RunStore&) {});
  const std::string first = failure();
  if (!first.empty()) throw std::runtime_error(first);
}

asio::awaitable<void> Recorder::drain() { (void)co_await query([](db::RunStore&) {}); }

std::string Recorder::failure() const {
  std::lock_guard lock(failure_->mutex);
  return failure_->first;
}

}  // namespace compass::rig
