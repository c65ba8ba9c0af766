// The simulated turntable and encoder: axis profiles, tracking loop, faults, watchdog.
#include "compass/drivers/sim/sim_world.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <deque>
#include <stdexcept>

#include "compass/drivers/modbus.hpp"
#include "compass/drivers/register_codec.hpp"

namespace compass::drivers::sim {

namespace {

using Clock = std::chrono::steady_clock;
constexpr double kPi = 3.14159265358979323846;
constexpr double kAtRest = 1e-9;     // deg, deg/s: nothing left to integrate
constexpr double kMovingSpeed = 0.01;  // deg/s: the load counts as moving above it

enum AxisIndex { kHeading = 0, kPitch = 1, kRoll = 2 };

struct Axis {
  double target = 0.0;  // profile goal (deg; heading unwrapped)
  double p = 0.0;       // profile position
  double v = 0.0;       // profile velocity
  double x = 0.0;       // load position (the truth)
  double xd = 0.0;      // load velocity
  bool done = true;     // the profile reached its goal
  double stuck_s = 0.0; // sim time the load has been held away from the profile (stall)
};
constexpr double kStallTimeout = 1.0;  // s: a stalled axis short of its goal latches fault 2

double sign(double v) { return v < 0.0 ? -1.0 : 1.0; }

/// The load's positions at one sim time (heading unwrapped), for true_angles_ago().
struct HistoryPoint {
  double t = 0.0;
  std::array<double, 3> x{};
};

}  // namespace

struct SimWorld::State {
  std::array<Axis, 3> axes;
  // clocks: sim = sim_base + (real - real_base) * time_scale
  Clock::time_point real_base;
  double sim_base = 0.0;
  double time_scale = 1.0;
  double sim_now = 0.0;
  // table
  bool homed = false;
  bool homing = false;
  bool goal_valid = true;
  double settled_s = 0.0;  // sim time every axis has been settled without a break (dwell)
  std::uint16_t fault_code = 0;
  bool heartbeat_lost = false;
  double max_rate_override = 0.0;
  // mailbox
  std::uint16_t pending_command = 0;
  RawSetpoints pending_setpoints;
  double pending_since = 0.0;
  std::uint64_t taken = 0;
  // watchdog (wall time with the real-time clock, sim time with the stepped one)
  bool heartbeat_armed = false;
  std::uint16_t heartbeat_value = 0;
  Clock::time_point heartbeat_changed;
  double heartbeat_changed_sim = 0.0;
  WorldFaults faults;
  std::mt19937_64 rng;
  std::normal_distribution<double> unit_normal{0.0, 1.0};
  // encoder sampled at its own rate: the reading latched at the last update
  EncoderCounts encoder_latched;
  std::uint64_t encoder_next_update = 0;  // index k of the next update at k / rate_hz
  std::deque<HistoryPoint> history;
};

namespace {

const AxisDynamics& dynamics(const SimWorldConfig& c, int i) {
  return i == kHeading ? c.heading : (i == kPitch ? c.pitch : c.roll);
}

int axis_count(const SimWorldConfig& c) { return c.has_roll_axis ? 3 : 2; }

void controlled_stop(SimWorld::State& s, const SimWorldConfig& c) {
  for (int i = 0; i < 3; ++i) {
    Axis& a = s.axes[i];
    const double accel = dynamics(c, i).accel_deg_per_s2;
    a.target = a.p + sign(a.v) * a.v * a.v / (2.0 * accel);
    a.done = false;
  }
  s.goal_valid = false;
  s.homing = false;
}

void hard_stop(SimWorld::State& s) {
  for (Axis& a : s.axes) {
    a.p = a.target = a.x;
    a.v = a.xd = 0.0;
    a.done = true;
  }
  s.goal_valid = false;
  s.homing = false;
}

void latch_fault(SimWorld::State& s, const SimWorldConfig& c, TableFault fault) {
  if (fault == TableFault::estop) {
    s.fault_code = static_cast<std::uint16_t>(fault);
    hard_stop(s);
    return;
  }
  if (s.fault_code == 0) s.fault_code = static_cast<std::uint16_t>(fault);
  if (fault == TableFault::heartbeat_lost) s.heartbeat_lost = true;
  controlled_stop(s, c);
}

bool settled(const SimWorld::State& s, const SimWorldConfig& c) {
  for (int i = 0; i < axis_count(c); ++i) {
    const Axis& a = s.axes[i];
    if (!a.done || std::abs(a.x - a.target) > dynamics(c, i).in_position_tolerance_deg ||
        std::abs(a.xd) > kMovingSpeed)
      return false;
  }
  return true;
}

bool at_rest(const SimWorld::State& s, const SimWorldConfig& c) {
  for (int i = 0; i < axis_count(c); ++i) {
    const Axis& a = s.axes[i];
    if (!a.done) return false;
    if (s.faults.stall) {
      if (std::abs(a.x - a.p) > dynamics(c, i).in_position_tolerance_deg && s.fault_code == 0) return false;
      continue;
    }
    if (std::abs(a.x - a.p) > kAtRest || std::abs(a.xd) > kAtRest) return false;
  }
  return true;
}

void step(SimWorld::State& s, const SimWorldConfig& c, double dt) {
  for (int i = 0; i < axis_count(c); ++i) {
    Axis& a = s.axes[i];
    const AxisDynamics& d = dynamics(c, i);
    const double accel = d.accel_deg_per_s2;
    double vmax = d.max_rate_deg_per_s;
    if (s.max_rate_override > 0.0) vmax = std::min(vmax, s.max_rate_override);
    if (!a.done) {
      const double dist = a.target - a.p;
      if (std::abs(dist) <= std::max(std::abs(a.v) * dt, 1e-9) && std::abs(a.v) <= accel * dt * 2.0) {
        a.p = a.target;
        a.v = 0.0;
        a.done = true;
      } else {
        const double v_goal = sign(dist) * std::min(vmax, std::sqrt(2.0 * accel * std::abs(dist)));
        a.v += std::clamp(v_goal - a.v, -accel * dt, accel * dt);
        a.p += a.v * dt;
      }
    }
    if (s.faults.stall) {
      a.xd = 0.0;
      a.stuck_s = std::abs(a.p - a.x) > d.in_position_tolerance_deg ? a.stuck_s + dt : 0.0;
      if (a.stuck_s > kStallTimeout && s.fault_code == 0) latch_fault(s, c, TableFault::following_error);
    } else {
      a.stuck_s = 0.0;
      const double wn = 2.0 * kPi * d.natural_frequency_hz;
      const double xdd = wn * wn * (a.p - a.x) - 2.0 * d.damping_ratio * wn * a.xd;
      a.xd += xdd * dt;
      a.x += a.xd * dt;
    }
    if (std::abs(a.p - a.x) > d.following_error_limit_deg && s.fault_code == 0) {
      latch_fault(s, c, TableFault::following_error);
    }
  }
  s.settled_s = settled(s, c) ? s.settled_s + dt : 0.0;
  if (s.homing && settled(s, c)) {
    s.homing = false;
    s.homed = true;
  }
}

/// Encoder positions and overspeed of the current state (noise drawn now); the status bits
/// valid and battery low are the caller's.
EncoderCounts read_encoder(SimWorld::State& s, const SimWorldConfig& c) {
  const EncoderModel& m = c.encoder;
  const double deg_per_count = 360.0 / static_cast<double>(m.counts_per_rev);
  const auto read = [&](int i, double zero_offset_deg) {
    const double noise_deg = m.noise_counts > 0.0 ? s.unit_normal(s.rng) * m.noise_counts * deg_per_count : 0.0;
    return deg_to_counts(s.axes[i].x + noise_deg, m.counts_per_rev, zero_offset_deg);
  };
  EncoderCounts e;
  e.heading = read(kHeading, m.zero_offset_deg.heading_deg);
  e.pitch = read(kPitch, m.zero_offset_deg.pitch_deg);
  e.roll = read(kRoll, m.zero_offset_deg.roll_deg);
  e.overspeed = false;
  for (const Axis& a : s.axes) e.overspeed = e.overspeed || std::abs(a.xd) > m.overspeed_deg_per_s;
  return e;
}

/// Encoder update due at sim_now (rate_hz > 0): latch the reading, schedule the next update.
void update_encoder(SimWorld::State& s, const SimWorldConfig& c) {
  s.encoder_latched = read_encoder(s, c);
  // 1e-9: an update landing exactly on k / rate_hz is update k, whatever the rounding
  s.encoder_next_update = static_cast<std::uint64_t>(std::floor(s.sim_now * c.encoder.rate_hz + 1e-9)) + 1;
}

double next_encoder_update_s(const SimWorld::State& s, const SimWorldConfig& c) {
  return static_cast<double>(s.encoder_next_update) / c.encoder.rate_hz;
}

void record_history(SimWorld::State& s, const SimWorldConfig& c) {
  if (c.history_s <= 0.0) return;
  s.history.push_back({s.sim_now, {s.axes[0].x, s.axes[1].x, s.axes[2].x}});
  // keep one point at or before the window's start, so that every age inside it interpolates
  while (s.history.size() > 2 && s.history[1].t <= s.sim_now - c.history_s) s.history.pop_front();
}

void take_command(SimWorld::State& s, const SimWorldConfig& c) {
  const std::uint16_t command = s.pending_command;
  const RawSetpoints sp = s.pending_setpoints;
  s.pending_command = 0;
  ++s.taken;
  const bool blocked = s.faults.estop || s.fault_code != 0;
  switch (static_cast<TableCommand>(command)) {
    case TableCommand::move: {
      if (blocked) return;
      const double full_turn = 360.0 * sp.units_per_deg;
      const double heading_deg = sp.heading / sp.units_per_deg;
      const double pitch_deg = sp.pitch / sp.units_per_deg;
      const double roll_deg = sp.roll / sp.units_per_deg;
      const bool heading_ok = sp.heading >= 0 && sp.heading < full_turn;
      const bool pitch_ok = pitch_deg >= c.travel.pitch_min_deg && pitch_deg <= c.travel.pitch_max_deg;
      const bool roll_ok =
          !c.has_roll_axis || (roll_deg >= c.travel.roll_min_deg && roll_deg <= c.travel.roll_max_deg);
      if (!heading_ok || !pitch_ok || !roll_ok) {
        latch_fault(s, c, TableFault::setpoint_out_of_range);
        return;
      }
      if (!s.homed) {
        latch_fault(s, c, TableFault::not_homed);
        return;
      }
      Axis& h = s.axes[kHeading];
      h.target = h.p + wrap_deg_pm180(heading_deg - h.p);
      s.axes[kPitch].target = pitch_deg;
      if (c.has_roll_axis) s.axes[kRoll].target = roll_deg;
      for (Axis& a : s.axes) a.done = false;
      s.goal_valid = true;
      return;
    }
    case TableCommand::stop:
      controlled_stop(s, c);
      return;
    case TableCommand::home: {
      if (blocked) return;
      Axis& h = s.axes[kHeading];
      h.target = h.p + wrap_deg_pm180(0.0 - h.p);
      s.axes[kPitch].target = 0.0;
      s.axes[kRoll].target = 0.0;
      for (Axis& a : s.axes) a.done = false;
      s.goal_valid = true;
      s.homing = true;
      s.homed = false;
      return;
    }
    case TableCommand::clear_fault:
      if (s.faults.estop) return;
      s.fault_code = 0;
      s.heartbeat_lost = false;
      s.heartbeat_armed = false;
      for (Axis& a : s.axes) {  // the drive re-synchronises its profile with the load
        a.p = a.target = a.x;
        a.v = 0.0;
        a.done = true;
      }
      return;
    case TableCommand::none:
      return;
  }
}

/// Integrates from sim_now to `until`: mailbox commands are taken when their latency is up
/// and the encoder updates at its own instants (steps end exactly there); at rest the world
/// skips ahead.
void integrate_to(SimWorld::State& s, const SimWorldConfig& c, double until) {
  const double latency_s = c.command_latency_ms / 1000.0;
  const bool sampled = c.encoder.rate_hz > 0.0;
  while (s.sim_now < until) {
    if (s.pending_command != 0 && s.sim_now >= s.pending_since + latency_s) take_command(s, c);
    if (sampled && s.sim_now >= next_encoder_update_s(s, c)) update_encoder(s, c);
    if (at_rest(s, c) && s.pending_command == 0) {
      if (settled(s, c)) s.settled_s += until - s.sim_now;  // at rest the dwell goes on
      s.sim_now = until;
      record_history(s, c);
      break;
    }
    double h = std::min(c.integration_step_s, until - s.sim_now);
    if (s.pending_command != 0) h = std::min(h, std::max(s.pending_since + latency_s - s.sim_now, 1e-9));
    if (sampled) h = std::min(h, std::max(next_encoder_update_s(s, c) - s.sim_now, 1e-9));
    step(s, c, h);
    s.sim_now += h;
    record_history(s, c);
  }
  if (s.pending_command != 0 && s.sim_now >= s.pending_since + latency_s) take_command(s, c);
  // at rest every skipped update would have read the same state
  if (sampled && s.sim_now >= next_encoder_update_s(s, c)) update_encoder(s, c);
}

bool watchdog_running(const SimWorld::State& s, const SimWorldConfig& c) {
  return s.heartbeat_armed && !s.heartbeat_lost && c.heartbeat_timeout_ms > 0;
}

void trip_watchdog(SimWorld::State& s, const SimWorldConfig& c) {
  latch_fault(s, c, TableFault::heartbeat_lost);
  s.heartbeat_armed = false;
}

}  // namespace

SimWorld::SimWorld(SimWorldConfig config) : config_(std::move(config)), state_(std::make_unique<State>()) {
  if (!(config_.time_scale > 0.0)) throw std::invalid_argument("sim world: time_scale must be > 0");
  if (!(config_.integration_step_s > 0.0)) throw std::invalid_argument("sim world: integration step must be > 0");
  if (!(config_.history_s >= 0.0) || !(config_.encoder.rate_hz >= 0.0) || !std::isfinite(config_.history_s) ||
      !std::isfinite(config_.encoder.rate_hz))
    throw std::invalid_argument("sim world: history_s and the encoder's rate_hz must be finite and >= 0");
  if (config_.encoder.counts_per_rev < 2) throw std::invalid_argument("sim world: counts_per_rev must be >= 2");
  for (int i = 0; i < 3; ++i) {
    const AxisDynamics& d = dynamics(config_, i);
    if (!(d.max_rate_deg_per_s > 0.0) || !(d.accel_deg_per_s2 > 0.0) || !(d.natural_frequency_hz > 0.0) ||
        !(d.damping_ratio > 0.0) || !(d.following_error_limit_deg > 0.0) || !(d.in_position_tolerance_deg > 0.0))
      throw std::invalid_argument("sim world: axis rates, accelerations, loop and limits must be > 0");
  }
  State& s = *state_;
  s.real_base = Clock::now();
  s.time_scale = config_.time_scale;
  s.homed = config_.start_homed;
  s.faults = config_.faults;
  s.rng.seed(config_.seed);
  const double start[3] = {wrap_deg_360(config_.start_angles.heading_deg), config_.start_angles.pitch_deg,
                           config_.has_roll_axis ? config_.start_angles.roll_deg : 0.0};
  for (int i = 0; i < 3; ++i) {
    Axis& a = s.axes[i];
    a.target = a.p = a.x = start[i];
  }
  if (s.faults.estop) latch_fault(s, config_, TableFault::estop);
  if (config_.encoder.rate_hz > 0.0) update_encoder(s, config_);
  record_history(s, config_);
}

SimWorld::~SimWorld() = default;

void SimWorld::advance_locked() const {
  if (config_.clock == SimClock::stepped) return;
  State& s = *state_;
  const auto now = Clock::now();
  const auto sim_at = [&](Clock::time_point t) {
    return s.sim_base + std::chrono::duration<double>(t - s.real_base).count() * s.time_scale;
  };
  if (watchdog_running(s, config_)) {
    const auto deadline = s.heartbeat_changed + std::chrono::milliseconds(config_.heartbeat_timeout_ms);
    if (now >= deadline) {
      integrate_to(s, config_, std::max(s.sim_now, sim_at(deadline)));
      trip_watchdog(s, config_);
    }
  }
  integrate_to(s, config_, sim_at(now));
}

void SimWorld::advance(std::chrono::duration<double> dt) {
  if (config_.clock != SimClock::stepped) throw std::logic_error("sim world: advance() needs the stepped clock");
  if (!(dt.count() >= 0.0) || !std::isfinite(dt.count()))
    throw std::invalid_argument("sim world: advance() needs a finite step >= 0");
  std::lock_guard lock(mutex_);
  State& s = *state_;
  const double until = s.sim_now + dt.count();
  if (watchdog_running(s, config_)) {
    const double deadline = s.heartbeat_changed_sim + config_.heartbeat_timeout_ms / 1000.0;
    if (until >= deadline) {
      integrate_to(s, config_, std::max(s.sim_now, deadline));
      trip_watchdog(s, config_);
    }
  }
  integrate_to(s, config_, until);
}

void SimWorld::post_command(std::uint16_t command, const RawSetpoints& setpoints) {
  if (command == 0) return;
  std::lock_guard lock(mutex_);
  advance_locked();
  State& s = *state_;
  s.pending_command = command;
  s.pending_setpoints = setpoints;
  s.pending_since = s.sim_now;
  if (config_.command_latency_ms <= 0) take_command(s, config_);
}

std::uint16_t SimWorld::pending_command() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  return state_->pending_command;
}

void SimWorld::set_max_rate(double rate_deg_per_s) {
  std::lock_guard lock(mutex_);
  advance_locked();
  state_->max_rate_override = rate_deg_per_s > 0.0 ? rate_deg_per_s : 0.0;
}

void SimWorld::write_heartbeat(std::uint16_t value) {
  std::lock_guard lock(mutex_);
  advance_locked();
  State& s = *state_;
  if (s.heartbeat_lost) return;  // latched until cleared
  if (value == 0) {               // a clean end of the controller's session
    s.heartbeat_armed = false;
    return;
  }
  if (!s.heartbeat_armed || value != s.heartbeat_value) {
    s.heartbeat_armed = true;
    s.heartbeat_value = value;
    s.heartbeat_changed = Clock::now();
    s.heartbeat_changed_sim = s.sim_now;
  }
}

bool SimWorld::heartbeat_armed() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  return state_->heartbeat_armed;
}

TableStatus SimWorld::table_status() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  const State& s = *state_;
  TableStatus t;
  t.homed = s.homed;
  bool moving = false;
  for (int i = 0; i < axis_count(config_); ++i) {
    moving = moving || !s.axes[i].done || std::abs(s.axes[i].xd) > kMovingSpeed;
  }
  t.moving = moving;
  t.estop = s.faults.estop;
  t.fault = s.fault_code != 0;
  t.fault_code = static_cast<TableFault>(s.fault_code);
  t.heartbeat_lost = s.heartbeat_lost;
  t.in_position = s.goal_valid && s.pending_command == 0 && !t.fault && !t.estop && !s.homing && settled(s, config_) &&
                  s.settled_s >= 1e-3 * config_.in_position_dwell_ms;
  t.command_counter = static_cast<std::uint16_t>(s.taken & 0xFFFFu);
  t.motor.heading_deg = wrap_deg_360(s.axes[kHeading].x + config_.heading.motor_offset_deg);
  t.motor.pitch_deg = s.axes[kPitch].x + config_.pitch.motor_offset_deg;
  t.motor.roll_deg = s.axes[kRoll].x + config_.roll.motor_offset_deg;
  return t;
}

EncoderCounts SimWorld::encoder_counts() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  State& s = *state_;
  EncoderCounts e = config_.encoder.rate_hz > 0.0 ? s.encoder_latched : read_encoder(s, config_);
  e.valid = !s.faults.encoder_invalid;
  e.battery_low = s.faults.encoder_battery_low;
  return e;
}

AxisAngles SimWorld::true_angles() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  const State& s = *state_;
  return {wrap_deg_360(s.axes[kHeading].x), s.axes[kPitch].x, s.axes[kRoll].x};
}

AxisAngles SimWorld::true_angles_ago(std::chrono::duration<double> age) const {
  std::lock_guard lock(mutex_);
  advance_locked();
  const State& s = *state_;
  if (!(age.count() > 0.0) || s.history.empty()) {
    return {wrap_deg_360(s.axes[kHeading].x), s.axes[kPitch].x, s.axes[kRoll].x};
  }
  const double t = s.sim_now - age.count();
  const auto later = std::lower_bound(s.history.begin(), s.history.end(), t,
                                      [](const HistoryPoint& p, double time) { return p.t < time; });
  std::array<double, 3> x{};
  if (later == s.history.begin()) {
    x = later->x;  // older than the history kept
  } else if (later == s.history.end()) {
    x = s.history.back().x;
  } else {
    const HistoryPoint& a = *std::prev(later);
    const HistoryPoint& b = *later;
    const double f = b.t > a.t ? (t - a.t) / (b.t - a.t) : 1.0;
    for (int i = 0; i < 3; ++i) x[i] = a.x[i] + f * (b.x[i] - a.x[i]);
  }
  return {wrap_deg_360(x[kHeading]), x[kPitch], x[kRoll]};
}

std::chrono::duration<double> SimWorld::sim_time() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  return std::chrono::duration<double>(state_->sim_now);
}

std::uint64_t SimWorld::commands_taken() const {
  std::lock_guard lock(mutex_);
  advance_locked();
  return state_->taken;
}

void SimWorld::set_faults(const WorldFaults& faults) {
  set_stall(faults.stall);
  set_estop(faults.estop);
  set_encoder_invalid(faults.encoder_invalid);
  set_encoder_battery_low(faults.encoder_battery_low);
}

WorldFaults SimWorld::faults() const {
  std::lock_guard lock(mutex_);
  return state_->faults;
}

void SimWorld::set_stall(bool on) {
  std::lock_guard lock(mutex_);
  advance_locked();
  state_->faults.stall = on;
}

void SimWorld::set_estop(bool pressed) {
  std::lock_guard lock(mutex_);
  advance_locked();
  State& s = *state_;
  const bool was = s.faults.estop;
  s.faults.estop = pressed;
  if (pressed && !was) latch_fault(s, config_, TableFault::estop);
}

void SimWorld::set_encoder_invalid(bool on) {
  std::lock_guard lock(mutex_);
  state_->faults.encoder_invalid = on;
}

void SimWorld::set_encoder_battery_low(bool on) {
  std::lock_guard lock(mutex_);
  state_->faults.encoder_battery_low = on;
}

void SimWorld::inject_following_error() {
  std::lock_guard lock(mutex_);
  advance_locked();
  latch_fault(*state_, config_, TableFault::following_error);
}

void SimWorld::set_time_scale(double time_scale) {
  if (!(time_scale > 0.0)) throw std::invalid_argument("sim world: time_scale must be > 0");
  if (config_.clock == SimClock::stepped) throw std::logic_error("sim world: a stepped clock has no time scale");
  std::lock_guard lock(mutex_);
  advance_locked();
  State& s = *state_;
  s.real_base = Clock::now();
  s.sim_base = s.sim_now;
  s.time_scale = time_scale;
}

}  // namespace compass::drivers::sim
