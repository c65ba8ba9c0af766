// The compass unit of a run (unit_link.hpp).
#include "compass/rig/station/unit_link.hpp"


#include <fmt/format.h>

#include "compass/rig/station/run_errors.hpp"

namespace compass::rig {

namespace asio = boost::asio;
using drivers::Errc;
using std::chrono::milliseconds;

namespace {

std::int64_t steady_ns(SteadyClock::time_point t) {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(t.time_since_epoch()).count();
}

}  // namespace

RetryPolicy unit_policy(const CompassConfig& compass) {
  RetryPolicy p;
  p.initial = milliseconds{50};
  p.max = milliseconds{1000};
  p.retries = 2;
  p.deadline = std::chrono::seconds{compass.reopen_timeout_s};
  return p;
}

UnitLink::UnitLink(asio::any_io_executor executor, const StationConfig& config, const std::string& expected_serial,
                   const StopToken& stop, RunLog& log)
    : executor_(std::move(executor)), config_(config), expected_serial_(expected_serial), stop_(stop), log_(log) {}

UnitLink::~UnitLink() = default;

asio::awaitable<void> UnitLink::connect() {
  drivers::CompassLinkConfig link;
  link.port = config_.compass.port;
  link.baud = config_.compass.baud;
  link.reply_timeout = milliseconds{config_.compass.reply_timeout_ms};
  unit_ = drivers::make_compass_unit(executor_, link);
  co_await identify(true);
}

asio::awaitable<void> UnitLink::identify(bool initial) {
  Backoff backoff(unit_policy(config_.compass));
  drivers::Result<drivers::UnitIdentity> id;
  for (;;) {
    stop_.check();
    id = co_await unit_->async_identify();
    if (id || !drivers::is_retryable(id.error)) break;
    backoff.failed();
    if (!backoff.retries_left()) break;
    co_await stop_.sleep_for(backoff.next_delay());
    if (!initial) co_await unit_->async_reopen();
  }
  if (!id) {
    throw DeviceFailure(id.error,
                        fmt::format("no identity from the unit on {}: {}", config_.compass.port, id.error.message()));
  }
  if (id.value.serial != expected_serial_) {
    const std::string text = fmt::format("the unit on {} is {} (model {}, firmware {}), not {}: refusing to run",
                                         config_.compass.port, id.value.serial, id.value.model, id.value.firmware,
                                         expected_serial_);
    // Recorded once, as the reason the run ends (the command prints it as its error).
    log_.event(db::EventLevel::error, "identity_mismatch", text, initial, EventRole::ending_reason);
    throw DeviceFailure(make_error_code(Errc::identity_mismatch), text, true);
  }
  identity_ = id.value;
}

asio::awaitable<void> UnitLink::reopen(const std::string& why) {
  log_.event(db::EventLevel::warning, "serial", fmt::format("{}; reopening {}", why, config_.compass.port));
  RetryPolicy policy = unit_policy(config_.compass);
  policy.retries = -1;  // bounded by the deadline: the port may take a while to come back
  Backoff backoff(policy);
  for (;;) {
    stop_.check();
    log_.progress("reopening serial port");
    std::error_code ec = co_await unit_->async_reopen();
    if (!ec) ec = co_await unit_->async_set_rate(config_.compass.stream_rate_hz);
    if (!ec) {
      co_await identify(false);
      break;
    }
    backoff.failed();
    if (!backoff.may_retry()) {
      throw Aborted(fmt::format("the unit on {} did not come back within {} s: {}", config_.compass.port,
                                config_.compass.reopen_timeout_s, ec.message()));
    }
    co_await stop_.sleep_for(backoff.next_delay());
  }
  ++serial_epoch_;
  log_.event(db::EventLevel::info, "serial", fmt::format("reopened {}", config_.compass.port));
}

asio::awaitable<void> UnitLink::start_streaming() {
  const std::error_code ec = co_await unit_->async_set_rate(config_.compass.stream_rate_hz);
  const std::string why = fmt::format("setting the stream rate: {}", ec.message());
  if (ec) co_await reopen(why);
}

asio::awaitable<std::optional<db::Sample>> UnitLink::next_sample(SteadyClock::time_point started, std::uint64_t epoch,
                                                                 const char* activity) {
  stop_.check();
  auto r = co_await unit_->async_next_sample(milliseconds{config_.compass.sample_timeout_ms});
  if (!r) {
    if (!drivers::is_retryable(r.error) && r.error != Errc::open_failed) {
      throw DeviceFailure(r.error, fmt::format("unit on {}: {}", config_.compass.port, r.error.message()));
    }
    const std::string why = r.error == Errc::timeout
                                ? fmt::format("no sample from the unit for {} ms", config_.compass.sample_timeout_ms)
                                : fmt::format("serial link: {}", r.error.message());
    co_await reopen(why);
  }
  if (serial_epoch_ != epoch) throw RestartPosition{fmt::format("serial port reopened while {}", activity)};
  if (!r) co_return std::nullopt;
  const drivers::CompassSample& s = r.value;
  if (s.host_time < started) co_return std::nullopt;
  db::Sample d;
  d.sequence = static_cast<std::int64_t>(s.sequence);
  d.device_time_ms = static_cast<std::int64_t>(s.device_time_ms);
  d.host_monotonic_ns = steady_ns(s.host_time);
  d.mag_raw_uT = s.mag_raw_uT;
  d.accel_raw_mps2 = s.accel_raw_mps2;
  d.temperature_degC = s.temperature_c;
  d.unit_heading_deg = s.unit_heading_deg;
  co_return d;
}

asio::awaitable<std::vector<db::Sample>> UnitLink::collect_samples(int count) {
  std::vector<db::Sample> samples;
  co_await unit_->async_discard_pending();
  const auto started = SteadyClock::now();
  const std::uint64_t epoch = serial_epoch_;
  log_.progress("sampling");
  while (static_cast<int>(samples.size()) < count) {
    if (auto d = co_await next_sample(started, epoch, "sampling")) samples.push_back(*d);
  }
  co_return samples;
}

asio::awaitable<void> UnitLink::collect_until(const bool& done, std::vector<db::Sample>& out) {
  co_await unit_->async_discard_pending();
  const auto started = SteadyClock::now();
  const std::uint64_t epoch = serial_epoch_;
  while (!done) {
    if (auto d = co_await next_sample(started, epoch, "sweeping")) out.push_back(*d);
  }
}

asio::awaitable<void> UnitLink::write_calibration(const drivers::UnitCalibration& wanted) {
  Backoff backoff(unit_policy(config_.compass));
  for (;;) {
    stop_.check();
    // The driver checks the CRC the unit acknowledges and reads the calibration back.
    const std::error_code ec = co_await unit_->async_write_calibration(wanted);
    if (!ec) break;
    backoff.failed();
    if (!backoff.retries_left() || (!drivers::is_retryable(ec) && ec != Errc::verify_failed)) {
      throw DeviceFailure(ec, fmt::format("writing the calibration into the unit failed: {}", ec.message()));
    }
    if (drivers::is_retryable(ec)) {
      const std::string why = fmt::format("calibration write: {}", ec.message());
      co_await reopen(why);
    } else {
      log_.event(db::EventLevel::warning, "calibration_write",
                 fmt::format("read-back differs; writing again ({})", ec.message()));
      co_await stop_.sleep_for(backoff.next_delay());
    }
  }
}

}  // namespace compass::rig
