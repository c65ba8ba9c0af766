// The compass unit under test, as the station controller sees it.
//
// One implementation speaks the sentence protocol (docs/serial-protocol.md) over any byte
// link: a serial port (libserialport), a pty (termios) or a serial device server (raw TCP).
// Raw readings are body frame FRD: magnetometer in microtesla, accelerometer as specific force
// in m/s^2. Sentences with a bad checksum, a wrong field count or non-numeric fields never
// reach the caller; they are counted in DropCounters.
//
// Thread safety: an instance is used by one coroutine at a time on its executor.
#pragma once

#include <array>
#include <chrono>
#include <cstdint>
#include <optional>
#include <string>

#include "compass/drivers/async.hpp"

namespace compass::drivers {

struct UnitIdentity {
  std::string serial;
  std::string model;
  std::string firmware;
};

struct CompassSample {
  std::uint64_t sequence = 0;      ///< <seq> as sent by the unit
  std::uint64_t device_time_ms = 0;  ///< <t_ms> as sent by the unit
  std::array<double, 3> mag_raw_uT{};
  std::array<double, 3> accel_raw_mps2{};
  double temperature_c = 0.0;
  std::optional<double> unit_heading_deg;  ///< empty while the unit holds no calibration
  std::chrono::steady_clock::time_point host_time;  ///< when the sentence arrived
};

/// The 24 numbers of $CMD,CAL: m_cal = mag_matrix * (m_raw - mag_offset), same for accel.
/// Matrices row-major.
struct UnitCalibration {
  std::array<double, 9> mag_matrix{};
  std::array<double, 3> mag_offset_uT{};
  std::array<double, 9> accel_matrix{};
  std::array<double, 3> accel_offset_mps2{};
};

/// Sentences dropped since the link was opened, by reason.
struct DropCounters {
  std::uint64_t bad_checksum = 0;
  std::uint64_t bad_field_count = 0;
  std::uint64_t non_numeric = 0;
  std::uint64_t malformed = 0;   ///< no '$', no '*', overlong line, binary garbage
  std::uint64_t unexpected = 0;  ///< well-formed but unknown or unsolicited sentence

  std::uint64_t total() const noexcept {
    return bad_checksum + bad_field_count + non_numeric + malformed + unexpected;
  }
};

class CompassUnit {
 public:
  virtual ~CompassUnit() = default;

  virtual asio::awaitable<Result<UnitIdentity>> async_identify() = 0;
  /// Sets the stream rate; 0 stops streaming.
  virtual asio::awaitable<std::error_code> async_set_rate(int rate_hz) = 0;
  /// The next valid sample, or Errc::timeout when none arrives in time.
  virtual asio::awaitable<Result<CompassSample>> async_next_sample(std::chrono::milliseconds timeout) = 0;
  /// Forgets samples that arrived before now (e.g. while the table was still moving).
  virtual asio::awaitable<void> async_discard_pending() = 0;
  /// Writes a calibration, checks the CRC the unit acknowledges and verifies it by read-back.
  virtual asio::awaitable<std::error_code> async_write_calibration(const UnitCalibration& calibration) = 0;
  virtual asio::awaitable<Result<UnitCalibration>> async_read_calibration() = 0;
  /// Closes and opens the link again (after silence or a disconnect).
  virtual asio::awaitable<std::error_code> async_reopen() = 0;

  virtual DropCounters drop_counters() const noexcept = 0;
};

}  // namespace compass::drivers
