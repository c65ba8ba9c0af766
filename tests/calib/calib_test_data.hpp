// Simulated datasets for the calibration tests: a schedule run through the forward model.
#pragma once

#include <algorithm>
#include <random>
#include <vector>

#include "compass/calib/sample.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::calib::testing {

inline std::vector<Sample> simulate_samples(const SensorErrorModel& model, const SiteField& site,
                                            const std::vector<Attitude>& schedule, int samples_per_position,
                                            std::mt19937_64* rng) {
  std::vector<Sample> out;
  out.reserve(schedule.size() * static_cast<std::size_t>(samples_per_position));
  for (std::size_t p = 0; p < schedule.size(); ++p) {
    for (int k = 0; k < samples_per_position; ++k) {
      const RawReading r = simulate_reading(model, site, schedule[p], rng);
      Sample s;
      s.mag_raw_uT = r.mag_uT;
      s.accel_raw_mps2 = r.accel_mps2;
      s.truth = schedule[p];
      s.position_index = static_cast<int>(p);
      out.push_back(s);
    }
  }
  return out;
}

inline std::vector<Eigen::Vector3d> mag_of(const std::vector<Sample>& samples) {
  std::vector<Eigen::Vector3d> out;
  for (const auto& s : samples) out.push_back(s.mag_raw_uT);
  return out;
}

inline std::vector<Eigen::Vector3d> accel_of(const std::vector<Sample>& samples) {
  std::vector<Eigen::Vector3d> out;
  for (const auto& s : samples) out.push_back(s.accel_raw_mps2);
  return out;
}

inline double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0.0 : (v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]));
}

}  // namespace compass::calib::testing
