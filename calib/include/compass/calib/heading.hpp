// Tilt-compensated heading and heading errors against encoder truth.
//
// Formulas (calibration-math.md, conventions): d = -a/|a|, roll = atan2(d_y, d_z),
// pitch = atan2(-d_x, hypot(d_y, d_z)), Xh = m_x cos(pitch) + m_y sin(pitch) sin(roll) +
// m_z sin(pitch) cos(roll), Yh = m_y cos(roll) - m_z sin(roll), heading = atan2(-Yh, Xh),
// returned in [0, 360). Heading error = computed - (encoder heading + north offset), wrapped
// to (-180, 180]. Samples near vertical (|pitch| > kMaxHeadingPitchDeg) have no defined heading
// and are left out of the statistics (counted in `excluded`).
#pragma once

#include <cstddef>
#include <optional>
#include <span>
#include <vector>

#include <Eigen/Core>

#include "compass/calib/attitude.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/sample.hpp"

namespace compass::calib {

inline constexpr double kMaxHeadingPitchDeg = 80.0;

/// Heading (deg, [0, 360)) from calibrated body-frame magnetometer and accelerometer readings.
double tilt_compensated_heading_deg(const Eigen::Vector3d& mag_cal_body, const Eigen::Vector3d& accel_cal_body);

/// Heading error of one table position (the mean over its samples).
struct PositionError {
  int position_index = -1;
  Attitude truth;
  double mean_error_deg = 0.0;     ///< mean of the samples' wrapped errors
  double peak_abs_error_deg = 0.0; ///< largest |error| of a single sample
  std::size_t count = 0;
};

/// Statistics over positions: peak/rms/mean of the per-position mean errors (the rig averages
/// the samples it takes at a settled position); sample_* over the individual samples.
struct HeadingErrorStats {
  double peak_abs_deg = 0.0;
  double rms_deg = 0.0;
  double mean_deg = 0.0;
  std::size_t count = 0;  ///< samples used
  std::vector<PositionError> per_position;
  double sample_peak_abs_deg = 0.0;
  double sample_rms_deg = 0.0;
  std::size_t excluded = 0;  ///< samples without truth or near vertical
};

/// Heading error (deg, wrapped) of each sample: computed - (truth heading + north offset);
/// empty optional for samples without truth or near vertical.
std::vector<std::optional<double>> heading_errors_deg(const MagCalibration& mag, const AccelCalibration& accel,
                                                      std::span<const Sample> samples, double north_offset_deg);

/// Errors aggregated per position (position_index; samples with index -1 are grouped by
/// identical truth attitude). Positions in order of first appearance.
HeadingErrorStats heading_error_stats(const MagCalibration& mag, const AccelCalibration& accel,
                                      std::span<const Sample> samples, double north_offset_deg);

}  // namespace compass::calib
