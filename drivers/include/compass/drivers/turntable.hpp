// The turntable and its encoder, as the station controller sees them.
//
// The controller commands setpoints and reads status through Turntable; it reads the truth
// (absolute encoder angles) through Encoder. Backends: Modbus (TCP or RTU) for real tables and
// for the simulated one, which is a Modbus server. Angles are degrees; heading in [0, 360),
// pitch and roll in (-180, 180].
//
// Thread safety: an instance is used by one coroutine at a time on its executor; it is not
// safe to call from several threads at once.
#pragma once

#include <chrono>
#include <cstdint>

#include "compass/drivers/async.hpp"

namespace compass::drivers {

struct AxisAngles {
  double heading_deg = 0.0;
  double pitch_deg = 0.0;
  double roll_deg = 0.0;
};

/// The configured travel. A setpoint outside it is refused by the driver before anything is
/// sent (Errc::out_of_travel). Heading is continuous and wraps into [0, 360).
struct Travel {
  double pitch_min_deg = -90.0;
  double pitch_max_deg = 90.0;
  double roll_min_deg = 0.0;  ///< a two-axis table: roll fixed at 0
  double roll_max_deg = 0.0;

  bool contains(const AxisAngles& setpoint) const noexcept {
    return setpoint.pitch_deg >= pitch_min_deg && setpoint.pitch_deg <= pitch_max_deg &&
           setpoint.roll_deg >= roll_min_deg && setpoint.roll_deg <= roll_max_deg &&
           setpoint.heading_deg == setpoint.heading_deg;  // rejects NaN
  }
  /// Roll travel 0..0: a two-axis table, whose roll is known to be 0 at every position.
  bool no_roll_axis() const noexcept { return roll_min_deg == 0.0 && roll_max_deg == 0.0; }
};

/// Fault codes as the table reports them (input register 1).
enum class TableFault : std::uint16_t {
  none = 0,
  setpoint_out_of_range = 1,
  following_error = 2,
  estop = 3,
  not_homed = 4,
  heartbeat_lost = 5,
};

struct TableStatus {
  bool homed = false;
  bool moving = false;
  bool in_position = false;
  bool fault = false;
  bool estop = false;
  bool heartbeat_lost = false;
  TableFault fault_code = TableFault::none;
  std::uint16_t command_counter = 0;  ///< +1 for every command the table has taken
  AxisAngles motor;                   ///< position as the motor side reports it (not the truth)
};

class Turntable {
 public:
  virtual ~Turntable() = default;

  /// Writes the setpoints and the move command; completes once the table has taken the
  /// command (its command counter moved), not when it arrives. Refuses setpoints outside
  /// travel() with Errc::out_of_travel without sending anything.
  virtual asio::awaitable<std::error_code> async_move_to(AxisAngles setpoint) = 0;
  virtual asio::awaitable<std::error_code> async_stop() = 0;
  virtual asio::awaitable<std::error_code> async_home() = 0;
  virtual asio::awaitable<std::error_code> async_clear_fault() = 0;
  virtual asio::awaitable<std::error_code> async_set_max_rate(double rate_deg_per_s) = 0;
  virtual asio::awaitable<Result<TableStatus>> async_read_status() = 0;
  /// Writes the next heartbeat value (never 0); call at least once a second.
  virtual asio::awaitable<std::error_code> async_heartbeat() = 0;
  /// Writes 0 to the heartbeat register: disarms the table's watchdog when the controller ends
  /// its session cleanly with the table stopped. The next async_heartbeat() arms it again.
  virtual asio::awaitable<std::error_code> async_disarm_heartbeat() = 0;
  /// Drops the connection (if any) and connects again.
  virtual asio::awaitable<std::error_code> async_reconnect() = 0;

  virtual const Travel& travel() const noexcept = 0;
};

struct EncoderReading {
  AxisAngles angles;  ///< axis positions from counts, with the configured zero offsets
  bool valid = false;
  bool overspeed = false;
  bool battery_low = false;
  std::chrono::steady_clock::time_point host_time;  ///< when the reply arrived
};

class Encoder {
 public:
  virtual ~Encoder() = default;

  /// Reads all axes. A reading flagged not valid completes with Errc::invalid_reading
  /// (and the reading in `value`, for logging).
  virtual asio::awaitable<Result<EncoderReading>> async_read() = 0;
  virtual asio::awaitable<std::error_code> async_reconnect() = 0;
};

}  // namespace compass::drivers
