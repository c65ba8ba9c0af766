// Accelerometer calibration: a_cal = U * (a_raw - b_a), U upper triangular (9 parameters).
//
// Three ways in, chosen by calibrate() (calibration.hpp) from the data:
//  - fit_accel_ellipsoid: gravity covers the sphere; U = g * (upper triangular Cholesky factor
//    of the ellipsoid matrix), unique (calibration-math.md, step 1).
//  - fit_accel_against_truth: every sample has encoder truth; per raw axis k a linear least
//    squares a_raw_k = sum_{j >= k} C_kj a_true_j + b_k with a_true = body_R_ned * (0, 0, -g),
//    U = C^-1. A column j of C that the schedule never excites (gravity without a body-j
//    component, e.g. y on a two-axis rig) is filled with the mean observed diagonal scale,
//    not 1, with zeros off the diagonal, and flagged unobserved.
//  - fit_accel_planar: reference-free on a two-axis rig (gravity in a body plane): a 2-D
//    ellipse fit of the two excited raw axes gives their 2x2 upper triangular block and bias,
//    the third raw axis is regressed on the calibrated excited components, the unexcited
//    column is filled as above.
// Coverage metrics decide between them (direction_coverage). Pure functions, thread-safe.
#pragma once

#include <array>
#include <span>

#include <Eigen/Core>

#include "compass/calib/fit_status.hpp"
#include "compass/calib/sample.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::calib {

/// How well a set of directions covers the sphere.
struct DirectionCoverage {
  /// 3 * smallest eigenvalue of mean(u u^T) over unit directions u: 1 isotropic, 0 planar.
  double isotropy = 0.0;
  /// Fraction of the 26 direction bins (the cube's faces, edges and corners seen from its
  /// centre, nearest bin by angle) holding at least one direction: 1 full sphere.
  double bin_fraction = 0.0;
  /// The least excited direction (unit eigenvector of the smallest eigenvalue).
  Eigen::Vector3d weakest_direction = Eigen::Vector3d::UnitY();
  /// Mean of mean(u u^T)'s diagonal per body axis times 3: how much each axis is excited.
  Eigen::Vector3d axis_excitation = Eigen::Vector3d::Zero();
};

/// Coverage of the directions of `vectors` (zero vectors are skipped).
DirectionCoverage direction_coverage(std::span<const Eigen::Vector3d> vectors);

struct AccelFit {
  FitStatus status = FitStatus::invalid_input;
  /// U, upper triangular (a_cal in m/s^2).
  Eigen::Matrix3d matrix = Eigen::Matrix3d::Identity();
  /// b_a (m/s^2, raw frame).
  Eigen::Vector3d offset_mps2 = Eigen::Vector3d::Zero();
  /// Columns of C the data excited (x, y, z).
  std::array<bool, 3> columns_observed{true, true, true};
  /// RMS of |a_cal| / g - 1 (ellipsoid, planar) or of |a_cal - a_true| / g (against truth).
  double residual_rms = 0.0;
  /// Condition number of the normal equations / ellipsoid matrix used.
  double condition_number = 0.0;
};

/// Columns with axis excitation below this are unobserved (two-axis rig: y is exactly 0).
inline constexpr double kMinAxisExcitation = 0.02;

/// Ellipsoid route: needs gravity covering the sphere.
AccelFit fit_accel_ellipsoid(std::span<const Eigen::Vector3d> accel_raw_mps2,
                             double gravity_mps2 = kStandardGravity_mps2);

/// Against encoder truth (every sample must have truth, else invalid_input).
AccelFit fit_accel_against_truth(std::span<const Sample> samples, double gravity_mps2 = kStandardGravity_mps2);

/// Reference-free with one body axis unexcited (two-axis rig); degenerate_coverage if gravity
/// spans less than a plane.
AccelFit fit_accel_planar(std::span<const Eigen::Vector3d> accel_raw_mps2,
                          double gravity_mps2 = kStandardGravity_mps2);

}  // namespace compass::calib
