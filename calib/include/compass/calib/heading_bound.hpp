// Cramer-Rao lower bound on the level heading error of a calibration.
//
// In: the unit's true error model, the site, the calibration schedule (attitudes, each sampled
// samples_per_position times) and the Gaussian noise per axis of each sensor. Out: the smallest
// covariance any unbiased calibration from those samples can have, propagated to the heading
// error on a noise-free level sweep (`level_headings` headings, every 360/H deg from 0).
//
// Model (calibration-math.md, "Step 3"): with the attitudes known (encoder truth),
//   m_i = M body_R_ned_i m_ned(dip) + b + n_m,   a_i = C body_R_ned_i (0, 0, -g) + b_a + n_a,
// parameters theta = (M row-major, b, dip; the entries of the upper triangular C in the columns
// the schedule excites, b_a), noise n ~ N(0, sigma^2 I). The Fisher information is
// J^T J / sigma^2 per sensor (the two sensors share no parameter), its inverse the bound P.
// The heading error at level heading psi is, to first order, grad(psi)^T (theta_hat - theta),
// where grad is the derivative of the tilt-compensated heading of the calibration built from
// theta_hat (Q = M^-1, U = C^-1) at the true readings (central differences). Hence
//   sigma(psi)^2 = grad(psi)^T P grad(psi)          (bound on the error variance at psi),
//   rms_deg = sqrt(mean over psi of sigma(psi)^2)   (bound on the RMS level heading error),
// and for the figure the benchmarks print (peak |error| over the sweep, median over seeds) the
// peak of grad^T delta over the sweep with delta ~ N(0, P): `peak_draws` draws it.
// The field magnitude is taken as known: heading does not depend on the scale of M.
// A sensor with zero noise contributes no error (its block of P is zero).
// The reference-free methods know less (the attitudes are unknown), so the bound holds for
// them too; an unbiased estimator reaches it only asymptotically. Their own bound takes the
// attitudes as nuisance parameters (attitudes_unknown): three angles per sample, or two when
// the roll is known (roll_known: a two-axis table, where those methods rely on roll 0).
//
// Pure functions, thread-safe.
#pragma once

#include <random>
#include <span>
#include <vector>

#include <Eigen/Core>

#include "compass/calib/attitude.hpp"
#include "compass/calib/fit_status.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::calib {

struct HeadingBoundOptions {
  double mag_noise_sigma_uT = 0.0;       ///< per axis
  double accel_noise_sigma_mps2 = 0.0;   ///< per axis
  int samples_per_position = 1;
  int level_headings = 36;
  /// Reference-free: the attitudes are unknown (three nuisance angles per sample, removed by
  /// the Schur complement of the Fisher information), as for the ellipsoid and CIA methods.
  /// The two sensors then share information (the attitude), so P is no longer block diagonal.
  bool attitudes_unknown = false;
  /// With attitudes_unknown: the roll of every sample is known (the schedule's), so only its
  /// heading and pitch are nuisance angles. This is what a reference-free method knows on a
  /// two-axis table (roll 0 everywhere, gravity in the body x-z plane), and what the planar
  /// accelerometer route and cia-joint use there; the silent axis's row of C is then observed.
  bool roll_known = false;
};

struct HeadingBound {
  FitStatus status = FitStatus::invalid_input;
  /// Cramer-Rao bound of the parameters (order above; mag block first, then accel).
  Eigen::MatrixXd covariance;
  /// d heading (deg) / d parameter, one row per level heading.
  Eigen::MatrixXd heading_gradient;
  /// Bound on the standard deviation of the heading error at each level heading (deg).
  std::vector<double> sigma_deg;
  /// sqrt(mean sigma^2): bound on the RMS level heading error (deg).
  double rms_deg = 0.0;
  /// Contributions of the magnetometer and the accelerometer to rms_deg^2 (deg, as RMS).
  double mag_rms_deg = 0.0;
  double accel_rms_deg = 0.0;
  /// Parameters in each block.
  int mag_parameters = 0;
  int accel_parameters = 0;
};

HeadingBound level_heading_bound(const SensorErrorModel& model, const SiteField& site,
                                 std::span<const Attitude> schedule, const HeadingBoundOptions& options);

/// Peaks over the sweep, max_psi |grad(psi)^T delta|, of `draws` draws delta ~ N(0, P) (deg).
std::vector<double> peak_draws(const HeadingBound& bound, int draws, std::mt19937_64& rng);

}  // namespace compass::calib
