// The heartbeat loop on its own connection (heartbeat.hpp).
#include "compass/rig/station/heartbeat.hpp"

#include <algorithm>
#include <optional>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/redirect_error.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <fmt/format.h>

#include "compass/drivers/modbus.hpp"
#include "compass/rig/station/table_link.hpp"

namespace compass::rig {

namespace asio = boost::asio;
using drivers::Errc;
using std::chrono::milliseconds;

Heartbeat::Heartbeat(asio::any_io_executor executor, const StationConfig& config, const StopToken& stop, RunLog& log)
    : executor_(executor), config_(config), stop_token_(stop), log_(log), wake_(executor), done_(executor) {}

Heartbeat::~Heartbeat() = default;

void Heartbeat::close() { table_.reset(); }

asio::awaitable<void> Heartbeat::connect() {
  table_ = drivers::make_modbus_turntable(executor_, to_driver(config_.turntable));
  const std::function<asio::awaitable<std::error_code>()> connect = [this] { return table_->async_reconnect(); };
  const RetryPolicy policy = modbus_policy(config_.turntable.link, config_.turntable.reconnect_timeout_s);
  co_await connect_with_retries(connect, "turntable (heartbeat)", to_endpoint(config_.turntable.link), policy, stop_token_);
}

void Heartbeat::start() {
  started_ = true;
  done_.expires_at(asio::steady_timer::time_point::max());
  asio::co_spawn(executor_, loop(), asio::detached);
}

asio::awaitable<void> Heartbeat::loop() {
  try {
    co_await body();
  } catch (const std::exception& e) {
    log_.show(db::EventLevel::error, "heartbeat", fmt::format("heartbeat stopped: {}", e.what()));
  }
  finished_ = true;
  done_.cancel();
}

asio::awaitable<void> Heartbeat::body() {
  const milliseconds period{config_.turntable.heartbeat_period_ms};
  const RetryPolicy policy = modbus_policy(config_.turntable.link, config_.turntable.reconnect_timeout_s);
  const milliseconds stable = std::max(period, policy.max);  // restored: writing again for this long
  Backoff backoff(policy);
  bool failing = false;
  std::optional<SteadyClock::time_point> ok_since;
  while (!stopping_) {
    const std::error_code ec = co_await table_->async_heartbeat();
    if (stopping_) break;
    milliseconds wait = period;
    if (ec) {
      if (!failing) log_.event(db::EventLevel::warning, "heartbeat", fmt::format("heartbeat write failed: {}", ec.message()));
      failing = true;
      ok_since.reset();
      backoff.failed();
      wait = std::max(period, backoff.next_delay());
      if (is_link_loss(ec) || ec == Errc::timeout) (void)co_await table_->async_reconnect();
      if (stopping_) break;
    } else {
      ++writes_;
      const auto now = SteadyClock::now();
      if (failing && !ok_since) ok_since = now;
      if (failing && now - *ok_since >= stable) {
        log_.event(db::EventLevel::info, "heartbeat", "heartbeat restored");
        failing = false;
        backoff.reset();
      }
    }
    wake_.expires_after(wait);
    boost::system::error_code ignored;
    co_await wake_.async_wait(asio::redirect_error(asio::use_awaitable, ignored));
  }
}

asio::awaitable<std::error_code> Heartbeat::stop(bool disarm) {
  stopping_ = true;
  wake_.cancel();
  if (started_ && !finished_) {
    boost::system::error_code ignored;
    co_await done_.async_wait(asio::redirect_error(asio::use_awaitable, ignored));
  }
  if (!disarm || !table_ || !started_) co_return std::error_code{};
  co_return co_await table_->async_disarm_heartbeat();
}

}  // namespace compass::rig
