// Retrying and stopping: the one retry policy of every device path, and the cooperative stop
// that a run checks between its steps.
//
// A RetryPolicy {initial, max, retries, deadline} describes one path (a Modbus link's requests
// and reconnects, reopening the unit's port, identifying it, writing its calibration); a
// Backoff walks it: the delays double from `initial` up to `max`, `retries` bounds the attempts
// after the first failure and `deadline` the time since that failure (either may be
// unlimited). Only a success resets a Backoff, so a peer that accepts a connection and drops it
// at once is retried at the capped rate, never in a hot loop.
//
// A StopSource is where a stop is requested (a signal, an operator); its StopTokens see it at
// their next check() and are woken from sleep_for(), which every wait of a run goes through, so
// a stop never waits for a long backoff to run out.
//
// Thread safety: none. A StopSource, its tokens and every Backoff live on the run's executor;
// a stop requested from another thread is posted there first (StationEngine::request_stop).
#pragma once

#include <chrono>
#include <memory>
#include <optional>
#include <set>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/awaitable.hpp>
#include <boost/asio/steady_timer.hpp>

namespace compass::rig {

using SteadyClock = std::chrono::steady_clock;

struct RetryPolicy {
  std::chrono::milliseconds initial{20};  ///< the first delay ...
  std::chrono::milliseconds max{1000};    ///< ... doubled up to this
  int retries = -1;                       ///< attempts after the first failure; < 0: unlimited
  std::chrono::milliseconds deadline{0};  ///< since the first failure; 0: unlimited
};

class Backoff {
 public:
  explicit Backoff(const RetryPolicy& policy) : policy_(policy) {}

  /// Counts a failed attempt; the first one since the last reset starts the deadline.
  void failed(SteadyClock::time_point now = SteadyClock::now());
  /// True while another attempt is allowed: retries left and the deadline not passed.
  bool may_retry(SteadyClock::time_point now = SteadyClock::now()) const {
    return retries_left() && !expired(now);
  }
  bool retries_left() const { return policy_.retries < 0 || failures_ <= policy_.retries; }
  bool expired(SteadyClock::time_point now = SteadyClock::now()) const;
  /// The delay before the next attempt (initial, doubling, capped at max); advances.
  std::chrono::milliseconds next_delay();
  /// What next_delay() would return, without advancing.
  std::chrono::milliseconds peek_delay() const { return delay_.value_or(policy_.initial); }
  /// A success: the schedule starts again.
  void reset();

  int failures() const { return failures_; }
  std::optional<SteadyClock::time_point> first_failure() const { return first_failure_; }
  const RetryPolicy& policy() const { return policy_; }

 private:
  RetryPolicy policy_;
  int failures_ = 0;
  std::optional<SteadyClock::time_point> first_failure_;
  std::optional<std::chrono::milliseconds> delay_;
};

/// Why a run was asked to stop.
struct StopRequest {
  int signal_number = 0;  ///< SIGINT / SIGTERM; 0: an operator's stop
};

class StopToken {
 public:
  bool stop_requested() const { return state_->request.has_value(); }
  std::optional<StopRequest> request() const { return state_->request; }
  /// Throws Interrupted (run_errors.hpp) once a stop was requested.
  void check() const;
  /// Waits for `duration` or until a stop is requested, then check()s.
  boost::asio::awaitable<void> sleep_for(SteadyClock::duration duration) const;

 private:
  friend class StopSource;
  struct State {
    std::optional<StopRequest> request;
    std::set<boost::asio::steady_timer*> sleepers;
  };
  explicit StopToken(std::shared_ptr<State> state) : state_(std::move(state)) {}
  std::shared_ptr<State> state_;
};

class StopSource {
 public:
  StopSource() : state_(std::make_shared<StopToken::State>()) {}
  StopToken token() const { return StopToken(state_); }
  /// The first request wins; every sleeping token wakes up.
  void request_stop(StopRequest request);
  bool stop_requested() const { return state_->request.has_value(); }

 private:
  std::shared_ptr<StopToken::State> state_;
};

}  // namespace compass::rig
