// The simulated compass unit: a real pty that speaks the sentence protocol
// (docs/serial-protocol.md), so the real driver cannot tell it from hardware.
//
// In: the true table angles (a function the owner supplies, e.g. the simulated turntable's
// axis positions) and $CMD sentences written by the host. Out: $CMPS samples synthesised by
// calib's forward sensor model (calib/sensor_model.hpp) from the true attitude, i.e. the table
// angles with heading + north_offset_deg (magnetic heading), and replies to the commands.
// Time: sim time runs time_scale times faster than wall time; samples are sent every
// 1 / rate_hz sim seconds and <t_ms> is sim time in milliseconds, the time of sending. With
// latency_ms a sample shows the attitude of latency_ms of (the table's) sim time earlier, its
// time of validity, as a unit that filters or buffers its readings does.
// Faults (garbage bytes, bad checksums, truncated sentences, silence, disconnect, wrong
// identity) are set by configuration and can be changed at run time.
//
// Thread safety: start()/stop() from one owning thread; every other member function may be
// called from any thread at any time. The true-angles function is called on the simulator's
// own thread and must be safe to call from there.
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>

#include "compass/calib/sensor_model.hpp"
#include "compass/drivers/turntable.hpp"

namespace compass::drivers::sim {

/// Faults the simulated unit injects. Rates are probabilities per sentence in [0, 1].
struct SimCompassFaults {
  double garbage_rate = 0.0;        ///< random binary/ASCII bytes (never '$') before a sentence
  double bad_checksum_rate = 0.0;   ///< sentence sent with a wrong checksum
  double truncated_rate = 0.0;      ///< sentence cut short (and not terminated) before the next
  /// Sample sent with a valid checksum but one physically absurd value: 1e30 uT, -1e30 m/s^2
  /// or 1e300 degC, in turn (what the host's plausibility limits must drop).
  double absurd_rate = 0.0;
  /// Stop streaming once this many $CMPS samples have been sent (counting from start()).
  std::optional<std::uint64_t> silence_from_sample;
  /// How long a silence lasts in wall time; zero = until clear_silence().
  std::chrono::milliseconds silence_duration{0};
  /// Close the pty after this many sentences (all kinds) and open a new one; the new pty has a
  /// different /dev/pts/N, so a host reopens it through SimCompassConfig::link_path.
  std::optional<std::uint64_t> disconnect_after_sentences;
  /// How long the port stays away on a disconnect before the new pty appears (wall time);
  /// link_path is removed meanwhile and points at the new pty afterwards.
  std::chrono::milliseconds disconnect_downtime{100};
  /// Answer $CMD,ID with this serial instead of the configured one.
  std::optional<std::string> wrong_serial;
  /// Apply garbage / bad checksum / truncation to command replies as well as to samples.
  bool corrupt_replies = false;
  /// Acknowledge $CMD,CAL with a CRC that does not match what was received.
  bool wrong_calibration_crc = false;
  /// Store a written calibration with its first number altered (the read-back then differs).
  bool corrupt_stored_calibration = false;
};

/// Slowly varying unit temperature: temp_c = base + amplitude * sin(2 pi t / period), t sim
/// time. The magnetometer offset follows it through the error model's own drift
/// (SensorErrorModel::mag_offset_drift_uT_per_degC).
struct SimTemperature {
  double base_c = 25.0;
  double amplitude_c = 0.0;
  double period_s = 600.0;
};

struct SimCompassConfig {
  std::string serial = "SIM-0001";
  std::string model = "CMP-3A";
  std::string firmware = "1.4.2";
  calib::SensorErrorModel errors;    ///< the unit's true error model (what calibration recovers)
  calib::SiteField field;            ///< the site's earth field
  double north_offset_deg = 0.0;     ///< magnetic heading of the table's heading zero
  double rate_hz = 10.0;             ///< initial stream rate (sim Hz); $CMD,RATE changes it
  double time_scale = 1.0;           ///< sim seconds per wall second
  /// Sample latency: each sample reports the true attitude of this long (sim time) before it
  /// is sent; <t_ms> stays the time of sending. 0: the attitude at sending. Needs the
  /// look-back constructor.
  int latency_ms = 0;
  std::uint64_t seed = 1;            ///< noise and fault randomness
  /// Optional stable path: a symlink to the current pty, replaced atomically on reopen.
  std::string link_path;
  /// When the pty is full (the host is not reading), wait until it reads, as a line with
  /// hardware flow control would, instead of losing the bytes as a plain UART does
  /// (SimCompassCounters::output_overruns). For tests that account for every sentence.
  bool wait_for_reader = false;
  SimTemperature temperature;
  SimCompassFaults faults;
};

/// What the simulator has done since start(), for tests.
struct SimCompassCounters {
  std::uint64_t sentences_sent = 0;      ///< every sentence written (samples and replies)
  std::uint64_t samples_sent = 0;        ///< $CMPS sentences written (including corrupted ones)
  std::uint64_t good_samples_sent = 0;   ///< $CMPS sentences written intact, with plausible values
  std::uint64_t garbage_bursts = 0;
  std::uint64_t bad_checksums = 0;
  std::uint64_t truncated = 0;
  std::uint64_t absurd_samples = 0;      ///< samples sent with an absurd value (absurd_rate)
  std::uint64_t commands_received = 0;   ///< complete lines received from the host
  std::uint64_t errors_sent = 0;         ///< $CMERR replies
  std::uint64_t disconnects = 0;
  std::uint64_t output_overruns = 0;     ///< bytes dropped because nobody read the port
  std::uint64_t bytes_written = 0;       ///< bytes written into the pty
};

/// The calibration the unit holds (as parsed from the last accepted $CMD,CAL).
struct SimStoredCalibration {
  double numbers[24] = {};
  std::uint32_t crc32 = 0;  ///< CRC32 of the 24 numbers as sent (see the protocol doc)
};

/// The table's true axis positions (degrees) `age` of sim time ago (age >= 0), e.g.
/// SimWorld::true_angles_ago.
using TrueAnglesAgo = std::function<AxisAngles(std::chrono::duration<double> age)>;

class SimCompass {
 public:
  /// `true_table_angles` gives the table's true axis positions (degrees) whenever a sample is
  /// synthesised. Throws std::invalid_argument when config.latency_ms > 0 (no look-back).
  SimCompass(SimCompassConfig config, std::function<AxisAngles()> true_table_angles);
  /// The same with a look-back, which config.latency_ms needs: each sample is synthesised at
  /// true_table_angles_ago(latency).
  SimCompass(SimCompassConfig config, TrueAnglesAgo true_table_angles_ago);
  ~SimCompass();
  SimCompass(const SimCompass&) = delete;
  SimCompass& operator=(const SimCompass&) = delete;

  /// Opens the pty (and the symlink) and starts streaming. Throws std::runtime_error when the
  /// pty cannot be created.
  void start();
  /// Stops streaming, closes the pty and removes the symlink. Idempotent.
  void stop();

  /// The current pty slave path (/dev/pts/N); it changes after a disconnect.
  std::string pty_path() const;
  /// The path a host should open: link_path when configured, else pty_path().
  std::string port_path() const;
  const SimCompassConfig& config() const noexcept;

  // ---- fault knobs (thread-safe, take effect from the next sentence) ----
  void set_faults(const SimCompassFaults& faults);
  SimCompassFaults faults() const;
  void set_garbage_rate(double rate);
  void set_bad_checksum_rate(double rate);
  void set_truncated_rate(double rate);
  /// Silence now, for `duration` of wall time (zero = until clear_silence()). Once it has
  /// returned nothing more is sent until the silence ends.
  void silence_for(std::chrono::milliseconds duration);
  void clear_silence();
  /// Close the pty now and open a new one after the configured downtime.
  void disconnect_now();
  void set_wrong_serial(std::optional<std::string> serial);

  // ---- observation ----
  SimCompassCounters counters() const;
  /// The calibration the unit holds, if any.
  std::optional<SimStoredCalibration> stored_calibration() const;
  /// Current stream rate (sim Hz).
  double rate_hz() const;
  /// True while the unit is streaming into an open pty (not silent, not disconnected).
  bool streaming() const;
  /// Blocks until `samples_sent` reaches `count` or `timeout` (wall) passes; true on success.
  bool wait_for_samples(std::uint64_t count, std::chrono::milliseconds timeout) const;
  /// Blocks until the pty has been reopened `count` times in total, or `timeout`.
  bool wait_for_disconnects(std::uint64_t count, std::chrono::milliseconds timeout) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace compass::drivers::sim
