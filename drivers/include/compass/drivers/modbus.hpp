// The turntable and encoder over Modbus (TCP or RTU), as configured by the station.
//
// A ModbusEndpoint says how to reach one device (transport, address, unit id, timeouts); the
// register maps say where each quantity lives (docs/modbus.md gives the defaults) and how it
// is encoded (word order, scale). The factories return the device interfaces of turntable.hpp;
// each instance owns one connection and one worker thread on which the blocking libmodbus
// calls run, and completes on the executor it was made with. Two instances may talk to the
// same server (e.g. unit 1 and unit 2 on one TCP port).
//
// Thread safety: configuration structs are plain values; see turntable.hpp for the devices.
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <span>
#include <string>

#include <boost/asio/any_io_executor.hpp>

#include "compass/drivers/register_codec.hpp"
#include "compass/drivers/turntable.hpp"

namespace compass::drivers {

enum class ModbusTransport { tcp, rtu };

struct ModbusEndpoint {
  ModbusTransport transport = ModbusTransport::tcp;
  // tcp
  std::string host = "127.0.0.1";
  std::uint16_t port = 1502;
  // rtu
  std::string device;  ///< e.g. /dev/ttyUSB0
  int baud = 19200;
  char parity = 'E';   ///< 'N', 'E' or 'O'
  int data_bits = 8;
  int stop_bits = 1;
  // both
  int unit_id = 1;
  int response_timeout_ms = 500;  ///< per request, reply not complete in time -> Errc::timeout
  int connect_timeout_ms = 1000;  ///< TCP connect (uses the response timeout in libmodbus)

  /// "tcp://127.0.0.1:1502 unit 1" or "rtu:///dev/ttyUSB0 19200 8E1 unit 1", for messages.
  std::string describe() const;
};

/// Register addresses (0-based protocol addresses) of the turntable controller.
struct TurntableRegisterMap {
  // holding registers
  std::uint16_t heading_setpoint = 0;  ///< int32, 2 registers
  std::uint16_t pitch_setpoint = 2;    ///< int32, 2 registers
  std::uint16_t roll_setpoint = 4;     ///< int32, 2 registers
  std::uint16_t max_rate = 6;          ///< uint16
  std::uint16_t command = 7;           ///< uint16 mailbox
  std::uint16_t heartbeat = 8;         ///< uint16
  // input registers
  std::uint16_t status = 0;
  std::uint16_t fault_code = 1;
  std::uint16_t command_counter = 2;
  std::uint16_t heading = 3;  ///< int32, 2 registers (motor side)
  std::uint16_t pitch = 5;
  std::uint16_t roll = 7;

  WordOrder word_order = WordOrder::high_word_first;
  double angle_units_per_deg = kMillidegPerDeg;
  double rate_units_per_deg_per_s = 10.0;  ///< 0.1 deg/s
};

/// Mailbox commands (holding register `command`).
enum class TableCommand : std::uint16_t { none = 0, move = 1, stop = 2, home = 3, clear_fault = 4 };

/// Status bits (input register `status`).
namespace table_status_bit {
inline constexpr std::uint16_t homed = 1u << 0;
inline constexpr std::uint16_t moving = 1u << 1;
inline constexpr std::uint16_t in_position = 1u << 2;
inline constexpr std::uint16_t fault = 1u << 3;
inline constexpr std::uint16_t estop = 1u << 4;
inline constexpr std::uint16_t heartbeat_lost = 1u << 5;
}  // namespace table_status_bit

/// Register addresses of the encoder (input registers).
struct EncoderRegisterMap {
  std::uint16_t heading = 0;  ///< uint32 counts, 2 registers
  std::uint16_t pitch = 2;
  std::uint16_t roll = 4;
  std::uint16_t status = 6;
  WordOrder word_order = WordOrder::high_word_first;
};

namespace encoder_status_bit {
inline constexpr std::uint16_t valid = 1u << 0;
inline constexpr std::uint16_t overspeed = 1u << 1;
inline constexpr std::uint16_t battery_low = 1u << 2;
}  // namespace encoder_status_bit

struct TurntableConfig {
  ModbusEndpoint endpoint;  ///< unit_id 1 by default
  TurntableRegisterMap registers;
  Travel travel;
  /// How long a command may wait in the mailbox before the table takes it.
  int command_timeout_ms = 2000;
  /// Interval at which the command counter is polled while waiting.
  int command_poll_ms = 10;
};

struct EncoderConfig {
  ModbusEndpoint endpoint = default_endpoint();
  EncoderRegisterMap registers;
  std::uint32_t counts_per_rev = kDefaultCountsPerRev;
  /// What the encoder reads (deg) at each axis zero: angle = counts * 360 / cpr - zero_offset_deg.
  AxisAngles zero_offset_deg;

  static ModbusEndpoint default_endpoint() {
    ModbusEndpoint e;
    e.unit_id = 2;
    return e;
  }
};

/// The smallest block of input registers [first, first + count) holding every field of a map,
/// read with one request (count <= 125 for a usable map).
struct RegisterBlock {
  std::uint16_t first = 0;
  int count = 0;
};
RegisterBlock status_block(const TurntableRegisterMap& map) noexcept;
RegisterBlock reading_block(const EncoderRegisterMap& map) noexcept;

/// The turntable's status from the registers of status_block(map), as read (regs.size() must
/// be its count). Every register value decodes: unknown status bits are ignored, an unknown
/// fault code is kept as it is, the motor heading is wrapped into [0, 360).
TableStatus decode_table_status(std::span<const std::uint16_t> regs, const TurntableRegisterMap& map) noexcept;
/// An encoder reading from the registers of reading_block(config.registers) (regs.size() must
/// be its count): heading in [0, 360), pitch and roll in (-180, 180]. Valid only when the valid
/// bit is set and every axis reads fewer counts than counts_per_rev (>= 2). host_time is left
/// for the caller.
EncoderReading decode_encoder_reading(std::span<const std::uint16_t> regs, const EncoderConfig& config) noexcept;

/// Throws std::invalid_argument with a one-line reason for an unusable configuration
/// (unit id out of 0..247, timeouts <= 0, counts_per_rev == 0, empty RTU device, ...).
std::unique_ptr<Turntable> make_modbus_turntable(asio::any_io_executor executor, TurntableConfig config);
std::unique_ptr<Encoder> make_modbus_encoder(asio::any_io_executor executor, EncoderConfig config);

}  // namespace compass::drivers
