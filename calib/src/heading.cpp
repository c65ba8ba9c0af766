// Tilt-compensated heading and heading error statistics (heading.hpp).
#include "compass/calib/heading.hpp"

#include <algorithm>
#include <cmath>
#include <map>
#include <numbers>

namespace compass::calib {

namespace {
constexpr double kDegPerRad = 180.0 / std::numbers::pi;
}  // namespace

double tilt_compensated_heading_deg(const Eigen::Vector3d& mag_cal_body, const Eigen::Vector3d& accel_cal_body) {
  const double norm = accel_cal_body.norm();
  if (!(norm > 0.0) || !std::isfinite(norm) || !mag_cal_body.allFinite()) return 0.0;
  const Eigen::Vector3d d = -accel_cal_body / norm;
  const double roll = std::atan2(d.y(), d.z());
  const double pitch = std::atan2(-d.x(), std::hypot(d.y(), d.z()));
  const Eigen::Vector3d& m = mag_cal_body;
  const double xh = m.x() * std::cos(pitch) + m.y() * std::sin(pitch) * std::sin(roll) +
                    m.z() * std::sin(pitch) * std::cos(roll);
  const double yh = m.y() * std::cos(roll) - m.z() * std::sin(roll);
  return wrap_deg_360(std::atan2(-yh, xh) * kDegPerRad);
}

std::vector<std::optional<double>> heading_errors_deg(const MagCalibration& mag, const AccelCalibration& accel,
                                                      std::span<const Sample> samples, double north_offset_deg) {
  std::vector<std::optional<double>> errors(samples.size());
  for (std::size_t i = 0; i < samples.size(); ++i) {
    const Sample& s = samples[i];
    if (!s.truth || std::abs(s.truth->pitch_deg) > kMaxHeadingPitchDeg) continue;
    if (!s.mag_raw_uT.allFinite() || !s.accel_raw_mps2.allFinite()) continue;
    const double heading = tilt_compensated_heading_deg(apply(mag, s.mag_raw_uT), apply(accel, s.accel_raw_mps2));
    const double error = wrap_deg_180(heading - (s.truth->heading_deg + north_offset_deg));
    if (std::isfinite(error)) errors[i] = error;
  }
  return errors;
}

HeadingErrorStats heading_error_stats(const MagCalibration& mag, const AccelCalibration& accel,
                                      std::span<const Sample> samples, double north_offset_deg) {
  HeadingErrorStats stats;
  const auto errors = heading_errors_deg(mag, accel, samples, north_offset_deg);
  std::map<int, std::size_t> by_index;
  std::vector<double> sums;
  double sample_sum_sq = 0.0;
  for (std::size_t i = 0; i < samples.size(); ++i) {
    if (!errors[i]) {
      ++stats.excluded;
      continue;
    }
    const double e = *errors[i];
    const Sample& s = samples[i];
    std::size_t group = stats.per_position.size();
    if (s.position_index >= 0) {
      const auto it = by_index.find(s.position_index);
      if (it != by_index.end()) group = it->second;
      else by_index.emplace(s.position_index, group);
    } else {
      for (std::size_t g = 0; g < stats.per_position.size(); ++g) {
        const PositionError& p = stats.per_position[g];
        if (p.position_index < 0 && p.truth.heading_deg == s.truth->heading_deg &&
            p.truth.pitch_deg == s.truth->pitch_deg && p.truth.roll_deg == s.truth->roll_deg) {
          group = g;
          break;
        }
      }
    }
    if (group == stats.per_position.size()) {
      PositionError p;
      p.position_index = s.position_index;
      p.truth = *s.truth;
      stats.per_position.push_back(p);
      sums.push_back(0.0);
    }
    PositionError& p = stats.per_position[group];
    sums[group] += e;
    ++p.count;
    p.peak_abs_error_deg = std::max(p.peak_abs_error_deg, std::abs(e));
    ++stats.count;
    sample_sum_sq += e * e;
    stats.sample_peak_abs_deg = std::max(stats.sample_peak_abs_deg, std::abs(e));
  }
  if (stats.per_position.empty()) return stats;
  double sum = 0.0;
  double sum_sq = 0.0;
  for (std::size_t g = 0; g < stats.per_position.size(); ++g) {
    PositionError& p = stats.per_position[g];
    p.mean_error_deg = sums[g] / static_cast<double>(p.count);
    sum += p.mean_error_deg;
    sum_sq += p.mean_error_deg * p.mean_error_deg;
    stats.peak_abs_deg = std::max(stats.peak_abs_deg, std::abs(p.mean_error_deg));
  }
  const auto positions = static_cast<double>(stats.per_position.size());
  stats.mean_deg = sum / positions;
  stats.rms_deg = std::sqrt(sum_sq / positions);
  stats.sample_rms_deg = std::sqrt(sample_sum_sq / static_cast<double>(stats.count));
  return stats;
}

}  // namespace compass::calib
