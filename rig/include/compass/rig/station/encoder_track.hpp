// The encoder's attitude between its readings: truth at a sample's time of validity.
//
// In: encoder readings, each timestamped on the host's steady clock when its reply arrived
// (drivers::EncoderReading::host_time), in the order they were taken; and the times a truth is
// wanted at, usually a compass sample's host receive time minus the unit's latency
// (time_of_validity()). Out: the axis angles linearly interpolated between the two readings
// around that time. The heading goes the shorter way round between two readings, so a table
// turning through 0/360 interpolates through it (the readings must be taken less than half a
// turn apart, which any encoder rate faster than 2 x the axis rate / 180 deg guarantees); the
// result is wrapped to [0, 360). A time outside the readings kept has no truth (nullopt): the
// sweep never extrapolates.
//
// Thread safety: none; one owner.
#pragma once

#include <chrono>
#include <cstddef>
#include <deque>
#include <optional>

#include "compass/drivers/turntable.hpp"

namespace compass::rig {

/// One encoder reading on the host's clock.
struct TimedAngles {
  std::chrono::steady_clock::time_point host_time;
  drivers::AxisAngles angles;  ///< heading [0, 360), pitch and roll as read
};

/// `a` and `b` interpolated at `t` (a.host_time <= t <= b.host_time; a.host_time == b.host_time
/// gives `a`): pitch and roll linearly, the heading along the shorter arc, wrapped to [0, 360).
drivers::AxisAngles interpolate_angles(const TimedAngles& a, const TimedAngles& b,
                                       std::chrono::steady_clock::time_point t);

/// The time a sample received at `host_receive` describes: `latency` (the unit's own delay
/// plus the transport) earlier.
std::chrono::steady_clock::time_point time_of_validity(std::chrono::steady_clock::time_point host_receive,
                                                       std::chrono::duration<double> latency);

class EncoderTrack {
 public:
  /// Keeps at most `capacity` readings (the oldest go first); 0: no limit.
  explicit EncoderTrack(std::size_t capacity = 0) : capacity_(capacity) {}

  /// Adds a reading. Readings older than the newest kept are refused (false): the host clock
  /// is monotonic, so an older one is a reading taken out of order.
  bool add(const TimedAngles& reading);
  bool add(const drivers::EncoderReading& reading) { return add(TimedAngles{reading.host_time, reading.angles}); }

  /// The attitude at `t`, interpolated between the readings around it; nullopt when `t` lies
  /// before the first or after the last reading kept.
  std::optional<drivers::AxisAngles> at(std::chrono::steady_clock::time_point t) const;

  bool empty() const { return readings_.empty(); }
  std::size_t size() const { return readings_.size(); }
  const std::deque<TimedAngles>& readings() const { return readings_; }
  /// Drops the readings older than the last one at or before `t` (what at(t' >= t) still needs).
  void forget_before(std::chrono::steady_clock::time_point t);
  void clear() { readings_.clear(); }

 private:
  std::size_t capacity_;
  std::deque<TimedAngles> readings_;
};

}  // namespace compass::rig
