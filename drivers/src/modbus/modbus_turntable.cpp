// The turntable and the encoder over Modbus: setpoints, the one-slot command mailbox,
// heartbeat, status, encoder counts -> degrees (docs/modbus.md).
#include <algorithm>
#include <array>
#include <vector>
#include <chrono>
#include <cmath>
#include <stdexcept>
#include <string>
#include <utility>

#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "compass/drivers/modbus.hpp"
#include "modbus_link.hpp"

namespace compass::drivers {

namespace {

using Clock = std::chrono::steady_clock;

void check_endpoint(const ModbusEndpoint& e, const char* what) {
  const std::string prefix = std::string(what) + " endpoint: ";
  if (e.unit_id < 0 || e.unit_id > 247) throw std::invalid_argument(prefix + "unit id must be in 0..247");
  if (e.response_timeout_ms <= 0) throw std::invalid_argument(prefix + "response timeout must be > 0 ms");
  if (e.connect_timeout_ms <= 0) throw std::invalid_argument(prefix + "connect timeout must be > 0 ms");
  if (e.transport == ModbusTransport::tcp) {
    if (e.host.empty()) throw std::invalid_argument(prefix + "host is empty");
    if (e.port == 0) throw std::invalid_argument(prefix + "port must be in 1..65535");
  } else {
    if (e.device.empty()) throw std::invalid_argument(prefix + "RTU device path is empty");
    if (e.parity != 'N' && e.parity != 'E' && e.parity != 'O')
      throw std::invalid_argument(prefix + "parity must be N, E or O");
    if (e.data_bits < 5 || e.data_bits > 8) throw std::invalid_argument(prefix + "data bits must be in 5..8");
    if (e.stop_bits != 1 && e.stop_bits != 2) throw std::invalid_argument(prefix + "stop bits must be 1 or 2");
    if (e.baud <= 0) throw std::invalid_argument(prefix + "baud must be > 0");
  }
}

class ModbusTurntable final : public Turntable {
 public:
  ModbusTurntable(asio::any_io_executor executor, TurntableConfig config)
      : config_(std::move(config)), link_(executor, config_.endpoint) {
    status_block_ = status_block(config_.registers);
    if (status_block_.count > 125) throw std::invalid_argument("turntable input registers span more than 125 registers");
  }

  asio::awaitable<std::error_code> async_move_to(AxisAngles setpoint) override {
    if (!config_.travel.contains(setpoint) || !std::isfinite(setpoint.heading_deg) ||
        !std::isfinite(setpoint.pitch_deg) || !std::isfinite(setpoint.roll_deg)) {
      co_return Errc::out_of_travel;
    }
    const auto& r = config_.registers;
    const std::int32_t heading = heading_to_raw(setpoint.heading_deg, r.angle_units_per_deg);
    const std::int32_t pitch = angle_to_raw(setpoint.pitch_deg, r.angle_units_per_deg);
    const std::int32_t roll = angle_to_raw(setpoint.roll_deg, r.angle_units_per_deg);
    // (vectors built before co_await: g++ 12 mishandles braced lists inside co_await)
    const std::array<std::uint16_t, 2> words[3] = {encode_i32(heading, r.word_order), encode_i32(pitch, r.word_order),
                                                   encode_i32(roll, r.word_order)};
    if (r.pitch_setpoint == r.heading_setpoint + 2 && r.roll_setpoint == r.heading_setpoint + 4) {
      std::vector<std::uint16_t> block;
      for (const auto& w : words) block.insert(block.end(), w.begin(), w.end());
      if (auto ec = co_await link_.async_write_registers(r.heading_setpoint, std::move(block))) co_return ec;
    } else {
      const std::uint16_t addresses[3] = {r.heading_setpoint, r.pitch_setpoint, r.roll_setpoint};
      for (int i = 0; i < 3; ++i) {
        std::vector<std::uint16_t> pair(words[i].begin(), words[i].end());
        if (auto ec = co_await link_.async_write_registers(addresses[i], std::move(pair))) co_return ec;
      }
    }
    co_return co_await send_command(TableCommand::move, true);
  }

  asio::awaitable<std::error_code> async_stop() override { co_return co_await send_command(TableCommand::stop, false); }
  asio::awaitable<std::error_code> async_home() override { co_return co_await send_command(TableCommand::home, true); }
  asio::awaitable<std::error_code> async_clear_fault() override {
    co_return co_await send_command(TableCommand::clear_fault, false);
  }

  asio::awaitable<std::error_code> async_set_max_rate(double rate_deg_per_s) override {
    const auto& r = config_.registers;
    if (!(rate_deg_per_s > 0.0) || rate_deg_per_s * r.rate_units_per_deg_per_s > 65535.0) {
      co_return Errc::illegal_value;
    }
    co_return co_await link_.async_write_register(r.max_rate, rate_to_raw(rate_deg_per_s, r.rate_units_per_deg_per_s));
  }

  asio::awaitable<Result<TableStatus>> async_read_status() override {
    Result<TableStatus> out;
    auto regs = co_await link_.async_read_input_registers(status_block_.first, status_block_.count);
    if (!regs) {
      out.error = regs.error;
      co_return out;
    }
    out.value = decode_table_status(regs.value, config_.registers);
    co_return out;
  }

  asio::awaitable<std::error_code> async_heartbeat() override {
    if (++heartbeat_ == 0) heartbeat_ = 1;  // 0 would disarm the watchdog
    co_return co_await link_.async_write_register(config_.registers.heartbeat, heartbeat_);
  }

  asio::awaitable<std::error_code> async_disarm_heartbeat() override {
    co_return co_await link_.async_write_register(config_.registers.heartbeat, 0);
  }

  asio::awaitable<std::error_code> async_reconnect() override { co_return co_await link_.async_reconnect(); }

  const Travel& travel() const noexcept override { return config_.travel; }

 private:
  asio::awaitable<Result<std::uint16_t>> read_counter() {
    Result<std::uint16_t> out;
    auto regs = co_await link_.async_read_input_registers(config_.registers.command_counter, 1);
    out.error = regs.error;
    if (regs) out.value = regs.value[0];
    co_return out;
  }

  asio::awaitable<void> pause() {
    asio::steady_timer timer(link_.executor(), std::chrono::milliseconds(config_.command_poll_ms));
    co_await timer.async_wait(asio::use_awaitable);
  }

  /// Waits until the mailbox is free: the counter moved past `before`, or the command
  /// register reads 0 (the earlier write never arrived).
  asio::awaitable<std::error_code> wait_mailbox_free(std::uint16_t before) {
    const auto deadline = Clock::now() + std::chrono::milliseconds(config_.command_timeout_ms);
    for (;;) {
      auto counter = co_await read_counter();
      if (!counter) co_return counter.error;
      if (counter.value != before) co_return std::error_code{};
      auto slot = co_await link_.async_read_holding_registers(config_.registers.command, 1);
      if (!slot) co_return slot.error;
      if (slot.value[0] == 0) co_return std::error_code{};
      if (Clock::now() >= deadline) co_return Errc::timeout;
      co_await pause();
    }
  }

  /// The mailbox protocol: write a command only into a free slot, then wait until the table
  /// took it (its counter moved). Motion commands then check the table did not refuse them.
  asio::awaitable<std::error_code> send_command(TableCommand command, bool check_fault) {
    if (pending_) {
      if (auto ec = co_await wait_mailbox_free(pending_counter_)) co_return ec;
      pending_ = false;
    }
    auto before = co_await read_counter();
    if (!before) co_return before.error;
    pending_ = true;  // from here on the slot may be occupied by this command
    pending_counter_ = before.value;
    if (auto ec = co_await link_.async_write_register(config_.registers.command, static_cast<std::uint16_t>(command)))
      co_return ec;
    const auto deadline = Clock::now() + std::chrono::milliseconds(config_.command_timeout_ms);
    for (;;) {
      auto counter = co_await read_counter();
      if (!counter) co_return counter.error;
      if (counter.value != before.value) break;
      if (Clock::now() >= deadline) co_return Errc::timeout;
      co_await pause();
    }
    pending_ = false;
    if (check_fault) {
      auto status = co_await async_read_status();
      if (!status) co_return status.error;
      if (status.value.fault || status.value.estop) co_return Errc::device_fault;
    }
    co_return std::error_code{};
  }

  TurntableConfig config_;
  detail::ModbusLink link_;
  RegisterBlock status_block_;
  std::uint16_t heartbeat_ = 0;
  bool pending_ = false;
  std::uint16_t pending_counter_ = 0;
};

class ModbusEncoder final : public Encoder {
 public:
  ModbusEncoder(asio::any_io_executor executor, EncoderConfig config)
      : config_(std::move(config)), link_(executor, config_.endpoint) {
    block_ = reading_block(config_.registers);
    if (block_.count > 125) throw std::invalid_argument("encoder registers span more than 125 registers");
  }

  asio::awaitable<Result<EncoderReading>> async_read() override {
    Result<EncoderReading> out;
    auto regs = co_await link_.async_read_input_registers(block_.first, block_.count);
    if (!regs) {
      out.error = regs.error;
      co_return out;
    }
    EncoderReading& e = out.value;
    e = decode_encoder_reading(regs.value, config_);
    e.host_time = Clock::now();
    if (!e.valid) out.error = Errc::invalid_reading;
    co_return out;
  }

  asio::awaitable<std::error_code> async_reconnect() override { co_return co_await link_.async_reconnect(); }

 private:
  EncoderConfig config_;
  detail::ModbusLink link_;
  RegisterBlock block_;
};

}  // namespace

std::unique_ptr<Turntable> make_modbus_turntable(asio::any_io_executor executor, TurntableConfig config) {
  check_endpoint(config.endpoint, "turntable");
  if (config.command_timeout_ms <= 0) throw std::invalid_argument("turntable: command timeout must be > 0 ms");
  if (config.command_poll_ms <= 0) throw std::invalid_argument("turntable: command poll interval must be > 0 ms");
  if (!(config.registers.angle_units_per_deg > 0.0) || config.registers.angle_units_per_deg * 360.0 > 2.0e9)
    throw std::invalid_argument("turntable: angle scale must be in (0, 5.9e6] units per degree");
  if (!(config.registers.rate_units_per_deg_per_s > 0.0))
    throw std::invalid_argument("turntable: rate scale must be > 0");
  const Travel& t = config.travel;
  if (!(t.pitch_min_deg <= t.pitch_max_deg) || !(t.roll_min_deg <= t.roll_max_deg) || t.pitch_min_deg < -180.0 ||
      t.pitch_max_deg > 180.0 || t.roll_min_deg < -180.0 || t.roll_max_deg > 180.0)
    throw std::invalid_argument("turntable: travel limits must satisfy -180 <= min <= max <= 180");
  return std::make_unique<ModbusTurntable>(std::move(executor), std::move(config));
}

std::unique_ptr<Encoder> make_modbus_encoder(asio::any_io_executor executor, EncoderConfig config) {
  check_endpoint(config.endpoint, "encoder");
  if (config.counts_per_rev < 2) throw std::invalid_argument("encoder: counts_per_rev must be >= 2");
  return std::make_unique<ModbusEncoder>(std::move(executor), std::move(config));
}

}  // namespace compass::drivers
