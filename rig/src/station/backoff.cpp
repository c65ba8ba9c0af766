// The retry schedule and the cooperative stop (backoff.hpp).
#include "compass/rig/station/backoff.hpp"

#include <algorithm>

#include <boost/asio/redirect_error.hpp>
#include <boost/asio/this_coro.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "compass/rig/station/run_errors.hpp"

namespace compass::rig {

namespace asio = boost::asio;

void Backoff::failed(SteadyClock::time_point now) {
  if (failures_ == 0) first_failure_ = now;
  ++failures_;
}

bool Backoff::expired(SteadyClock::time_point now) const {
  return policy_.deadline.count() > 0 && first_failure_ && now - *first_failure_ > policy_.deadline;
}

std::chrono::milliseconds Backoff::next_delay() {
  const std::chrono::milliseconds d = std::min(peek_delay(), std::max(policy_.max, policy_.initial));
  delay_ = std::min(d * 2, std::max(policy_.max, policy_.initial));
  return d;
}

void Backoff::reset() {
  failures_ = 0;
  first_failure_.reset();
  delay_.reset();
}

void StopToken::check() const {
  if (state_->request) throw Interrupted{state_->request->signal_number};
}

asio::awaitable<void> StopToken::sleep_for(SteadyClock::duration duration) const {
  check();
  asio::steady_timer timer(co_await asio::this_coro::executor, duration);
  // Registered for as long as it waits, even when the coroutine is destroyed while suspended.
  struct Registration {
    State& state;
    asio::steady_timer* timer;
    ~Registration() { state.sleepers.erase(timer); }
  };
  state_->sleepers.insert(&timer);
  const Registration registration{*state_, &timer};
  boost::system::error_code ignored;
  co_await timer.async_wait(asio::redirect_error(asio::use_awaitable, ignored));
  check();
}

void StopSource::request_stop(StopRequest request) {
  if (state_->request) return;
  state_->request = request;
  for (asio::steady_timer* t : state_->sleepers) t->cancel();
}

}  // namespace compass::rig
