// The station configuration: what the rig is connected to, how it moves, what it measures and
// against which limit it certifies (docs/configuration.md).
//
// Flow: a TOML file (or nothing: every key has a default, so `demo` needs no file) is parsed
// strictly into StationConfig: unknown keys, wrong types and out-of-range values throw
// config::ConfigError with one line naming the file, the section and the key. The schedules
// are resolved into position lists (a preset of calib's schedule_preset or a CSV file) and every
// position is checked against the configured turntable travel before any device is touched.
// to_toml() writes the effective configuration, which is recorded with every run.
//
// Units: angles in degrees, times in milliseconds unless a name says otherwise.
#pragma once

#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "compass/drivers/compass_unit.hpp"
#include "compass/drivers/turntable.hpp"

namespace compass::rig {

/// How to reach one Modbus device (TCP or RTU).
struct ModbusLinkConfig {
  std::string transport = "tcp";  ///< "tcp" or "rtu"
  std::string host = "127.0.0.1";
  int port = 1502;
  std::string device = "/dev/ttyUSB1";  ///< rtu only
  int baud = 19200;
  char parity = 'E';  ///< 'N', 'E' or 'O' (rtu only)
  int data_bits = 8;
  int stop_bits = 1;
  int unit_id = 1;
  bool low_word_first = false;  ///< word order of 32-bit values (default: high word first)
  int response_timeout_ms = 500;
  int retries = 5;               ///< per request, after timeouts and busy replies
  int backoff_initial_ms = 20;   ///< doubled after every retry ...
  int backoff_max_ms = 1000;     ///< ... up to this
};

/// One axis's motion limits, as the visiting order plans with them (station/visit_order.hpp).
struct AxisMotion {
  double rate_deg_per_s = 20.0;    ///< the axis's own limit; max_rate_deg_per_s caps it
  double accel_deg_per_s2 = 40.0;
};

struct TurntableConfig {
  ModbusLinkConfig link;
  drivers::Travel travel;                 ///< setpoints outside it are never sent
  double max_rate_deg_per_s = 20.0;
  AxisMotion heading_motion;              ///< [turntable] heading_rate_deg_per_s, heading_accel_deg_per_s2
  AxisMotion pitch_motion;
  AxisMotion roll_motion;
  /// A cable-wrapped heading axis: its travel as unwrapped angles (both or neither).
  std::optional<double> heading_min_deg;
  std::optional<double> heading_max_deg;
  double in_position_window_deg = 0.05;   ///< encoder vs setpoint, every axis
  int settle_time_ms = 300;               ///< inside the window for this long = settled
  int settle_timeout_ms = 60000;          ///< from the move command; exceeded = fault
  int home_timeout_ms = 120000;
  int poll_period_ms = 50;                ///< status / encoder polling while waiting
  int heartbeat_period_ms = 250;          ///< <= 500 (the table trips after 2 s)
  int fault_abort_after_s = 300;          ///< e-stop / fault not cleared within this: abort
  int reconnect_timeout_s = 60;           ///< a lost link not back within this: abort
};

struct EncoderConfig {
  ModbusLinkConfig link;  ///< unit_id 2 by default
  std::uint32_t counts_per_rev = 1u << 22;
  double heading_zero_deg = 0.0;  ///< encoder reading at the axis zero
  double pitch_zero_deg = 0.0;
  double roll_zero_deg = 0.0;
};

struct CompassConfig {
  std::string port = "/dev/ttyUSB0";  ///< device path, pty, symlink or tcp://host:port
  int baud = 115200;
  int reply_timeout_ms = 1000;   ///< for command replies
  int stream_rate_hz = 10;       ///< $CMD,RATE during the run
  int sample_timeout_ms = 2000;  ///< no sample for this long = silence: reopen the port
  int reopen_timeout_s = 60;     ///< the port not back within this: abort
  /// Samples with a value outside these are dropped and counted, never recorded
  /// (docs/serial-protocol.md#plausibility); for drivers::CompassLinkConfig::plausibility.
  drivers::PlausibilityLimits plausibility;
  /// A prior for the unit's sample latency (ms: its time of validity before its arrival at the
  /// host, transport included); the sweep estimates it from its own data and starts there.
  std::optional<double> latency_ms;
};

/// A schedule: a preset name or a positions CSV (heading_deg,pitch_deg,roll_deg).
struct ScheduleConfig {
  std::string preset;                 ///< empty when `file` is used
  std::filesystem::path file;         ///< resolved relative to the configuration file
  int samples_per_position = 10;
  /// "optimised": the positions in the order of least move time (station/visit_order.hpp);
  /// "as-listed": in the schedule's own order.
  std::string order = "optimised";
  std::vector<drivers::AxisAngles> positions;  ///< resolved (load_station_config fills it)
  /// "stop-and-go": position by position; "sweep" ([schedule] only): the calibration phase
  /// turns the heading axis continuously through one ring per sweep_pitches_deg entry.
  std::string mode = "stop-and-go";
  /// The sweep's rings, one full heading turn each at its pitch, taken in this order with the
  /// direction alternating (clockwise first), so a latency shows as opposite biases.
  std::vector<double> sweep_pitches_deg = kDefaultSweepPitchesDeg;
  double sweep_rate_deg_s = 20.0;  ///< heading rate through a ring

  /// Chosen with the fit's covariance (docs/calibration.md, "Sweep"): of three-ring sets at
  /// pitches -p, 0, p, the bound on the level RMS heading error is flat for p = 20..40 deg and
  /// rises beyond; 40 keeps the tilted rings off the verification's 30 deg tilt.
  static inline const std::vector<double> kDefaultSweepPitchesDeg = {-40.0, 0.0, 40.0};
  bool sweep() const { return mode == "sweep"; }
};

/// The guard band below the heading limit ([limits], configuration.md): a passing unit whose
/// peak heading error lies within it is MARGINAL (it passes and is shipped, marked).
struct GuardBandConfig {
  enum class Kind { none, fixed, predicted };
  Kind kind = Kind::none;
  double fixed_deg = 0.0;  ///< Kind::fixed: guard_band_deg
  double sigmas = 2.0;     ///< Kind::predicted: guard_band_sigmas times the fit's predicted 1-sigma
};

/// Optional limits beyond the peak heading error ([limits], configuration.md); an unset one is
/// not checked, a unit over any set one fails. The guard band applies to the peak only.
struct ExtraLimitsConfig {
  std::optional<double> max_rms_error_deg;      ///< RMS of the per-position mean heading errors
  std::optional<double> max_sample_error_deg;   ///< largest single-sample heading error
  std::optional<double> max_field_residual_uT;  ///< spread (sd) of the calibrated field magnitude
  std::optional<double> max_dip_spread_deg;     ///< spread (sd) of the calibrated dip angle
  std::optional<double> max_hard_iron_uT;       ///< magnitude of the fitted hard-iron offset
  bool any() const {
    return max_rms_error_deg || max_sample_error_deg || max_field_residual_uT || max_dip_spread_deg || max_hard_iron_uT;
  }
};

struct StationConfig {
  std::string station_id = "line1-st1";
  std::string station_description;
  std::string operator_name;
  /// The station's Ed25519 private key (PEM, compass-rig keygen), resolved relative to the
  /// configuration file; empty: certificates are stored unsigned.
  std::filesystem::path signing_key;

  TurntableConfig turntable;
  EncoderConfig encoder;
  CompassConfig compass;
  ScheduleConfig schedule;  ///< calibration positions
  ScheduleConfig verify;    ///< certification positions, never the calibration ones

  double max_heading_error_deg = 0.5;
  GuardBandConfig guard_band;
  ExtraLimitsConfig limits;
  double north_offset_deg = 0.0;
  std::optional<double> field_magnitude_uT;  ///< surveyed site field, if known

  std::string method = "automatic";  ///< calibration method (calib::parse_method names)

  std::filesystem::path db_path = "compass-rig.db";
  std::filesystem::path report_dir;  ///< empty: no report files

  std::string source_name = "(built-in defaults)";  ///< the file it came from, for messages
};

/// The built-in defaults (paper46 / level36+tilt30, schedules resolved).
StationConfig default_station_config();

/// Parses and validates a configuration file. Throws config::ConfigError (one line, naming the
/// key) for anything wrong, including a schedule position outside the travel.
StationConfig load_station_config(const std::filesystem::path& path);
/// Same for text; `source_name` stands for the file in messages, relative schedule files are
/// resolved against `base_dir`.
StationConfig parse_station_config(std::string_view text, const std::string& source_name,
                                   const std::filesystem::path& base_dir = {});

/// Resolves both schedules (presets or files) and checks them against the travel and each
/// other. Called by the loaders; call it again after changing a config in code.
void resolve_schedules(StationConfig& config, const std::filesystem::path& base_dir = {});

/// Reads a positions CSV (header heading_deg,pitch_deg,roll_deg; roll optional). Throws
/// config::ConfigError naming the file and line.
std::vector<drivers::AxisAngles> read_positions_csv(const std::filesystem::path& path);

/// The effective configuration as TOML (every key), recorded with each run.
std::string to_toml(const StationConfig& config);

}  // namespace compass::rig
