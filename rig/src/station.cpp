#include "compass/rig/station.hpp"

#include <signal.h>

#include <algorithm>
#include <cmath>
#include <iostream>
#include <mutex>
#include <numeric>
#include <sstream>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/redirect_error.hpp>
#include <boost/asio/signal_set.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/this_coro.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "compass/calib/attitude.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/heading.hpp"
#include "compass/drivers/compass_unit.hpp"
#include "compass/db/record_writer.hpp"
#include "compass/drivers/modbus.hpp"
#include "compass/rig/station_lock.hpp"
#include "compass/rig/version.hpp"
#include "calibration_io.hpp"
#include "records.hpp"
#include "report.hpp"

namespace compass::rig {

namespace asio = boost::asio;
using drivers::AxisAngles;
using drivers::Errc;
using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

namespace {

// ---- control flow inside the run (exceptions unwind the coroutine to where it is handled) ----

/// SIGINT/SIGTERM arrived.
struct Interrupted {
  int signal_number;
};
/// A fault or a lost device that was not cleared in time: the run stays resumable.
struct Aborted : std::runtime_error {
  using std::runtime_error::runtime_error;
};
/// A device error repeating cannot fix (wrong unit, refused setpoint, ...).
struct DeviceFailure : std::runtime_error {
  DeviceFailure(std::error_code ec, const std::string& what) : std::runtime_error(what), code(ec) {}
  std::error_code code;
};
/// The table reports a fault or an e-stop; handled by the position loop.
struct TableFaulted {
  drivers::TableStatus status;
};
/// The table did not settle in time.
struct SettleTimeout {
  double seconds;
};
/// The calibration cannot be fitted from the recorded samples: the unit fails.
struct FitFailed : std::runtime_error {
  using std::runtime_error::runtime_error;
};
/// Something happened that invalidates the position in progress (reconnect, moved table).
struct RestartPosition {
  std::string reason;
};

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

bool is_link_loss(const std::error_code& ec) {
  return ec == Errc::connection_lost || ec == Errc::not_connected || ec == Errc::open_failed;
}

std::string describe_fault(const drivers::TableStatus& s) {
  static const char* const kNames[] = {"none", "setpoint out of range", "following error", "e-stop", "not homed",
                                       "heartbeat lost"};
  const auto code = static_cast<unsigned>(s.fault_code);
  std::string text = fmt::format("fault {} ({})", code, code < 6 ? kNames[code] : "unknown");
  if (s.estop) text += ", e-stop pressed";
  if (s.heartbeat_lost) text += ", heartbeat lost";
  return text;
}

double angle_gap_deg(const AxisAngles& a, const AxisAngles& b) {
  return std::max({std::abs(calib::wrap_deg_180(a.heading_deg - b.heading_deg)), std::abs(a.pitch_deg - b.pitch_deg),
                   std::abs(a.roll_deg - b.roll_deg)});
}

AxisAngles mean_angles(const AxisAngles& a, const AxisAngles& b) {
  AxisAngles m;
  m.heading_deg = calib::wrap_deg_360(a.heading_deg + 0.5 * calib::wrap_deg_180(b.heading_deg - a.heading_deg));
  m.pitch_deg = 0.5 * (a.pitch_deg + b.pitch_deg);
  m.roll_deg = 0.5 * (a.roll_deg + b.roll_deg);
  return m;
}

std::int64_t steady_ns(Clock::time_point t) {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(t.time_since_epoch()).count();
}

drivers::UnitCalibration to_unit(const db::Calibration& c) {
  return {c.mag_matrix, c.mag_offset_uT, c.accel_matrix, c.accel_offset_mps2};
}

struct UnitHeadingStats {
  std::size_t positions = 0;
  std::size_t samples = 0;
  std::size_t missing = 0;  ///< samples without a unit heading
  double peak_abs_deg = 0.0;
  double rms_deg = 0.0;
};

/// Heading errors of the unit's own heading (what it computes with the coefficients it holds),
/// per position mean as in calib::heading_error_stats.
UnitHeadingStats unit_heading_stats(const std::vector<db::Position>& positions, double north_offset_deg) {
  UnitHeadingStats st;
  double sum_sq = 0.0;
  for (const db::Position& p : positions) {
    if (std::abs(p.truth_pitch_deg) > calib::kMaxHeadingPitchDeg) continue;
    const auto with_heading = static_cast<std::size_t>(
        std::count_if(p.samples.begin(), p.samples.end(), [](const db::Sample& s) { return s.unit_heading_deg.has_value(); }));
    st.missing += p.samples.size() - with_heading;
    const std::optional<double> mean = unit_heading_error_deg(p, north_offset_deg);
    if (!mean) continue;
    st.peak_abs_deg = std::max(st.peak_abs_deg, std::abs(*mean));
    sum_sq += *mean * *mean;
    st.samples += with_heading;
    ++st.positions;
  }
  if (st.positions > 0) st.rms_deg = std::sqrt(sum_sq / static_cast<double>(st.positions));
  return st;
}

std::string json_line(const nlohmann::json& j) { return j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace); }

// ---- the run ----

class StationRun {
 public:
  StationRun(const StationConfig& config, const RunOptions& options, asio::io_context& io, db::RunStore& store,
             RunOutput& output)
      : config_(config), options_(options), io_(io), store_(store), out_(output), writer_(store) {}

  RunResult result;

  asio::awaitable<void> main();
  void request_stop(int signal_number) {
    if (stop_signal_ == 0) stop_signal_ = signal_number;
  }
  bool stop_requested() const { return stop_signal_ != 0; }

 private:
  // devices
  asio::awaitable<void> connect_devices();
  asio::awaitable<void> heartbeat_loop();
  asio::awaitable<void> heartbeat_body();
  asio::awaitable<void> prepare_table();
  asio::awaitable<void> home_table();
  asio::awaitable<void> handle_table_fault(drivers::TableStatus status);
  asio::awaitable<void> reopen_compass(const std::string& why);
  asio::awaitable<void> identify_unit(bool initial);

  // Modbus calls with retries, backoff and reconnects
  enum class Link { turntable, encoder };
  // Arguments of coroutines are named lvalues passed by reference: g++ 12 may destroy
  // temporaries (lambdas, std::function, strings) handed to a coroutine twice.
  using Operation = std::function<asio::awaitable<std::error_code>()>;
  asio::awaitable<void> modbus_call(Link link, const char* what, const Operation& op);
  asio::awaitable<drivers::TableStatus> read_status();
  asio::awaitable<drivers::EncoderReading> read_encoder();
  asio::awaitable<drivers::TableStatus> check_table();

  // positions
  asio::awaitable<void> run_phase(db::Phase phase, const std::vector<AxisAngles>& positions, int samples_per_position);
  asio::awaitable<void> do_position(db::Phase phase, int index, const AxisAngles& setpoint, int samples);
  asio::awaitable<double> move_and_settle(const AxisAngles& setpoint);
  asio::awaitable<std::vector<db::Sample>> collect_samples(int count);
  /// Hands the position to the writer and resumes once it is on disk (or throws its DbError);
  /// the io thread, and with it the heartbeat, never waits for the fsync.
  asio::awaitable<db::PositionId> record_durably(const db::Position& position);
  /// Waits for every queued event, then throws if one of them could not be recorded.
  void flush_records();

  // calibration and certificate
  asio::awaitable<void> calibrate_and_write();
  void certify_and_finish();

  // helpers
  asio::awaitable<void> sleep_for(Clock::duration d);
  void check_stop() const {
    if (stop_signal_ != 0) throw Interrupted{stop_signal_};
  }
  void event(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level = false);
  void progress(std::string activity);
  void setup_run();
  std::string db_display_path() const {
    std::error_code ec;
    const auto absolute = std::filesystem::absolute(store_.path(), ec);
    return ec ? store_.path().string() : absolute.string();
  }

  const StationConfig& config_;
  const RunOptions& options_;
  asio::io_context& io_;
  db::RunStore& store_;
  RunOutput& out_;

  std::unique_ptr<drivers::Turntable> table_;
  std::unique_ptr<drivers::Turntable> heartbeat_table_;
  std::unique_ptr<drivers::Encoder> encoder_;
  std::unique_ptr<drivers::CompassUnit> unit_;
  drivers::UnitIdentity identity_;

  db::RunId run_id_ = 0;
  double north_offset_deg_ = 0.0;
  double limit_deg_ = 0.5;
  std::optional<db::Calibration> calibration_;
  db::ResumePoint resume_;

  int stop_signal_ = 0;
  bool heartbeat_stop_ = false;
  bool heartbeat_done_ = false;
  bool heartbeat_started_ = false;
  bool table_commanded_ = false;  ///< false until the run first commands the table
  std::uint64_t link_epoch_ = 0;  ///< +1 for every Modbus reconnect of the main links
  std::uint64_t serial_epoch_ = 0;

  std::string phase_name_ = "connect";
  int phase_done_ = 0;
  int phase_count_ = 0;
  std::optional<double> last_error_deg_;
  int warnings_ = 0;
  int errors_ = 0;
  Clock::time_point started_ = Clock::now();

  std::mutex record_failure_mutex_;
  std::string record_failure_;  ///< the first event the writer could not record
  db::RecordWriter writer_;     ///< last: drained while everything above still exists
};

asio::awaitable<db::PositionId> StationRun::record_durably(const db::Position& position) {
  // Not a coroutine itself (see ModbusLink::run_on_worker): the completion comes on the
  // writer's thread and is handed back on the awaiting coroutine's executor.
  auto initiation = [this, &position](auto handler) {
    auto ex = asio::get_associated_executor(handler, io_.get_executor());
    auto guard = asio::make_work_guard(ex);
    auto shared = std::make_shared<decltype(handler)>(std::move(handler));
    writer_.submit(run_id_, position, [shared, ex, guard](std::exception_ptr error, db::PositionId id) mutable {
      asio::post(ex, [shared, error, id]() mutable { std::move (*shared)(error, id); });
      guard.reset();
    });
  };
  return asio::async_initiate<const asio::use_awaitable_t<>&, void(std::exception_ptr, db::PositionId)>(
      std::move(initiation), asio::use_awaitable);
}

void StationRun::flush_records() {
  writer_.flush();
  std::lock_guard lock(record_failure_mutex_);
  if (!record_failure_.empty()) throw std::runtime_error(record_failure_);
}

asio::awaitable<void> StationRun::sleep_for(Clock::duration d) {
  asio::steady_timer timer(co_await asio::this_coro::executor, d);
  boost::system::error_code ignored;
  co_await timer.async_wait(asio::redirect_error(asio::use_awaitable, ignored));
}

void StationRun::event(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level) {
  if (level == db::EventLevel::warning) ++warnings_;
  if (level == db::EventLevel::error) ++errors_;
  out_.event(level, kind, detail);
  db::Event e;
  if (run_id_ != 0 && !station_level) e.run_id = run_id_;
  e.level = level;
  e.kind = kind;
  e.detail = detail;
  // Queued behind the positions, in order; a failure surfaces at the next flush_records().
  writer_.submit(std::move(e), [this, kind](std::exception_ptr error, db::EventId) {
    if (!error) return;
    std::lock_guard lock(record_failure_mutex_);
    if (!record_failure_.empty()) return;
    try {
      std::rethrow_exception(error);
    } catch (const std::exception& x) {
      record_failure_ = fmt::format("recording the {} event failed: {}", kind, x.what());
    } catch (...) {
      record_failure_ = fmt::format("recording the {} event failed", kind);
    }
  });
}

void StationRun::progress(std::string activity) {
  ProgressState s;
  s.phase = phase_name_;
  s.position = phase_done_;
  s.positions = phase_count_;
  const int cal_left = static_cast<int>(config_.schedule.positions.size() - resume_.calibration_indices.size());
  const int ver_left = static_cast<int>(config_.verify.positions.size() - resume_.verification_indices.size());
  s.remaining_total = std::max(0, cal_left) + std::max(0, ver_left);
  s.last_heading_error_deg = last_error_deg_;
  s.activity = std::move(activity);
  out_.progress(s);
}

asio::awaitable<void> StationRun::modbus_call(Link link, const char* what, const Operation& op) {
  const ModbusLinkConfig& cfg = link == Link::turntable ? config_.turntable.link : config_.encoder.link;
  const char* device = link == Link::turntable ? "turntable" : "encoder";
  int attempts = 0;
  milliseconds backoff{cfg.backoff_initial_ms};
  for (;;) {
    check_stop();
    const std::error_code ec = co_await op();
    if (!ec) co_return;
    if (ec == Errc::device_fault) {
      drivers::TableStatus st = co_await read_status();
      throw TableFaulted{st};
    }
    if (ec == Errc::out_of_travel || ec == Errc::illegal_function || ec == Errc::illegal_address ||
        ec == Errc::illegal_value || ec == Errc::device_failure || ec == Errc::cancelled) {
      throw DeviceFailure(ec, fmt::format("{} {}: {}", device, what, ec.message()));
    }
    const bool lost = is_link_loss(ec);
    if (!lost && attempts < cfg.retries) {
      ++attempts;
      event(db::EventLevel::warning, "retry",
            fmt::format("{} {}: {} (attempt {} of {}, next in {} ms)", device, what, ec.message(), attempts,
                        cfg.retries, backoff.count()));
      co_await sleep_for(backoff);
      backoff = std::min(backoff * 2, milliseconds{cfg.backoff_max_ms});
      continue;
    }
    // The link is gone (or stays silent after every retry): reconnect, then go on.
    event(db::EventLevel::warning, "connection_lost",
          fmt::format("{} {}: {}; reconnecting to {}", device, what, ec.message(), to_endpoint(cfg).describe()));
    const auto deadline = Clock::now() + std::chrono::seconds(config_.turntable.reconnect_timeout_s);
    milliseconds wait{cfg.backoff_initial_ms};
    for (;;) {
      check_stop();
      progress(fmt::format("reconnecting {}", device));
      const std::error_code rc =
          link == Link::turntable ? co_await table_->async_reconnect() : co_await encoder_->async_reconnect();
      if (!rc) break;
      if (Clock::now() > deadline) {
        throw Aborted(fmt::format("{} link lost: no connection to {} within {} s ({})", device,
                                  to_endpoint(cfg).describe(), config_.turntable.reconnect_timeout_s, rc.message()));
      }
      co_await sleep_for(wait);
      wait = std::min(wait * 2, milliseconds{cfg.backoff_max_ms});
    }
    ++link_epoch_;
    event(db::EventLevel::info, "reconnect", fmt::format("{} reconnected to {}", device, to_endpoint(cfg).describe()));
    attempts = 0;
    backoff = milliseconds{cfg.backoff_initial_ms};
  }
}

asio::awaitable<drivers::TableStatus> StationRun::read_status() {
  drivers::TableStatus st;
  const Operation op = [&]() -> asio::awaitable<std::error_code> {
    auto r = co_await table_->async_read_status();
    if (r) st = r.value;
    co_return r.error;
  };
  co_await modbus_call(Link::turntable, "read status", op);
  co_return st;
}

asio::awaitable<drivers::TableStatus> StationRun::check_table() {
  drivers::TableStatus st = co_await read_status();
  if (st.fault || st.estop || st.heartbeat_lost) throw TableFaulted{st};
  co_return st;
}

asio::awaitable<drivers::EncoderReading> StationRun::read_encoder() {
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
    co_await modbus_call(Link::encoder, "read", op);
    if (!invalid_ec) co_return reading;
    // The encoder says its position is not valid: that is a fault of the truth itself.
    if (invalid == 0) event(db::EventLevel::warning, "encoder_invalid", "the encoder reports its position as not valid");
    if (++invalid * config_.turntable.poll_period_ms > config_.turntable.fault_abort_after_s * 1000) {
      throw Aborted(fmt::format("the encoder reported an invalid position for {} s", config_.turntable.fault_abort_after_s));
    }
    progress("waiting: encoder not valid");
    co_await sleep_for(milliseconds{config_.turntable.poll_period_ms});
  }
}

asio::awaitable<void> StationRun::heartbeat_loop() {
  try {
    co_await heartbeat_body();
  } catch (const std::exception& e) {
    out_.event(db::EventLevel::error, "heartbeat", fmt::format("heartbeat stopped: {}", e.what()));
  }
  heartbeat_done_ = true;
}

asio::awaitable<void> StationRun::heartbeat_body() {
  bool failing = false;
  const milliseconds period{config_.turntable.heartbeat_period_ms};
  while (!heartbeat_stop_) {
    const std::error_code ec = co_await heartbeat_table_->async_heartbeat();
    if (ec && !heartbeat_stop_) {
      if (!failing) {
        event(db::EventLevel::warning, "heartbeat", fmt::format("heartbeat write failed: {}", ec.message()));
      }
      failing = true;
      if (is_link_loss(ec) || ec == Errc::timeout) (void)co_await heartbeat_table_->async_reconnect();
    } else if (failing && !ec) {
      failing = false;
      event(db::EventLevel::info, "heartbeat", "heartbeat restored");
    }
    if (!heartbeat_stop_) co_await sleep_for(period);
  }
}

asio::awaitable<void> StationRun::connect_devices() {
  auto ex = co_await asio::this_coro::executor;
  table_ = drivers::make_modbus_turntable(ex, to_driver(config_.turntable));
  heartbeat_table_ = drivers::make_modbus_turntable(ex, to_driver(config_.turntable));
  encoder_ = drivers::make_modbus_encoder(ex, to_driver(config_.encoder));

  struct Target {
    const char* name;
    std::function<asio::awaitable<std::error_code>()> connect;
    const ModbusLinkConfig* link;
  };
  const Target targets[] = {
      {"turntable", [this] { return table_->async_reconnect(); }, &config_.turntable.link},
      {"turntable (heartbeat)", [this] { return heartbeat_table_->async_reconnect(); }, &config_.turntable.link},
      {"encoder", [this] { return encoder_->async_reconnect(); }, &config_.encoder.link},
  };
  for (const Target& t : targets) {
    std::error_code ec;
    for (int attempt = 0; attempt < 3; ++attempt) {
      check_stop();
      ec = co_await t.connect();
      if (!ec) break;
      co_await sleep_for(milliseconds{200 * (attempt + 1)});
    }
    if (ec) {
      throw DeviceFailure(ec, fmt::format("cannot connect to the {} at {}: {}", t.name, to_endpoint(*t.link).describe(),
                                          ec.message()));
    }
  }

  drivers::CompassLinkConfig link;
  link.port = config_.compass.port;
  link.baud = config_.compass.baud;
  link.reply_timeout = milliseconds{config_.compass.reply_timeout_ms};
  unit_ = drivers::make_compass_unit(ex, link);
  co_await identify_unit(true);
}

asio::awaitable<void> StationRun::identify_unit(bool initial) {
  drivers::Result<drivers::UnitIdentity> id;
  for (int attempt = 0; attempt < 3; ++attempt) {
    check_stop();
    id = co_await unit_->async_identify();
    if (id || !drivers::is_retryable(id.error)) break;
    if (!initial) co_await unit_->async_reopen();
  }
  if (!id) {
    throw DeviceFailure(id.error, fmt::format("no identity from the unit on {}: {}", config_.compass.port, id.error.message()));
  }
  if (id.value.serial != options_.unit_serial) {
    const std::string text = fmt::format("the unit on {} is {} (model {}, firmware {}), not {}: refusing to run",
                                         config_.compass.port, id.value.serial, id.value.model, id.value.firmware,
                                         options_.unit_serial);
    event(db::EventLevel::error, "identity_mismatch", text, initial);
    throw DeviceFailure(make_error_code(Errc::identity_mismatch), text);
  }
  identity_ = id.value;
}

asio::awaitable<void> StationRun::reopen_compass(const std::string& why) {
  event(db::EventLevel::warning, "serial", fmt::format("{}; reopening {}", why, config_.compass.port));
  const auto deadline = Clock::now() + std::chrono::seconds(config_.compass.reopen_timeout_s);
  milliseconds wait{50};
  for (;;) {
    check_stop();
    progress("reopening serial port");
    std::error_code ec = co_await unit_->async_reopen();
    if (!ec) ec = co_await unit_->async_set_rate(config_.compass.stream_rate_hz);
    if (!ec) {
      co_await identify_unit(false);
      break;
    }
    if (Clock::now() > deadline) {
      throw Aborted(fmt::format("the unit on {} did not come back within {} s: {}", config_.compass.port,
                                config_.compass.reopen_timeout_s, ec.message()));
    }
    co_await sleep_for(wait);
    wait = std::min(wait * 2, milliseconds{1000});
  }
  ++serial_epoch_;
  event(db::EventLevel::info, "serial", fmt::format("reopened {}", config_.compass.port));
}

asio::awaitable<void> StationRun::home_table() {
  progress("homing");
  event(db::EventLevel::info, "home", "the table is not homed: homing");
  const Operation op = [this] { return table_->async_home(); };
  co_await modbus_call(Link::turntable, "home", op);
  const auto deadline = Clock::now() + milliseconds{config_.turntable.home_timeout_ms};
  for (;;) {
    co_await sleep_for(milliseconds{config_.turntable.poll_period_ms});
    const drivers::TableStatus st = co_await check_table();
    if (st.homed && !st.moving) break;
    if (Clock::now() > deadline) {
      throw Aborted(fmt::format("the table did not report homed within {} ms", config_.turntable.home_timeout_ms));
    }
  }
  event(db::EventLevel::info, "home", "homed");
}

asio::awaitable<void> StationRun::handle_table_fault(drivers::TableStatus status) {
  event(db::EventLevel::error, "fault", fmt::format("table {}: stopping and waiting for it to be cleared", describe_fault(status)));
  (void)co_await table_->async_stop();
  const auto deadline = Clock::now() + std::chrono::seconds(config_.turntable.fault_abort_after_s);
  auto last_clear = Clock::time_point{};
  for (;;) {
    check_stop();
    const drivers::TableStatus st = co_await read_status();
    if (!st.fault && !st.estop && !st.heartbeat_lost) {
      status = st;
      break;
    }
    if (st.estop) {
      progress("waiting: e-stop pressed");
    } else if (Clock::now() - last_clear > std::chrono::seconds(1)) {
      // The cause is gone (e-stop released, heartbeat running again): clear the latched fault.
      last_clear = Clock::now();
      progress("clearing fault");
      const std::error_code ec = co_await table_->async_clear_fault();
      event(db::EventLevel::info, "clear_fault",
            ec ? fmt::format("clear fault ({}): {}", describe_fault(st), ec.message())
               : fmt::format("clear fault sent ({})", describe_fault(st)));
    }
    if (Clock::now() > deadline) {
      throw Aborted(fmt::format("table {} not cleared within {} s", describe_fault(st), config_.turntable.fault_abort_after_s));
    }
    co_await sleep_for(milliseconds{std::max(config_.turntable.poll_period_ms, 50)});
  }
  event(db::EventLevel::info, "fault_cleared", "the table is ready again; repeating the interrupted position");
  if (!status.homed) co_await home_table();
}

asio::awaitable<void> StationRun::prepare_table() {
  table_commanded_ = true;
  for (int round = 0;; ++round) {
    std::optional<drivers::TableStatus> fault;
    try {
      const drivers::TableStatus st = co_await check_table();
      if (!st.homed) co_await home_table();
      const Operation op = [this] { return table_->async_set_max_rate(config_.turntable.max_rate_deg_per_s); };
      co_await modbus_call(Link::turntable, "set max rate", op);
      co_return;
    } catch (const TableFaulted& f) {
      fault = f.status;
    }
    if (round > 3) throw Aborted("the table keeps faulting while being prepared: " + describe_fault(*fault));
    co_await handle_table_fault(*fault);
  }
}

asio::awaitable<double> StationRun::move_and_settle(const AxisAngles& setpoint) {
  if (!table_->travel().contains(setpoint)) {
    throw DeviceFailure(make_error_code(Errc::out_of_travel),
                        fmt::format("setpoint (heading {:g}, pitch {:g}, roll {:g}) is outside the travel", setpoint.heading_deg,
                                    setpoint.pitch_deg, setpoint.roll_deg));
  }
  for (;;) {
    const std::uint64_t epoch = link_epoch_;
    progress("moving");
    const auto t0 = Clock::now();
    const Operation op = [&] { return table_->async_move_to(setpoint); };
    co_await modbus_call(Link::turntable, "move", op);
    std::optional<Clock::time_point> inside_since;
    bool restart = false;
    for (;;) {
      check_stop();
      if (link_epoch_ != epoch) {
        event(db::EventLevel::info, "recheck", "link re-established: commanding the position again and re-checking it");
        restart = true;
        break;
      }
      co_await check_table();
      const drivers::EncoderReading enc = co_await read_encoder();
      const auto now = Clock::now();
      if (angle_gap_deg(enc.angles, setpoint) <= config_.turntable.in_position_window_deg) {
        if (!inside_since) inside_since = now;
        progress("settling");
        if (now - *inside_since >= milliseconds{config_.turntable.settle_time_ms}) {
          co_return std::chrono::duration<double, std::milli>(now - t0).count();
        }
      } else {
        inside_since.reset();
      }
      if (now - t0 > milliseconds{config_.turntable.settle_timeout_ms}) {
        throw SettleTimeout{std::chrono::duration<double>(now - t0).count()};
      }
      co_await sleep_for(milliseconds{config_.turntable.poll_period_ms});
    }
    if (!restart) break;
  }
  co_return 0.0;
}

asio::awaitable<std::vector<db::Sample>> StationRun::collect_samples(int count) {
  std::vector<db::Sample> samples;
  co_await unit_->async_discard_pending();
  const auto started = Clock::now();
  const std::uint64_t epoch = serial_epoch_;
  progress("sampling");
  while (static_cast<int>(samples.size()) < count) {
    check_stop();
    auto r = co_await unit_->async_next_sample(milliseconds{config_.compass.sample_timeout_ms});
    if (!r) {
      if (!drivers::is_retryable(r.error) && r.error != Errc::open_failed) {
        throw DeviceFailure(r.error, fmt::format("unit on {}: {}", config_.compass.port, r.error.message()));
      }
      const std::string why = r.error == Errc::timeout
                                  ? fmt::format("no sample from the unit for {} ms", config_.compass.sample_timeout_ms)
                                  : fmt::format("serial link: {}", r.error.message());
      co_await reopen_compass(why);
    }
    if (serial_epoch_ != epoch) throw RestartPosition{"serial port reopened while sampling"};
    if (!r) continue;
    const drivers::CompassSample& s = r.value;
    if (s.host_time < started) continue;
    db::Sample d;
    d.sequence = static_cast<std::int64_t>(s.sequence);
    d.device_time_ms = static_cast<std::int64_t>(s.device_time_ms);
    d.host_monotonic_ns = steady_ns(s.host_time);
    d.mag_raw_uT = s.mag_raw_uT;
    d.accel_raw_mps2 = s.accel_raw_mps2;
    d.temperature_degC = s.temperature_c;
    d.unit_heading_deg = s.unit_heading_deg;
    samples.push_back(d);
  }
  co_return samples;
}

asio::awaitable<void> StationRun::do_position(db::Phase phase, int index, const AxisAngles& setpoint, int count) {
  int settle_failures = 0;
  int restarts = 0;
  for (;;) {
    std::optional<drivers::TableStatus> fault;
    try {
      const double settle_ms = co_await move_and_settle(setpoint);
      const std::uint64_t epoch = link_epoch_;
      const drivers::EncoderReading before = co_await read_encoder();
      std::vector<db::Sample> samples = co_await collect_samples(count);
      co_await check_table();
      const drivers::EncoderReading after = co_await read_encoder();
      if (link_epoch_ != epoch) throw RestartPosition{"Modbus link re-established while sampling"};
      const double moved = angle_gap_deg(before.angles, after.angles);
      if (moved > config_.turntable.in_position_window_deg ||
          angle_gap_deg(after.angles, setpoint) > config_.turntable.in_position_window_deg) {
        throw RestartPosition{fmt::format("the encoder moved by {:.4f} deg while sampling", moved)};
      }
      const AxisAngles truth = mean_angles(before.angles, after.angles);
      db::Position p;
      p.phase = phase;
      p.index = index;
      p.commanded_heading_deg = setpoint.heading_deg;
      p.commanded_pitch_deg = setpoint.pitch_deg;
      p.commanded_roll_deg = setpoint.roll_deg;
      p.truth_heading_deg = calib::wrap_deg_360(truth.heading_deg);
      p.truth_pitch_deg = truth.pitch_deg;
      p.truth_roll_deg = truth.roll_deg;
      p.settle_time_ms = settle_ms;
      p.samples = std::move(samples);

      std::optional<double> error_deg;
      if (phase == db::Phase::verification && calibration_) {
        const auto cs = to_calib_samples({p}, north_offset_deg_);
        const calib::Calibration cal = from_db(*calibration_);
        const auto stats = calib::heading_error_stats(cal.mag, cal.accel, cs, 0.0);
        if (!stats.per_position.empty()) error_deg = stats.per_position.front().mean_error_deg;
      }
      check_stop();
      try {
        (void)co_await record_durably(p);
      } catch (const db::DbError& e) {
        if (e.kind() != db::DbErrorKind::duplicate_position) throw;
        event(db::EventLevel::warning, "duplicate_position", e.what());
      }
      if (error_deg) last_error_deg_ = error_deg;
      ++phase_done_;
      if (phase == db::Phase::calibration) {
        resume_.calibration_indices.push_back(index);
      } else {
        resume_.verification_indices.push_back(index);
      }
      out_.position(db::to_string(phase), index, phase_count_, p.truth_heading_deg, p.truth_pitch_deg, p.truth_roll_deg,
                    p.samples.size(), error_deg);
      co_return;
    } catch (const TableFaulted& f) {
      fault = f.status;
    } catch (const SettleTimeout& t) {
      ++settle_failures;
      event(db::EventLevel::error, "settle_timeout",
            fmt::format("{} position {}: not settled within the window ({:g} deg) after {:.1f} s (attempt {})",
                        db::to_string(phase), index + 1, config_.turntable.in_position_window_deg, t.seconds,
                        settle_failures));
      if (settle_failures >= 3) {
        throw Aborted(fmt::format("{} position {} did not settle in {} attempts", db::to_string(phase), index + 1,
                                  settle_failures));
      }
    } catch (const RestartPosition& r) {
      if (++restarts > 20) throw Aborted(fmt::format("{} position {} restarted too often: {}", db::to_string(phase), index + 1, r.reason));
      event(db::EventLevel::warning, "recollect", fmt::format("{} position {}: {}; taking it again", db::to_string(phase), index + 1, r.reason));
    }
    if (fault) {
      co_await handle_table_fault(*fault);
    } else if (settle_failures > 0) {
      (void)co_await table_->async_stop();
    }
  }
}

asio::awaitable<void> StationRun::run_phase(db::Phase phase, const std::vector<AxisAngles>& positions,
                                            int samples_per_position) {
  const std::vector<std::int32_t>& done =
      phase == db::Phase::calibration ? resume_.calibration_indices : resume_.verification_indices;
  phase_name_ = db::to_string(phase);
  phase_count_ = static_cast<int>(positions.size());
  phase_done_ = static_cast<int>(done.size());
  if (phase_done_ > 0 && phase_done_ < phase_count_) {
    event(db::EventLevel::info, "resume",
          fmt::format("{}: {} of {} positions already recorded; continuing", phase_name_, phase_done_, phase_count_));
  }
  for (int k = 0; k < phase_count_; ++k) {
    const std::vector<std::int32_t>& committed =
        phase == db::Phase::calibration ? resume_.calibration_indices : resume_.verification_indices;
    if (std::find(committed.begin(), committed.end(), k) != committed.end()) continue;
    co_await do_position(phase, k, positions[static_cast<std::size_t>(k)], samples_per_position);
  }
}

asio::awaitable<void> StationRun::calibrate_and_write() {
  flush_records();
  phase_name_ = "calibrate";
  phase_count_ = 0;
  progress("fitting");
  for (const db::Calibration& c : store_.calibrations(run_id_)) {
    if (c.source == db::Source::run) calibration_ = c;
  }
  if (!calibration_) {
    const auto positions = store_.positions(run_id_, db::Phase::calibration);
    const auto samples = to_calib_samples(positions, north_offset_deg_);
    const calib::Method method = calib::parse_method(config_.method).value_or(calib::Method::automatic);
    calib::CalibrationOptions options;
    options.field_magnitude_uT = config_.field_magnitude_uT;
    const calib::CalibrationOutcome outcome = calib::calibrate(samples, method, options);
    if (outcome.status != calib::FitStatus::ok) {
      throw FitFailed(fmt::format("calibration ({}) failed: {}: {}", config_.method,
                                              calib::to_string(outcome.status), outcome.message));
    }
    const calib::Calibration& cal = outcome.calibration;
    db::Calibration d = to_db(cal, outcome.status, run_id_, options_.unit_serial, db::Source::run);
    d.id = store_.store_calibration(d);
    calibration_ = d;
    event(db::EventLevel::info, "calibration",
          fmt::format("method {}: {} samples used, {} rejected, field {:.2f} uT, dip {:.2f} deg", d.method,
                      cal.quality.samples_used, cal.quality.samples_rejected, cal.quality.field_magnitude_mean_uT,
                      cal.quality.dip_mean_deg));
  }

  // Write the coefficients into the unit and read them back.
  progress("writing the calibration into the unit");
  const drivers::UnitCalibration wanted = to_unit(*calibration_);
  for (int attempt = 1;; ++attempt) {
    check_stop();
    std::error_code ec = co_await unit_->async_write_calibration(wanted);
    if (!ec) {
      auto back = co_await unit_->async_read_calibration();
      ec = back.error;
      if (!ec) {
        auto close = [](const auto& a, const auto& b) {
          for (std::size_t k = 0; k < a.size(); ++k) {
            if (std::abs(a[k] - b[k]) > 1e-6 * std::max(1.0, std::abs(a[k]))) return false;
          }
          return true;
        };
        if (!close(wanted.mag_matrix, back.value.mag_matrix) || !close(wanted.mag_offset_uT, back.value.mag_offset_uT) ||
            !close(wanted.accel_matrix, back.value.accel_matrix) ||
            !close(wanted.accel_offset_mps2, back.value.accel_offset_mps2)) {
          ec = make_error_code(Errc::verify_failed);
        }
      }
    }
    if (!ec) break;
    if (attempt >= 3 || (!drivers::is_retryable(ec) && ec != Errc::verify_failed)) {
      throw DeviceFailure(ec, fmt::format("writing the calibration into the unit failed: {}", ec.message()));
    }
    if (drivers::is_retryable(ec)) {
      const std::string why = fmt::format("calibration write: {}", ec.message());
      co_await reopen_compass(why);
    } else {
      event(db::EventLevel::warning, "calibration_write", fmt::format("read-back differs; writing again ({})", ec.message()));
    }
  }
  event(db::EventLevel::info, "calibration_write", "coefficients written into the unit and verified by read-back");
}

void StationRun::certify_and_finish() {
  flush_records();
  phase_name_ = "certify";
  const auto positions = store_.positions(run_id_, db::Phase::verification);
  const auto samples = to_calib_samples(positions, north_offset_deg_);
  const calib::Calibration cal = from_db(*calibration_);
  const calib::Certificate cert = calib::certify(cal, samples, 0.0, limit_deg_);
  const UnitHeadingStats unit = unit_heading_stats(positions, north_offset_deg_);
  bool pass = cert.pass;
  std::string reason = cert.reason;
  if (pass && unit.positions > 0 && unit.peak_abs_deg > limit_deg_) {
    pass = false;
    reason = fmt::format("the unit's own heading is off by {:.3f} deg (limit {:.3f})", unit.peak_abs_deg, limit_deg_);
  }
  if (pass && unit.positions == 0) {
    pass = false;
    reason = "the unit reported no heading after the calibration was written";
  }

  std::optional<db::Certificate> existing;
  for (const db::Certificate& c : store_.certificates(run_id_)) {
    if (c.source == db::Source::run) existing = c;
  }
  db::Certificate d;
  if (existing) {
    d = *existing;
  } else {
    d.run_id = run_id_;
    d.calibration_id = calibration_->id;
    d.verdict = pass ? db::Verdict::pass : db::Verdict::fail;
    d.limit_deg = limit_deg_;
    d.peak_error_deg = cert.errors.peak_abs_deg;
    d.rms_error_deg = cert.errors.rms_deg;
    d.mean_error_deg = cert.errors.mean_deg;
    d.samples_sha256 = store_.samples_sha256(run_id_);
    nlohmann::json detail{{"reason", reason},
                          {"positions", cert.errors.per_position.size()},
                          {"samples", cert.errors.count},
                          {"excluded_samples", cert.errors.excluded},
                          {"sample_peak_abs_deg", cert.errors.sample_peak_abs_deg},
                          {"sample_rms_deg", cert.errors.sample_rms_deg},
                          {"north_offset_deg", north_offset_deg_},
                          {"unit_heading",
                           {{"positions", unit.positions},
                            {"samples", unit.samples},
                            {"missing", unit.missing},
                            {"peak_abs_deg", unit.peak_abs_deg},
                            {"rms_deg", unit.rms_deg}}}};
    d.detail_json = detail.dump();
    d.source = db::Source::run;
    d.id = store_.store_certificate(d);
  }
  const bool passed = d.verdict == db::Verdict::pass;
  event(passed ? db::EventLevel::info : db::EventLevel::warning, "certificate",
        fmt::format("{}: peak {:.3f} deg, rms {:.3f} deg, limit {:.3f} deg", passed ? "PASS" : "FAIL", d.peak_error_deg,
                    d.rms_error_deg, d.limit_deg));
  store_.set_run_state(run_id_, db::RunState::completed, passed ? "pass" : "fail");

  result.verdict = d.verdict;
  result.peak_error_deg = d.peak_error_deg;
  result.rms_error_deg = d.rms_error_deg;
  result.exit_code = passed ? kExitPass : kExitFail;

  // The summary.
  const double elapsed = std::chrono::duration<double>(Clock::now() - started_).count();
  const db::Calibration& c = *calibration_;
  const auto& m = c.mag_matrix;
  const auto& a = c.accel_matrix;
  std::string text;
  text += fmt::format("\n  unit {}  {}   (model {}, firmware {}; station {}, run {})\n", options_.unit_serial,
                      passed ? "PASS" : "FAIL", identity_.model, identity_.firmware, config_.station_id, run_id_);
  text += fmt::format("  heading error   peak {:.3f} deg   rms {:.3f} deg   mean {:+.3f} deg   limit {:.3f} deg\n",
                      d.peak_error_deg, d.rms_error_deg, d.mean_error_deg, d.limit_deg);
  text += fmt::format("                  {} verification positions, {} samples; unit's own heading peak {:.3f} deg\n",
                      positions.size(), cert.errors.count, unit.peak_abs_deg);
  if (!passed) text += fmt::format("  reason          {}\n", reason);
  text += fmt::format("  calibration     method {}, {} calibration positions\n", c.method, config_.schedule.positions.size());
  text += fmt::format("  mag  Q          [{:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}]\n", m[0],
                      m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
  text += fmt::format("  mag  b (uT)     [{:.4f} {:.4f} {:.4f}]\n", c.mag_offset_uT[0], c.mag_offset_uT[1], c.mag_offset_uT[2]);
  text += fmt::format("  accel U         [{:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}]\n", a[0],
                      a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8]);
  text += fmt::format("  accel b (m/s2)  [{:.4f} {:.4f} {:.4f}]\n", c.accel_offset_mps2[0], c.accel_offset_mps2[1],
                      c.accel_offset_mps2[2]);
  text += fmt::format("  events          {} warnings, {} errors\n", warnings_, errors_);
  text += fmt::format("  data            {} (run {}, samples sha256 {}...)\n", db_display_path(), run_id_,
                      d.samples_sha256.substr(0, 16));
  text += fmt::format("  time            {:.1f} s\n", elapsed);

  nlohmann::json j{{"type", "summary"},
                   {"unit", options_.unit_serial},
                   {"station", config_.station_id},
                   {"run_id", run_id_},
                   {"verdict", db::to_string(d.verdict)},
                   {"peak_error_deg", d.peak_error_deg},
                   {"rms_error_deg", d.rms_error_deg},
                   {"mean_error_deg", d.mean_error_deg},
                   {"limit_deg", d.limit_deg},
                   {"unit_heading_peak_error_deg", unit.peak_abs_deg},
                   {"samples_sha256", d.samples_sha256},
                   {"db", db_display_path()},
                   {"warnings", warnings_},
                   {"errors", errors_},
                   {"elapsed_s", elapsed}};
  j.update(coefficients_json(c));
  if (!passed) j["reason"] = reason;
  out_.summary(text, json_line(j));
  if (!config_.report_dir.empty()) {
    const auto stem = fmt::format("{}-run{}", options_.unit_serial, run_id_);
    std::filesystem::create_directories(config_.report_dir);
    write_file_atomically(config_.report_dir / (stem + ".json"), j.dump(2) + "\n");
    writer_.flush();  // the certificate's event belongs in the report
    write_file_atomically(config_.report_dir / (stem + ".html"),
                          unit_report_html(store_, options_.unit_serial, run_id_, db_display_path()));
  }
}

void StationRun::setup_run() {
  store_.upsert_station({config_.station_id, config_.station_description});
  store_.upsert_unit({identity_.serial, identity_.model, identity_.firmware, 0, 0});
  store_.mark_running_interrupted(options_.unit_serial);
  std::optional<db::Run> unfinished = store_.find_unfinished_run(options_.unit_serial);
  if (options_.resume && unfinished) {
    run_id_ = unfinished->id;
    north_offset_deg_ = unfinished->north_offset_deg;
    limit_deg_ = unfinished->max_heading_error_deg;
    resume_ = store_.resume_point(run_id_);
    // The schedule must be the one the run was started with.
    for (const db::Position& p : store_.positions(run_id_)) {
      const auto& list = p.phase == db::Phase::calibration ? config_.schedule.positions : config_.verify.positions;
      if (p.index < 0 || static_cast<std::size_t>(p.index) >= list.size() ||
          angle_gap_deg(list[static_cast<std::size_t>(p.index)],
                        {p.commanded_heading_deg, p.commanded_pitch_deg, p.commanded_roll_deg}) > 1e-6) {
        throw std::invalid_argument(fmt::format(
            "cannot resume run {} of unit {}: its {} position {} was (heading {:g}, pitch {:g}) but the configured "
            "schedule differs; resume with the configuration the run was started with, or start a new run without --resume",
            run_id_, options_.unit_serial, db::to_string(p.phase), p.index + 1, p.commanded_heading_deg,
            p.commanded_pitch_deg));
      }
    }
    if (unfinished->state != db::RunState::running) store_.set_run_state(run_id_, db::RunState::running);
    result.run_id = run_id_;
    event(db::EventLevel::info, "resume",
          fmt::format("resuming run {} ({} calibration and {} verification positions recorded)", run_id_,
                      resume_.calibration_indices.size(), resume_.verification_indices.size()));
    return;
  }
  if (unfinished) {
    store_.set_run_state(unfinished->id, db::RunState::aborted, "superseded: a new run was started without --resume");
    event(db::EventLevel::warning, "superseded",
          fmt::format("unfinished run {} of unit {} marked aborted (use --resume to continue a run)", unfinished->id,
                      options_.unit_serial),
          true);
  } else if (options_.resume) {
    event(db::EventLevel::info, "resume", fmt::format("no unfinished run of unit {}: starting a new run", options_.unit_serial),
          true);
  }
  db::NewRun nr;
  nr.unit_serial = options_.unit_serial;
  nr.station_id = config_.station_id;
  nr.software_version = kVersion;
  nr.git_revision = git_revision();
  nr.config_text = options_.config_text.empty() ? to_toml(config_) : options_.config_text;
  nr.operator_name = config_.operator_name;
  nr.method = config_.method;
  nr.north_offset_deg = config_.north_offset_deg;
  nr.max_heading_error_deg = config_.max_heading_error_deg;
  run_id_ = store_.begin_run(nr);
  north_offset_deg_ = config_.north_offset_deg;
  limit_deg_ = config_.max_heading_error_deg;
  resume_ = db::ResumePoint{};
  result.run_id = run_id_;
  event(db::EventLevel::info, "run",
        fmt::format("run {} started: unit {} (model {}, firmware {}), {} calibration + {} verification positions", run_id_,
                    identity_.serial, identity_.model, identity_.firmware, config_.schedule.positions.size(),
                    config_.verify.positions.size()));
}

asio::awaitable<void> StationRun::main() {
  std::string failure;
  int code = kExitError;
  std::optional<int> interrupted_by;
  bool resumable = true;
  try {
    progress("connecting");
    co_await connect_devices();
    asio::co_spawn(io_, heartbeat_loop(), asio::detached);
    heartbeat_started_ = true;
    setup_run();
    co_await prepare_table();
    {
      const std::error_code ec = co_await unit_->async_set_rate(config_.compass.stream_rate_hz);
      const std::string why = fmt::format("setting the stream rate: {}", ec.message());
      if (ec) co_await reopen_compass(why);
    }
    co_await run_phase(db::Phase::calibration, config_.schedule.positions, config_.schedule.samples_per_position);
    co_await calibrate_and_write();
    co_await run_phase(db::Phase::verification, config_.verify.positions, config_.verify.samples_per_position);
    certify_and_finish();
    code = result.exit_code;
  } catch (const Interrupted& i) {
    interrupted_by = i.signal_number;
    code = 128 + i.signal_number;
    failure = fmt::format("interrupted by {}", i.signal_number == SIGTERM ? "SIGTERM" : "SIGINT");
  } catch (const Aborted& e) {
    code = kExitAborted;
    failure = e.what();
  } catch (const DeviceFailure& e) {
    code = kExitError;
    failure = e.what();
  } catch (const FitFailed& e) {
    code = kExitFail;
    resumable = false;
    failure = e.what();
  } catch (const TableFaulted& f) {
    code = kExitAborted;
    failure = "table " + describe_fault(f.status);
  } catch (const SettleTimeout&) {
    code = kExitAborted;
    failure = "the table did not settle";
  } catch (const RestartPosition& r) {
    code = kExitAborted;
    failure = r.reason;
  } catch (const std::exception& e) {
    code = kExitError;
    failure = e.what();
  }

  if (!failure.empty()) {
    // Leave the table stopped and the run resumable (or failed when the unit cannot be fitted).
    if (table_ && table_commanded_) (void)co_await table_->async_stop();
    try {
      writer_.flush();  // the events that led here go first
      if (run_id_ != 0) {
        const auto run = store_.run(run_id_);
        if (run && run->state == db::RunState::running) {
          if (!resumable) {
            store_.set_run_state(run_id_, db::RunState::failed, failure);
          } else {
            store_.set_run_state(run_id_, db::RunState::interrupted, failure);
          }
        }
      }
      event(interrupted_by ? db::EventLevel::warning : db::EventLevel::error, interrupted_by ? "interrupted" : "run_error",
            failure);
      flush_records();
    } catch (const std::exception& e) {
      failure += fmt::format(" (and recording it failed: {})", e.what());
    }
    result.message = failure;
    if (run_id_ != 0 && resumable) {
      result.message += fmt::format("; run {} can be continued with --resume", run_id_);
    }
    if (!resumable) {
      nlohmann::json j{{"type", "summary"}, {"unit", options_.unit_serial}, {"run_id", run_id_},
                       {"verdict", "fail"}, {"reason", failure},        {"db", db_display_path()}};
      out_.summary(fmt::format("\n  unit {}  FAIL   (run {})\n  reason          {}\n  data            {}\n",
                               options_.unit_serial, run_id_, failure, db_display_path()),
                   json_line(j));
      result.verdict = db::Verdict::fail;
    }
  }
  writer_.flush();
  {
    std::lock_guard lock(record_failure_mutex_);
    if (!record_failure_.empty() && failure.empty()) {  // the run passed, but its log is incomplete
      code = kExitError;
      result.message = record_failure_;
    }
  }
  result.exit_code = code;
  heartbeat_stop_ = true;
  while (heartbeat_started_ && !heartbeat_done_) co_await sleep_for(milliseconds{5});
  // Close the devices while the io_context still runs their completions.
  unit_.reset();
  encoder_.reset();
  heartbeat_table_.reset();
  table_.reset();
}

}  // namespace

RunResult run_station(const StationConfig& config, const RunOptions& options) {
  if (options.unit_serial.empty()) throw std::invalid_argument("--unit: the serial number of the unit must not be empty");
  // Before the store or any device is touched: nobody else is driving this table, reading this
  // port or recording this unit in this store.
  const std::vector<ResourceLock> claims = claim_station(config, options.unit_serial);
  RunOutput output(options.output, options.out != nullptr ? *options.out : std::cout);
  db::RunStore store = db::RunStore::open(config.db_path);

  asio::io_context io;
  StationRun run(config, options, io, store, output);
  run.result.db_path = store.path();

  asio::signal_set signals(io);
  std::function<void(const boost::system::error_code&, int)> on_signal;
  if (options.handle_signals) {
    signals.add(SIGINT);
    signals.add(SIGTERM);
    on_signal = [&](const boost::system::error_code& ec, int signal_number) {
      if (ec) return;
      if (run.stop_requested()) std::_Exit(128 + signal_number);  // a second signal: leave now
      run.request_stop(signal_number);
      signals.async_wait(on_signal);
    };
    signals.async_wait(on_signal);
  }

  std::exception_ptr failure;
  bool done = false;
  asio::co_spawn(io, run.main(), [&](std::exception_ptr e) {
    failure = e;
    done = true;
    boost::system::error_code ignored;
    signals.cancel(ignored);
  });
  io.run();
  output.clear_line();
  if (failure) std::rethrow_exception(failure);
  if (!done) throw std::logic_error("the run ended without completing");
  return run.result;
}

}  // namespace compass::rig
