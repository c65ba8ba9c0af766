// The turntable and encoder links of a run (table_link.hpp).
#include "compass/rig/station/table_link.hpp"

#include <algorithm>
#include <cmath>
#include <optional>

#include <fmt/format.h>

#include "compass/calib/attitude.hpp"
#include "compass/rig/station/run_errors.hpp"

namespace compass::rig {

namespace asio = boost::asio;
using drivers::AxisAngles;
using drivers::Errc;
using std::chrono::milliseconds;

drivers::ModbusEndpoint to_endpoint(const ModbusLinkConfig& l) {
  drivers::ModbusEndpoint e;
  e.transport = l.transport == "rtu" ? drivers::ModbusTransport::rtu : drivers::ModbusTransport::tcp;
  e.host = l.host;
  e.port = static_cast<std::uint16_t>(l.port);
  e.device = l.device;
  e.baud = l.baud;
  e.parity = l.parity;
  e.data_bits = l.data_bits;
  e.stop_bits = l.stop_bits;
  e.unit_id = l.unit_id;
  e.response_timeout_ms = l.response_timeout_ms;
  e.connect_timeout_ms = std::max(1000, l.response_timeout_ms);
  return e;
}

drivers::TurntableConfig to_driver(const TurntableConfig& t) {
  drivers::TurntableConfig c;
  c.endpoint = to_endpoint(t.link);
  c.registers.word_order = t.link.low_word_first ? drivers::WordOrder::low_word_first : drivers::WordOrder::high_word_first;
  c.travel = t.travel;
  c.command_timeout_ms = std::max(2000, 4 * t.link.response_timeout_ms);
  return c;
}

drivers::EncoderConfig to_driver(const EncoderConfig& e) {
  drivers::EncoderConfig c;
  c.endpoint = to_endpoint(e.link);
  c.registers.word_order = e.link.low_word_first ? drivers::WordOrder::low_word_first : drivers::WordOrder::high_word_first;
  c.counts_per_rev = e.counts_per_rev;
  c.zero_offset_deg = {e.heading_zero_deg, e.pitch_zero_deg, e.roll_zero_deg};
  return c;
}

RetryPolicy modbus_policy(const ModbusLinkConfig& link, int reconnect_timeout_s) {
  RetryPolicy p;
  p.initial = milliseconds{link.backoff_initial_ms};
  p.max = milliseconds{link.backoff_max_ms};
  p.retries = link.retries;
  p.deadline = std::chrono::seconds{reconnect_timeout_s};
  return p;
}

bool is_link_loss(const std::error_code& ec) {
  return ec == Errc::connection_lost || ec == Errc::not_connected || ec == Errc::open_failed;
}

asio::awaitable<void> connect_with_retries(const std::function<asio::awaitable<std::error_code>()>& connect,
                                           const std::string& name, const drivers::ModbusEndpoint& endpoint,
                                           const RetryPolicy& policy, const StopToken& stop) {
  RetryPolicy attempts = policy;
  attempts.deadline = milliseconds{0};  // bounded by the retries: nothing has started yet
  Backoff backoff(attempts);
  std::error_code ec;
  for (;;) {
    stop.check();
    ec = co_await connect();
    if (!ec) co_return;
    backoff.failed();
    if (!backoff.may_retry()) break;
    co_await stop.sleep_for(backoff.next_delay());
  }
  throw DeviceFailure(ec, fmt::format("cannot connect to the {} at {}: {}", name, endpoint.describe(), ec.message()));
}

namespace {

double angle_gap_deg(const AxisAngles& a, const AxisAngles& b) {
  return std::max({std::abs(calib::wrap_deg_180(a.heading_deg - b.heading_deg)), std::abs(a.pitch_deg - b.pitch_deg),
                   std::abs(a.roll_deg - b.roll_deg)});
}

}  // namespace

/// The state of a link from its first failed request until it carries requests again: a link
/// that was reconnected is on probation for the backoff's cap, and one that drops again meanwhile
/// (a flap) is still in the same outage, with the same backoff and deadline.
struct TableLink::Outage {
  explicit Outage(const RetryPolicy& policy) : backoff(policy) {}
  Backoff backoff;
  int retries = 0;           ///< retries of failed requests (each a `retry` event)
  int connects = 0;          ///< connection attempts
  int drops = 0;             ///< links lost again after a successful connect, before a request completed
  int flaps = 0;             ///< links lost again on probation, after requests completed
  bool lost = false;         ///< `connection_lost` reported
  bool reconnected = false;  ///< connected again; `reconnect` is reported with the next completed request
  bool recovery_reported = false;
  std::optional<SteadyClock::time_point> probation_since;  ///< first completed request after a reconnect

  void clear() { *this = Outage(backoff.policy()); }
};

TableLink::TableLink(asio::any_io_executor executor, const StationConfig& config, const StopToken& stop, RunLog& log)
    : executor_(std::move(executor)),
      config_(config),
      stop_(stop),
      log_(log),
      table_outage_(std::make_unique<Outage>(modbus_policy(config.turntable.link, config.turntable.reconnect_timeout_s))),
      encoder_outage_(std::make_unique<Outage>(modbus_policy(config.encoder.link, config.turntable.reconnect_timeout_s))) {}

TableLink::~TableLink() = default;

TableLink::Outage& TableLink::outage(Device device) {
  return device == Device::turntable ? *table_outage_ : *encoder_outage_;
}

void TableLink::close() {
  encoder_.reset();
  table_.reset();
}

asio::awaitable<void> TableLink::connect_table() {
  table_ = drivers::make_modbus_turntable(executor_, to_driver(config_.turntable));
  const std::function<asio::awaitable<std::error_code>()> connect = [this] { return table_->async_reconnect(); };
  const RetryPolicy policy = modbus_policy(config_.turntable.link, config_.turntable.reconnect_timeout_s);
  co_await connect_with_retries(connect, "turntable", to_endpoint(config_.turntable.link), policy, stop_);
}

asio::awaitable<void> TableLink::connect_encoder() {
  encoder_ = drivers::make_modbus_encoder(executor_, to_driver(config_.encoder));
  const std::function<asio::awaitable<std::error_code>()> connect = [this] { return encoder_->async_reconnect(); };
  const RetryPolicy policy = modbus_policy(config_.encoder.link, config_.turntable.reconnect_timeout_s);
  co_await connect_with_retries(connect, "encoder", to_endpoint(config_.encoder.link), policy, stop_);
}

asio::awaitable<void> TableLink::call(Device device, const char* what, const Operation& op, Access access) {
  const ModbusLinkConfig& cfg = device == Device::turntable ? config_.turntable.link : config_.encoder.link;
  const char* name = device == Device::turntable ? "turntable" : "encoder";
  Outage& o = outage(device);
  for (;;) {
    stop_.check();
    const std::error_code ec = co_await op();
    if (!ec) {
      const auto now = SteadyClock::now();
      const double seconds = std::chrono::duration<double>(now - o.backoff.first_failure().value_or(now)).count();
      const std::string endpoint = to_endpoint(cfg).describe();
      if (o.reconnected) {
        o.reconnected = false;
        o.probation_since = now;
        if (!o.recovery_reported) {
          o.recovery_reported = true;
          std::string text = fmt::format("{} reconnected to {}", name, endpoint);
          if (o.connects > 1 || o.drops > 0) {
            text += fmt::format(" (after {} connection attempts, {} links dropped at once, {:.1f} s)", o.connects,
                                o.drops, seconds);
          }
          log_.event(db::EventLevel::info, "reconnect", text);
        }
      } else if (!o.probation_since || now - *o.probation_since >= o.backoff.policy().max) {
        if (o.flaps > 0) {
          log_.event(db::EventLevel::info, "reconnect",
                     fmt::format("{} link to {} stable again (dropped {} times after reconnecting, {:.1f} s)", name,
                                 endpoint, o.flaps, seconds));
        }
        o.clear();
      }
      co_return;
    }
    if (o.probation_since) {  // dropped again soon after it came back: the same outage
      ++o.flaps;
      o.probation_since.reset();
    }
    if (ec == Errc::device_fault) {
      drivers::TableStatus st = co_await read_status();
      throw TableFaulted{st};
    }
    const bool device_failed = ec == Errc::device_failure;
    if (ec == Errc::out_of_travel || ec == Errc::illegal_function || ec == Errc::illegal_address ||
        ec == Errc::illegal_value || ec == Errc::cancelled) {
      throw DeviceFailure(ec, fmt::format("{} {}: {}", name, what, ec.message()));
    }
    if (device_failed && access == Access::command) {
      // The device failed while executing a command: nothing is known about what it did.
      throw Aborted(fmt::format("{} {}: {} (Modbus exception 4)", name, what, ec.message()));
    }
    o.backoff.failed();
    const bool lost = is_link_loss(ec);
    if (!lost && o.retries < cfg.retries) {
      ++o.retries;
      const milliseconds delay = o.backoff.next_delay();
      log_.event(db::EventLevel::warning, "retry",
                 fmt::format("{} {}: {} (attempt {} of {}, next in {} ms)", name, what, ec.message(), o.retries,
                             cfg.retries, delay.count()));
      co_await stop_.sleep_for(delay);
      continue;
    }
    if (device_failed) {
      throw Aborted(fmt::format("{} {}: {} (Modbus exception 4) after {} retries", name, what, ec.message(), o.retries));
    }
    // The link is gone (or stays silent after every retry): reconnect, then go on.
    co_await reconnect(device, what, ec);
  }
}

asio::awaitable<void> TableLink::reconnect(Device device, const char* what, const std::error_code& ec) {
  const ModbusLinkConfig& cfg = device == Device::turntable ? config_.turntable.link : config_.encoder.link;
  const char* name = device == Device::turntable ? "turntable" : "encoder";
  const std::string endpoint = to_endpoint(cfg).describe();
  Outage& o = outage(device);
  if (!o.lost) {
    o.lost = true;
    log_.event(db::EventLevel::warning, "connection_lost",
               fmt::format("{} {}: {}; reconnecting to {}", name, what, ec.message(), endpoint));
  } else if (o.reconnected) {
    ++o.drops;  // connected, and lost again before a request completed
  }
  o.reconnected = false;
  std::string last = ec.message();
  for (;;) {
    stop_.check();
    if (o.connects > 0) co_await stop_.sleep_for(o.backoff.next_delay());
    if (o.backoff.expired()) {
      if (o.flaps > 0) {
        throw Aborted(fmt::format("{} link to {} unstable: dropped {} times within {} s of reconnecting ({} connection "
                                  "attempts, last: {})",
                                  name, endpoint, o.flaps, config_.turntable.reconnect_timeout_s, o.connects, last));
      }
      throw Aborted(fmt::format("{} link lost: no completed request from {} within {} s ({} connection attempts, last: {})",
                                name, endpoint, config_.turntable.reconnect_timeout_s, o.connects, last));
    }
    log_.progress(fmt::format("reconnecting {}", name));
    const std::error_code rc =
        device == Device::turntable ? co_await table_->async_reconnect() : co_await encoder_->async_reconnect();
    ++o.connects;
    if (!rc) break;
    last = rc.message();
  }
  ++link_epoch_;
  o.reconnected = true;
}

asio::awaitable<drivers::TableStatus> TableLink::read_status() {
  drivers::TableStatus st;
  const Operation op = [&]() -> asio::awaitable<std::error_code> {
    auto r = co_await table_->async_read_status();
    if (r) st = r.value;
    co_return r.error;
  };
  co_await call(Device::turntable, "read status", op, Access::read);
  co_return st;
}

asio::awaitable<drivers::TableStatus> TableLink::check_table() {
  drivers::TableStatus st = co_await read_status();
  if (st.fault || st.estop || st.heartbeat_lost) throw TableFaulted{st};
  co_return st;
}

asio::awaitable<drivers::EncoderReading> TableLink::read_encoder() {
  drivers::EncoderReading reading;
  int invalid = 0;
  for (;;) {
    std::error_code invalid_ec;
    const Operation op = [&]() -> asio::awaitable<std::error_code> {
      auto r = co_await encoder_->async_read();
      if (r.error == Errc::invalid_reading) {
        invalid_ec = r.error;
        co_return std::error_code{};
      }
      if (r) reading = r.value;
      co_return r.error;
    };
    co_await call(Device::encoder, "read", op, Access::read);
    if (!invalid_ec) co_return reading;
    // The encoder says its position is not valid: that is a fault of the truth itself.
    if (invalid == 0) log_.event(db::EventLevel::warning, "encoder_invalid", "the encoder reports its position as not valid");
    if (++invalid * config_.turntable.poll_period_ms > config_.turntable.fault_abort_after_s * 1000) {
      throw Aborted(fmt::format("the encoder reported an invalid position for {} s", config_.turntable.fault_abort_after_s));
    }
    log_.progress("waiting: encoder not valid");
    co_await stop_.sleep_for(milliseconds{config_.turntable.poll_period_ms});
  }
}

asio::awaitable<void> TableLink::home() {
  log_.progress("homing");
  log_.event(db::EventLevel::info, "home", "the table is not homed: homing");
  const Operation op = [this] { return table_->async_home(); };
  co_await call(Device::turntable, "home", op, Access::command);
  const auto deadline = SteadyClock::now() + milliseconds{config_.turntable.home_timeout_ms};
  for (;;) {
    co_await stop_.sleep_for(milliseconds{config_.turntable.poll_period_ms});
    const drivers::TableStatus st = co_await check_table();
    if (st.homed && !st.moving) break;
    if (SteadyClock::now() > deadline) {
      throw Aborted(fmt::format("the table did not report homed within {} ms", config_.turntable.home_timeout_ms));
    }
  }
  log_.event(db::EventLevel::info, "home", "homed");
}

asio::awaitable<void> TableLink::handle_fault(drivers::TableStatus status) {
  log_.event(db::EventLevel::error, "fault",
             fmt::format("table {}: stopping and waiting for it to be cleared", describe_fault(status)));
  (void)co_await table_->async_stop();
  const auto deadline = SteadyClock::now() + std::chrono::seconds(config_.turntable.fault_abort_after_s);
  auto last_clear = SteadyClock::time_point{};
  for (;;) {
    stop_.check();
    const drivers::TableStatus st = co_await read_status();
    if (!st.fault && !st.estop && !st.heartbeat_lost) {
      status = st;
      break;
    }
    if (st.estop) {
      log_.progress("waiting: e-stop pressed");
    } else if (SteadyClock::now() - last_clear > std::chrono::seconds(1)) {
      // The cause is gone (e-stop released, heartbeat running again): clear the latched fault.
      last_clear = SteadyClock::now();
      log_.progress("clearing fault");
      const std::error_code ec = co_await table_->async_clear_fault();
      log_.event(db::EventLevel::info, "clear_fault",
                 ec ? fmt::format("clear fault ({}): {}", describe_fault(st), ec.message())
                    : fmt::format("clear fault sent ({})", describe_fault(st)));
    }
    if (SteadyClock::now() > deadline) {
      throw Aborted(
          fmt::format("table {} not cleared within {} s", describe_fault(st), config_.turntable.fault_abort_after_s));
    }
    co_await stop_.sleep_for(milliseconds{std::max(config_.turntable.poll_period_ms, 50)});
  }
  log_.event(db::EventLevel::info, "fault_cleared", "the table is ready again; repeating the interrupted position");
  if (!status.homed) co_await home();
}

asio::awaitable<void> TableLink::prepare() {
  commanded_ = true;
  for (int round = 0;; ++round) {
    std::optional<drivers::TableStatus> fault;
    try {
      const drivers::TableStatus st = co_await check_table();
      if (!st.homed) co_await home();
      const Operation op = [this] { return table_->async_set_max_rate(config_.turntable.max_rate_deg_per_s); };
      co_await call(Device::turntable, "set max rate", op, Access::command);
      co_return;
    } catch (const TableFaulted& f) {
      fault = f.status;
    }
    if (round > 3) throw Aborted("the table keeps faulting while being prepared: " + describe_fault(*fault));
    co_await handle_fault(*fault);
  }
}

asio::awaitable<double> TableLink::move_and_settle(const AxisAngles& setpoint) {
  if (!table_->travel().contains(setpoint)) {
    throw DeviceFailure(make_error_code(Errc::out_of_travel),
                        fmt::format("setpoint (heading {:g}, pitch {:g}, roll {:g}) is outside the travel", setpoint.heading_deg,
                                    setpoint.pitch_deg, setpoint.roll_deg));
  }
  for (;;) {
    const std::uint64_t epoch = link_epoch_;
    log_.progress("moving");
    const auto t0 = SteadyClock::now();
    const Operation op = [&] { return table_->async_move_to(setpoint); };
    co_await call(Device::turntable, "move", op, Access::command);
    std::optional<SteadyClock::time_point> inside_since;
    for (;;) {
      stop_.check();
      if (link_epoch_ != epoch) break;  // reconnected: the table may not have the setpoint
      co_await check_table();
      const drivers::EncoderReading enc = co_await read_encoder();
      const auto now = SteadyClock::now();
      if (angle_gap_deg(enc.angles, setpoint) <= config_.turntable.in_position_window_deg) {
        if (!inside_since) inside_since = now;
        log_.progress("settling");
        if (now - *inside_since >= milliseconds{config_.turntable.settle_time_ms}) {
          co_return std::chrono::duration<double, std::milli>(now - t0).count();
        }
      } else {
        inside_since.reset();
      }
      if (now - t0 > milliseconds{config_.turntable.settle_timeout_ms}) {
        throw SettleTimeout{std::chrono::duration<double>(now - t0).count()};
      }
      co_await stop_.sleep_for(milliseconds{config_.turntable.poll_period_ms});
    }
    log_.event(db::EventLevel::info, "recheck", "link re-established: commanding the position again and re-checking it");
  }
}

asio::awaitable<void> TableLink::command_move(const AxisAngles& setpoint) {
  if (!table_->travel().contains(setpoint)) {
    throw DeviceFailure(make_error_code(Errc::out_of_travel),
                        fmt::format("setpoint (heading {:g}, pitch {:g}, roll {:g}) is outside the travel", setpoint.heading_deg,
                                    setpoint.pitch_deg, setpoint.roll_deg));
  }
  const Operation op = [&] { return table_->async_move_to(setpoint); };
  co_await call(Device::turntable, "move", op, Access::command);
}

asio::awaitable<void> TableLink::set_max_rate(double rate_deg_per_s) {
  const Operation op = [&] { return table_->async_set_max_rate(rate_deg_per_s); };
  co_await call(Device::turntable, "set max rate", op, Access::command);
}

asio::awaitable<std::error_code> TableLink::stop() { co_return co_await table_->async_stop(); }

}  // namespace compass::rig
