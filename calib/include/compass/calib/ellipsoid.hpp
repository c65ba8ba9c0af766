// Ellipsoid fit of 3-D points (raw magnetometer or accelerometer readings).
//
// Li, Q. and Griffiths, J. G., "Least squares ellipsoid specific fitting", GMP 2004: the quadric
// a x^2 + b y^2 + c z^2 + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z + d = 0 under the
// constraint 4J - I^2 = 1 (k = 4). The 10x10 scatter matrix S = D D^T is accumulated in one
// pass over the (centred and scaled) points, split into 6x6 / 6x4 / 4x4 blocks, and the
// eigenvector of the single positive eigenvalue of C1^-1 (S11 - S12 S22^-1 S21) is the solution.
// The result is expressed as (x - center)^T A (x - center) = 1 in the units of the input.
// Any G with G^T G = A maps the points onto the unit sphere: G = R * Q / |m| for the true
// calibration Q and an unknown rotation R (calibration-math.md, step 1).
//
// Pure functions, thread-safe; bad input gives a status, never NaN and never an exception.
#pragma once

#include <cstddef>
#include <span>

#include <Eigen/Core>

#include "compass/calib/fit_status.hpp"

namespace compass::calib {

struct EllipsoidFitOptions {
  /// Smallest / largest eigenvalue of the points' covariance below which the points are
  /// reported as degenerate_coverage (coplanar or collinear data). 1e-4 = thinner than 1 %.
  double min_thickness_ratio = 1e-4;
  /// RMS of |G (x - center)| - 1 above which the data are reported as not lying on an
  /// ellipsoid (not_positive_definite): the best ellipsoid does not describe them.
  double max_residual_rms = 0.1;
};

struct EllipsoidFit {
  FitStatus status = FitStatus::invalid_input;
  /// Centre of the ellipsoid = the offset b (input units).
  Eigen::Vector3d center = Eigen::Vector3d::Zero();
  /// Shape, normalised so that (x - center)^T A (x - center) = 1; symmetric positive definite.
  Eigen::Matrix3d A = Eigen::Matrix3d::Zero();
  /// Semi-axis lengths (input units), ascending; radii(i) belongs to axes.col(i).
  Eigen::Vector3d radii = Eigen::Vector3d::Zero();
  /// Unit principal axes (columns), orthonormal.
  Eigen::Matrix3d axes = Eigen::Matrix3d::Identity();
  /// Eigenvalues of A, ascending (= 1 / radii^2).
  Eigen::Vector3d eigenvalues = Eigen::Vector3d::Zero();
  /// RMS and peak of |G (x - center)| - 1 (dimensionless: fraction of the radius).
  double residual_rms = 0.0;
  double residual_max = 0.0;
  /// Largest / smallest eigenvalue of A (1 for a sphere).
  double condition_number = 0.0;
  /// Geometric mean radius (det A)^(-1/6) (input units).
  double mean_radius = 0.0;
  /// The raw quadric coefficients (a b c f g h p q r d) in input units, scaled to |v| = 1.
  Eigen::Matrix<double, 10, 1> quadric = Eigen::Matrix<double, 10, 1>::Zero();
  std::size_t count = 0;
};

/// Fits the ellipsoid. Status: too_few_samples (< 10 points), invalid_input (NaN/Inf),
/// degenerate_coverage (coplanar/collinear points), not_positive_definite (no ellipsoid fits).
EllipsoidFit fit_ellipsoid(std::span<const Eigen::Vector3d> points, const EllipsoidFitOptions& options = {});

/// Symmetric square root G = V diag(sqrt(lambda)) V^T of a symmetric positive definite A
/// (G^T G = A, G = G^T). Zero matrix if A is not positive definite.
Eigen::Matrix3d calibration_matrix_symmetric(const Eigen::Matrix3d& A);

/// Upper triangular G with positive diagonal and G^T G = A (transpose of the Cholesky factor
/// L of A = L L^T); unique. Zero matrix if A is not positive definite.
Eigen::Matrix3d calibration_matrix_cholesky(const Eigen::Matrix3d& A);

/// |G (x - center)| - 1 for each point.
void ellipsoid_residuals(const EllipsoidFit& fit, std::span<const Eigen::Vector3d> points, std::span<double> out);

}  // namespace compass::calib
