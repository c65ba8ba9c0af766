// Reference fit: the full 12-parameter magnetometer model fitted against encoder truth.
//
// In: raw magnetometer samples (uT, body frame FRD) each with the encoder attitude of the
// turntable at that sample. Model (calibration-math.md, "Step 3"):
//   m_raw_i = M * body_R_ned(truth_i, heading + north offset) * m_ned + b + noise,
//   m_ned = F * (cos dip, 0, sin dip)   (NED, magnetic north: no east component).
// Out: M (3x3, 9 parameters), b (uT, 3), dip (deg), the field magnitude F, optionally the north
// offset, the calibration Q = M^-1 (m_cal = Q (m_raw - b)), the parameter covariance and the
// heading uncertainty it implies at level.
//
// Method. For fixed dip (and north offset) the model is linear in (M, b): every raw axis k is
// an independent 4-parameter linear least-squares problem on the design [u_i^T 1],
// u_i = body_R_ned_i * m_ned. The dip is found by a 1-D search (coarse grid, then golden
// section) on the variable-projection cost; then all parameters are refined together by
// Gauss-Newton on the raw residuals, which with isotropic Gaussian noise is the maximum-
// likelihood estimate. Outliers: iteratively reweighted least squares with a Huber weight on
// the per-sample residual norm, scale from the median residual (option; with k = 3.5 sigma a
// clean sample is practically never down-weighted, so clean data are not biased).
//
// Field magnitude convention. F and the scale of M are not separable (only M F is observed).
// If ReferenceFitOptions::field_magnitude_uT > 0 (a surveyed site field), F is that value and
// M carries the sensor gains. Otherwise F = |det(M F)|^(1/3): M is normalised to |det M| = 1,
// i.e. F is the geometric mean of gain times field. In both cases |m_cal| = F (uT) for a
// perfect sample. Heading does not depend on the convention.
//
// North offset (magnetic heading of the encoder's zero). Surveyed (option, default 0), or
// estimated (estimate_north_offset). At level a north offset and a yaw of the sensor in the
// housing (part of M) are the same rotation about the vertical: they are separated only by the
// tilted positions (rotation about NED down vs about body z), so estimating the offset is
// possible with a tilted schedule but inflates the heading uncertainty (visible in the
// covariance and in predicted_heading_sigma_deg). Survey it when possible.
//
// Pure functions, thread-safe; never throw on bad data, never return NaN (status instead).
#pragma once

#include <span>
#include <vector>

#include <Eigen/Core>

#include "compass/calib/attitude.hpp"
#include "compass/calib/fit_status.hpp"
#include "compass/calib/sample.hpp"

namespace compass::calib {

enum class RobustLoss {
  none,   ///< plain least squares
  huber,  ///< IRLS, weight min(1, k / (|r_i| / s)), s = robust scale of the residual norms
};

struct ReferenceFitOptions {
  /// Magnetic heading of the encoder's heading zero: true heading = encoder heading + this.
  double north_offset_deg = 0.0;
  /// Estimate the north offset (starting from north_offset_deg) instead of trusting it.
  bool estimate_north_offset = false;
  /// Known site field magnitude (uT); <= 0 selects the |det M| = 1 convention (see above).
  double field_magnitude_uT = 0.0;
  /// Dip search interval (deg), NED convention: positive = field points down.
  double dip_min_deg = -89.0;
  double dip_max_deg = 89.0;
  int max_iterations = 30;
  /// Gauss-Newton stops when the largest parameter step relative to its scale is below this.
  double step_tolerance = 1e-10;
  RobustLoss robust = RobustLoss::huber;
  /// Huber threshold in units of the per-sample residual-norm scale.
  double huber_k = 3.5;
  /// Level headings (evenly spaced over 360 deg) used to predict the heading uncertainty.
  int prediction_headings = 36;
};

/// Parameter order in ReferenceFitResult::covariance:
/// 0..8 M row-major (raw uT per body uT / F), 9..11 b (uT), 12 dip (rad),
/// 13 north offset (rad, only if estimated).
struct ReferenceFitResult {
  FitStatus status = FitStatus::invalid_input;
  /// Calibration: m_cal = Q * (m_raw - offset_uT), m_cal in uT of the field F, body frame.
  Eigen::Matrix3d Q = Eigen::Matrix3d::Identity();
  /// Forward model matrix M = Q^-1 (dimensionless gains including F normalisation).
  Eigen::Matrix3d M = Eigen::Matrix3d::Identity();
  /// Hard-iron plus zero offset b (uT, raw frame).
  Eigen::Vector3d offset_uT = Eigen::Vector3d::Zero();
  double dip_deg = 0.0;
  double field_magnitude_uT = 0.0;
  /// The north offset used (surveyed value, or the estimate).
  double north_offset_deg = 0.0;
  /// RMS over all residual components (uT), unweighted.
  double residual_rms_uT = 0.0;
  /// Estimated noise standard deviation per axis (uT), weighted, N*3 - p degrees of freedom.
  double noise_sigma_uT = 0.0;
  /// Parameter covariance sigma^2 (J^T W J)^-1 (order documented above).
  Eigen::MatrixXd covariance;
  double dip_sigma_deg = 0.0;
  double north_offset_sigma_deg = 0.0;
  Eigen::Vector3d offset_sigma_uT = Eigen::Vector3d::Zero();
  /// Predicted 1-sigma heading error at level (magnetometer part only, perfect accelerometer):
  /// largest and RMS over `prediction_headings` level headings (deg).
  double predicted_heading_sigma_deg = 0.0;
  double predicted_heading_sigma_rms_deg = 0.0;
  /// Condition number of the weighted Jacobian (columns scaled to unit norm).
  double condition_number = 0.0;
  int iterations = 0;
  /// Samples used, samples skipped for lacking truth, samples down-weighted (weight < 1).
  int samples_used = 0;
  int samples_without_truth = 0;
  int samples_downweighted = 0;
  /// Final IRLS weight per used sample (1 for plain least squares), in input order.
  std::vector<double> weights;
};

/// Fit against encoder truth from recorded samples (samples without truth are skipped).
/// Needs >= 8 samples with truth whose attitudes excite all of M (degenerate_coverage
/// otherwise, e.g. a single position or level headings only).
ReferenceFitResult fit_reference(std::span<const Sample> samples, const ReferenceFitOptions& options = {});

/// Same, from parallel arrays of raw magnetometer readings (uT) and encoder attitudes.
ReferenceFitResult fit_reference(std::span<const Eigen::Vector3d> mag_raw_uT, std::span<const Attitude> truth,
                                 const ReferenceFitOptions& options = {});

}  // namespace compass::calib
