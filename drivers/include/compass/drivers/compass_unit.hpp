// The compass unit under test, as the station controller sees it.
//
// One implementation speaks the sentence protocol (docs/serial-protocol.md) over any byte
// link: a serial port (libserialport), a pty (termios) or a serial device server (raw TCP).
// Raw readings are body frame FRD: magnetometer in microtesla, accelerometer as specific force
// in m/s^2. Sentences with a bad checksum, a wrong field count or non-numeric fields never
// reach the caller, nor do samples with a value no real unit reads (PlausibilityLimits); they
// are counted in DropCounters.
//
// Thread safety: an instance is used by one coroutine at a time on its executor.
#pragma once

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <memory>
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

/// Sentences dropped since the unit was created (cumulative over reopens), by reason.
struct DropCounters {
  std::uint64_t bad_checksum = 0;
  std::uint64_t bad_field_count = 0;
  std::uint64_t non_numeric = 0;
  std::uint64_t malformed = 0;   ///< no '$', no '*', overlong line, binary garbage
  std::uint64_t unexpected = 0;  ///< well-formed but unknown or unsolicited sentence
  std::uint64_t overflow = 0;    ///< valid samples dropped because the caller fell behind
  std::uint64_t implausible = 0;  ///< samples with a value outside the PlausibilityLimits

  std::uint64_t total() const noexcept {
    return bad_checksum + bad_field_count + non_numeric + malformed + unexpected + overflow + implausible;
  }
};

/// Values no real compass unit reads, whatever its calibration state: a $CMPS with a valid
/// checksum and any value outside these is a fault of the unit or the line, dropped and counted
/// (DropCounters::implausible), never a sample. The defaults are far beyond any real reading
/// (docs/serial-protocol.md#plausibility): the earth's field is at most about 67 uT and the
/// widest magnetometer ranges of compass units end near 5000 uT; their accelerometers' widest
/// range is +-16 g (157 m/s^2); their parts are rated -40..125 degC.
struct PlausibilityLimits {
  double max_abs_mag_uT = 10000.0;     ///< |mx|, |my|, |mz|
  double max_abs_accel_mps2 = 1000.0;  ///< |ax|, |ay|, |az| (about 100 g)
  double min_temperature_c = -100.0;
  double max_temperature_c = 200.0;
  /// The unit's own heading, any convention ([0, 360) or (-180, 180]); not configurable.
  static constexpr double kMaxAbsHeadingDeg = 360.0;

  /// True when every value of `sample` is inside the limits.
  bool accepts(const CompassSample& sample) const noexcept;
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

  /// The link in use, e.g. "termios /dev/pts/3" (empty while closed); for logs.
  virtual std::string link_description() const { return {}; }
};

/// How to reach a unit. `port`: a device path (serial port, pty, or a symlink to one),
/// "tcp://host:port" (serial device server, raw TCP) or "usb:<USB serial number>"; see
/// serial_link.hpp for how the transport is chosen.
struct CompassLinkConfig {
  std::string port;
  int baud = 115200;
  /// How long a command waits for its reply before it is sent again.
  std::chrono::milliseconds reply_timeout{500};
  /// Extra attempts after the first when a reply does not come (or its CRC is wrong).
  int command_retries = 2;
  /// How long async_reopen keeps trying while the port is absent (e.g. a USB re-enumeration).
  std::chrono::milliseconds reopen_timeout{3000};
  /// TCP connect / open deadline of one attempt.
  std::chrono::milliseconds open_timeout{2000};
  /// When set, async_identify fails with Errc::identity_mismatch for any other serial.
  std::string expected_serial;
  /// Samples kept for the caller; beyond it the oldest are dropped (DropCounters::overflow).
  std::size_t max_queued_samples = 10000;
  /// Samples outside these are dropped (DropCounters::implausible).
  PlausibilityLimits plausibility;
};

/// The sentence-protocol implementation over the link `config.port` selects. The port is
/// opened by the first operation (Errc::open_failed when it cannot be) and reopened by
/// async_reopen. `executor` must not run handlers concurrently (one thread or a strand).
std::unique_ptr<CompassUnit> make_compass_unit(asio::any_io_executor executor, CompassLinkConfig config);

}  // namespace compass::drivers
