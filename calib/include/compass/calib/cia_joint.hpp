// Joint maximum-likelihood fit of both sensors under both reference-free constraints (cia-joint).
//
// In: raw magnetometer (uT) and accelerometer (m/s^2) samples, body frame FRD, and a starting
// calibration of each (normally the cia result: Q = s R G, the ellipsoid or planar
// accelerometer route). Nothing about the attitudes: the encoder truth is never read.
// At one site every sample satisfies three constraints (calibration-math.md, steps 1 and 2):
//   |Q (m_i - b)| = F               (constant field magnitude)
//   |U (a_i - b_a)| = g             (constant specific force at rest)
//   h_i . d_i = sin(dip)            (constant angle between field and gravity),
// with h = Q (m - b) / |.|, d = -U (a - b_a) / |.|. The cia method uses them one after the other
// (ellipsoid, then rotation); here they are solved at once for Q (9), b (3), the accelerometer
// parameters the data excite (U upper triangular: 6 with gravity over the sphere, the 2x2 block
// of the two excited axes on a two-axis rig, plus their biases) and sin(dip), by
// Levenberg-Marquardt on the residuals (|h| / F - 1, |a| / g - 1, h . d - sin dip), each
// weighted by the inverse of its variance under isotropic Gaussian noise: sigma_m^2,
// sigma_a^2 and cos^2(dip) (sigma_m^2 + sigma_a^2) (relative noise of the magnetometer and the
// accelerometer, estimated from the residuals). To first order in the noise this is the
// maximum-likelihood estimate of the model with the attitudes as nuisance parameters.
// F and g are fixed (the scale of Q and U is set by them; heading does not depend on it).
//
// Roll known (CiaJointOptions::roll_known: the samples come from a table without a roll axis,
// which only the caller can know): every attitude is Ry(pitch) Rz(heading), so the calibrated
// specific force has no component along the silent accelerometer axis (body y). That gives a
// fourth residual per sample, a_cal_u / g (u the unexcited axis), which also frees that axis's
// row of U (its entries right of the diagonal) and its bias; the angle residual is decorrelated
// from it (its accelerometer noise along u is taken out, per sample). Applied only when exactly
// one accelerometer column is unexcited (gravity over the sphere cannot come from such a table)
// and kept only when the new residual's RMS is within max_silent_ratio of the accelerometer
// noise; otherwise the roll-unknown fit is returned (roll_known false in the result).
//
// Pure function, thread-safe, never throws on bad data and never returns NaN: a fit that cannot
// succeed says why in `status` and returns the start unchanged.
#pragma once

#include <array>
#include <span>

#include <Eigen/Core>

#include "compass/calib/fit_status.hpp"

namespace compass::calib {

struct CiaJointOptions {
  int max_iterations = 30;
  /// Converged when the relative decrease of the weighted cost is below this.
  double cost_tolerance = 1e-10;
  /// Floor of the relative noise estimates (noise-free data would give zero weights' inverse).
  double min_sigma_rel = 1e-7;
  /// Every sample's roll is 0 (a table without a roll axis; see top). Never inferred from data.
  bool roll_known = false;
  /// Roll known: largest RMS of a_cal_u / g over the accelerometer's relative noise for which
  /// the data are taken to agree with roll 0.
  double max_silent_ratio = 3.0;
};

struct CiaJointStart {
  Eigen::Matrix3d mag_matrix = Eigen::Matrix3d::Identity();  ///< Q
  Eigen::Vector3d mag_offset_uT = Eigen::Vector3d::Zero();   ///< b
  Eigen::Matrix3d accel_matrix = Eigen::Matrix3d::Identity();  ///< U, upper triangular
  Eigen::Vector3d accel_offset_mps2 = Eigen::Vector3d::Zero();  ///< b_a
  /// Accelerometer columns the data excite; an unexcited column's parameters stay as given.
  std::array<bool, 3> accel_columns_observed{true, true, true};
};

struct CiaJointResult {
  FitStatus status = FitStatus::invalid_input;
  Eigen::Matrix3d mag_matrix = Eigen::Matrix3d::Identity();
  Eigen::Vector3d mag_offset_uT = Eigen::Vector3d::Zero();
  Eigen::Matrix3d accel_matrix = Eigen::Matrix3d::Identity();
  Eigen::Vector3d accel_offset_mps2 = Eigen::Vector3d::Zero();
  double dip_deg = 0.0;
  /// Relative noise estimates behind the weights (RMS of |h| / F - 1 and |a| / g - 1).
  double mag_sigma_rel = 0.0;
  double accel_sigma_rel = 0.0;
  /// RMS of h . d - sin(dip) at the solution.
  double dot_residual_rms = 0.0;
  /// Weighted cost per residual at the start and at the solution (about 1 for a good fit).
  double start_cost = 0.0;
  double cost = 0.0;
  int parameters = 0;
  int iterations = 0;
  /// The roll-known fit was used (requested, one silent axis, residual within bounds).
  bool roll_known = false;
  /// Roll known was requested but the data contradict it (no silent axis, or the silent
  /// axis's residual beyond max_silent_ratio of the noise): the roll-unknown fit is the result.
  bool roll_known_rejected = false;
  /// RMS of a_cal_u / g over the samples (roll-known fit; 0 otherwise).
  double silent_residual_rms = 0.0;
};

/// The joint fit (see top). Needs >= 12 samples of finite, equal-length input
/// (too_few_samples / invalid_input), field_uT and gravity_mps2 > 0.
CiaJointResult fit_cia_joint(std::span<const Eigen::Vector3d> mag_raw_uT, std::span<const Eigen::Vector3d> accel_raw_mps2,
                             const CiaJointStart& start, double field_uT, double gravity_mps2,
                             const CiaJointOptions& options = {});

}  // namespace compass::calib
