// The encoder's attitude between its readings (encoder_track.hpp).
#include "compass/rig/station/encoder_track.hpp"

#include <algorithm>
#include <iterator>

#include "compass/calib/attitude.hpp"

namespace compass::rig {

using drivers::AxisAngles;
using SteadyTime = std::chrono::steady_clock::time_point;

AxisAngles interpolate_angles(const TimedAngles& a, const TimedAngles& b, SteadyTime t) {
  const double span_s = std::chrono::duration<double>(b.host_time - a.host_time).count();
  const double f = span_s > 0.0 ? std::chrono::duration<double>(t - a.host_time).count() / span_s : 0.0;
  AxisAngles out;
  out.heading_deg =
      calib::wrap_deg_360(a.angles.heading_deg + f * calib::wrap_deg_180(b.angles.heading_deg - a.angles.heading_deg));
  out.pitch_deg = a.angles.pitch_deg + f * (b.angles.pitch_deg - a.angles.pitch_deg);
  out.roll_deg = a.angles.roll_deg + f * (b.angles.roll_deg - a.angles.roll_deg);
  return out;
}

SteadyTime time_of_validity(SteadyTime host_receive, std::chrono::duration<double> latency) {
  return host_receive - std::chrono::duration_cast<std::chrono::steady_clock::duration>(latency);
}

bool EncoderTrack::add(const TimedAngles& reading) {
  if (!readings_.empty() && reading.host_time < readings_.back().host_time) return false;
  readings_.push_back(reading);
  if (capacity_ > 0 && readings_.size() > capacity_) readings_.pop_front();
  return true;
}

std::optional<AxisAngles> EncoderTrack::at(SteadyTime t) const {
  if (readings_.empty() || t < readings_.front().host_time || t > readings_.back().host_time) return std::nullopt;
  // the first reading later than t; the one before it is at or before t
  const auto later = std::upper_bound(readings_.begin(), readings_.end(), t,
                                      [](SteadyTime time, const TimedAngles& r) { return time < r.host_time; });
  if (later == readings_.end()) return readings_.back().angles;
  return interpolate_angles(*std::prev(later), *later, t);
}

void EncoderTrack::forget_before(SteadyTime t) {
  while (readings_.size() > 1 && readings_[1].host_time <= t) readings_.pop_front();
}

}  // namespace compass::rig
