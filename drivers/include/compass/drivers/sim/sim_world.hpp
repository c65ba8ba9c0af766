// The simulated world of a station: the turntable's axes and the absolute encoder.
//
// In: commands and register writes as the Modbus server receives them (setpoints, mailbox
// command, max rate, heartbeat), and fault knobs from tests. Out: table status and motor-side
// positions, encoder counts, and the true table attitude for the simulated compass.
// Each axis follows a rate- and acceleration-limited profile to its setpoint; the load tracks
// the profile through an underdamped second-order loop, which gives a following error while
// moving and a damped overshoot at arrival (settling). Motion runs on sim time. With the
// real-time clock (the running simulator) sim time runs time_scale times faster than wall time,
// the heartbeat watchdog runs on wall time, and the state advances lazily to "now" whenever it
// is observed or commanded. With the stepped clock (tests of dynamics) sim time moves only when
// advance() is called, and the watchdog runs on that sim time too: exact under any load.
//
// Thread safety: every member function may be called from any thread at any time.
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <mutex>
#include <random>

#include "compass/drivers/turntable.hpp"

namespace compass::drivers::sim {

struct AxisDynamics {
  double max_rate_deg_per_s = 20.0;   ///< profile rate limit (the max rate register lowers it)
  double accel_deg_per_s2 = 40.0;     ///< profile acceleration limit
  double natural_frequency_hz = 4.0;  ///< tracking loop: load follows the profile
  double damping_ratio = 0.5;         ///< < 1: damped overshoot at arrival
  double following_error_limit_deg = 3.0;  ///< |profile - load| beyond it latches fault 2
  double in_position_tolerance_deg = 0.005;
  double motor_offset_deg = 0.0;      ///< what the motor side reports minus the truth
};

struct EncoderModel {
  std::uint32_t counts_per_rev = 1u << 22;
  double noise_counts = 0.5;            ///< Gaussian noise sigma before quantisation
  AxisAngles zero_offset_deg;           ///< encoder reading (deg) at each axis zero
  double overspeed_deg_per_s = 90.0;    ///< status bit 1 above this axis speed
  /// The encoder's own update rate (sim Hz): positions and overspeed are latched at every
  /// multiple of 1 / rate_hz of sim time and held between updates. 0: every read is fresh.
  double rate_hz = 0.0;
};

/// Table and encoder faults (set by configuration, changed at run time with the setters).
struct WorldFaults {
  bool stall = false;            ///< the axes do not move; the following error grows to fault 2
  bool estop = false;            ///< e-stop pressed: immediate stop, fault 3
  bool encoder_invalid = false;  ///< encoder status bit 0 cleared
  bool encoder_battery_low = false;
};

/// How sim time advances.
enum class SimClock {
  real_time,  ///< sim time = time_scale x wall time since construction (the running simulator)
  stepped,    ///< sim time moves only by SimWorld::advance() (tests: exact under any load)
};

struct SimWorldConfig {
  AxisDynamics heading;
  AxisDynamics pitch;
  AxisDynamics roll;
  bool has_roll_axis = false;     ///< a two-axis table ignores the roll setpoint
  Travel travel;                  ///< what the table itself accepts (fault 1 outside)
  EncoderModel encoder;
  SimClock clock = SimClock::real_time;
  double time_scale = 1.0;        ///< sim seconds per wall second (real-time clock only)
  bool start_homed = true;        ///< false: a move before home latches fault 4
  AxisAngles start_angles;        ///< initial axis positions (deg)
  /// Wall time with the real-time clock, sim time with the stepped clock; 0 disables the watchdog.
  int heartbeat_timeout_ms = 2000;
  /// Sim time every axis must stay settled (inside its tolerance, not moving) before the
  /// in-position bit is set, as a real controller's in-position dwell: the damped overshoot at
  /// arrival passes through the tolerance window, and the bit must not flicker on and off.
  int in_position_dwell_ms = 200;
  /// Sim time a command waits in the mailbox before the table takes it (one PLC cycle).
  int command_latency_ms = 5;
  double integration_step_s = 0.0005;  ///< sim time step
  /// Sim time of attitude history kept for true_angles_ago() (e.g. a compass's sample latency).
  double history_s = 0.0;
  std::uint64_t seed = 7;         ///< encoder noise
  WorldFaults faults;
};

/// Encoder registers as the device reports them.
struct EncoderCounts {
  std::uint32_t heading = 0;
  std::uint32_t pitch = 0;
  std::uint32_t roll = 0;
  bool valid = true;
  bool overspeed = false;
  bool battery_low = false;
};

/// Raw setpoints as written to the holding registers (scaled units, see TurntableRegisterMap).
struct RawSetpoints {
  std::int32_t heading = 0;
  std::int32_t pitch = 0;
  std::int32_t roll = 0;
  double units_per_deg = 1000.0;
};

class SimWorld {
 public:
  explicit SimWorld(SimWorldConfig config = {});
  ~SimWorld();
  SimWorld(const SimWorld&) = delete;
  SimWorld& operator=(const SimWorld&) = delete;

  const SimWorldConfig& config() const noexcept { return config_; }

  // ---- what the controller does (through the Modbus server) ----
  /// Puts a command in the one-slot mailbox (overwriting one not yet taken); 0 is ignored.
  /// The setpoints are latched with it. An unknown code is taken and ignored.
  void post_command(std::uint16_t command, const RawSetpoints& setpoints);
  /// The command waiting in the mailbox (0 once taken).
  std::uint16_t pending_command() const;
  void set_max_rate(double rate_deg_per_s);  ///< 0 = the axes' own limits
  /// A heartbeat register write. A nonzero value arms the watchdog (a changing one feeds it);
  /// 0 disarms it (a controller ending its session cleanly). A latched loss stays latched.
  void write_heartbeat(std::uint16_t value);

  // ---- what the controller sees ----
  TableStatus table_status() const;
  EncoderCounts encoder_counts() const;
  /// The true table attitude (deg): heading in [0, 360), pitch and roll as positioned.
  AxisAngles true_angles() const;
  /// The true attitude `age` of sim time ago (linear between integration steps). Needs
  /// config().history_s >= age; older ages give the oldest attitude kept.
  AxisAngles true_angles_ago(std::chrono::duration<double> age) const;
  /// Sim time since construction.
  std::chrono::duration<double> sim_time() const;
  /// True while the heartbeat watchdog is armed.
  bool heartbeat_armed() const;

  // ---- the stepped clock ----
  /// Moves sim time forward by `dt` (>= 0), integrating the dynamics, taking mailbox commands
  /// and running the watchdog on the way. Throws std::logic_error with the real-time clock.
  void advance(std::chrono::duration<double> dt);
  /// Commands taken since construction (same as the command counter, not wrapped).
  std::uint64_t commands_taken() const;

  // ---- fault knobs ----
  void set_faults(const WorldFaults& faults);
  WorldFaults faults() const;
  void set_stall(bool on);
  void set_estop(bool pressed);
  void set_encoder_invalid(bool on);
  void set_encoder_battery_low(bool on);
  /// Latches fault 2 now (as if the following error had exceeded its limit).
  void inject_following_error();
  /// Changes the time scale from now on (sim time stays continuous). Throws std::logic_error
  /// with the stepped clock, which has no time scale.
  void set_time_scale(double time_scale);

  struct State;  ///< opaque, defined in sim_world.cpp

 private:
  void advance_locked() const;  ///< real-time clock: to now; stepped clock: nothing

  SimWorldConfig config_;
  mutable std::mutex mutex_;
  std::unique_ptr<State> state_;
};

}  // namespace compass::drivers::sim
