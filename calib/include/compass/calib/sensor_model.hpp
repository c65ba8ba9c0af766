// Forward model of the unit under test: true field and gravity in, raw readings out.
//
// Used by the tests, the benchmarks and the simulated compass. Magnetometer (calibration-math.md,
// "Error model"): m_raw = M * m_body + b + noise with M = Ks * Knor * Tmb * Cs (scale factors,
// non-orthogonality, misalignment rotation, soft iron) and b = Ks Knor Tmb h_p + h_0.
// Accelerometer: a_raw = C * a_body + b_a + noise with C upper triangular, a_body the specific
// force body_R_ned * (0, 0, -g). The exact calibration of a model is Q = M^-1, b for the
// magnetometer and U = C^-1, b_a for the accelerometer. Units: uT, m/s^2, degrees, degC.
#pragma once

#include <random>

#include <Eigen/Core>

#include "compass/calib/attitude.hpp"

namespace compass::calib {

/// Standard gravity (m/s^2); the default local gravity everywhere in the project.
inline constexpr double kStandardGravity_mps2 = 9.80665;

/// The earth field at the site: magnitude and dip (inclination, positive = pointing down).
struct SiteField {
  double magnitude_uT = 50.0;
  double dip_deg = 60.0;
  double gravity_mps2 = kStandardGravity_mps2;
  /// Field in NED, magnetic north: F * (cos dip, 0, sin dip).
  Eigen::Vector3d ned_uT() const;
  /// Specific force of a body at rest in NED: (0, 0, -g).
  Eigen::Vector3d specific_force_ned_mps2() const;
};

/// The factors of the magnetometer matrix M = scale * non_orthogonality * misalignment * soft_iron.
struct MagErrorFactors {
  Eigen::Matrix3d scale = Eigen::Matrix3d::Identity();              ///< Ks, diagonal
  Eigen::Matrix3d non_orthogonality = Eigen::Matrix3d::Identity();  ///< Knor, lower triangular, unit diagonal
  Eigen::Matrix3d misalignment = Eigen::Matrix3d::Identity();       ///< Tmb, rotation (sensor <- body)
  Eigen::Matrix3d soft_iron = Eigen::Matrix3d::Identity();          ///< Cs, symmetric positive definite
  Eigen::Vector3d hard_iron_uT = Eigen::Vector3d::Zero();           ///< h_p, body frame
  Eigen::Vector3d zero_offset_uT = Eigen::Vector3d::Zero();         ///< h_0, sensor frame
  /// Ks * Knor * Tmb * Cs.
  Eigen::Matrix3d matrix() const;
  /// Ks Knor Tmb h_p + h_0.
  Eigen::Vector3d offset_uT() const;
};

struct SensorErrorModel {
  MagErrorFactors mag_factors;
  /// M (= mag_factors.matrix() for a model built from factors).
  Eigen::Matrix3d mag_matrix = Eigen::Matrix3d::Identity();
  /// b at reference_temperature_c (uT).
  Eigen::Vector3d mag_offset_uT = Eigen::Vector3d::Zero();
  /// Drift of b with temperature (uT/degC): b(T) = b + drift * (T - reference_temperature_c).
  Eigen::Vector3d mag_offset_drift_uT_per_degC = Eigen::Vector3d::Zero();
  double reference_temperature_c = 25.0;
  /// Per-axis Gaussian noise sigma relative to the field magnitude (0.002 = 0.2 % of |m|).
  double mag_noise_sigma_rel = 0.0;

  /// C, upper triangular (scale factors on the diagonal, non-orthogonality above it).
  Eigen::Matrix3d accel_matrix = Eigen::Matrix3d::Identity();
  Eigen::Vector3d accel_bias_mps2 = Eigen::Vector3d::Zero();
  /// Per-axis Gaussian noise sigma (m/s^2).
  double accel_noise_sigma_mps2 = 0.0;

  /// Exact magnetometer calibration Q = M^-1.
  Eigen::Matrix3d true_mag_calibration() const;
  /// Exact accelerometer calibration U = C^-1 (upper triangular).
  Eigen::Matrix3d true_accel_calibration() const;
  /// Magnetometer offset at a temperature.
  Eigen::Vector3d mag_offset_at_uT(double temperature_c) const;
};

/// A model with the given factors (mag_matrix and mag_offset_uT composed from them).
SensorErrorModel make_error_model(const MagErrorFactors& mag_factors, const Eigen::Matrix3d& accel_matrix,
                                  const Eigen::Vector3d& accel_bias_mps2);

struct RawReading {
  Eigen::Vector3d mag_uT = Eigen::Vector3d::Zero();
  Eigen::Vector3d accel_mps2 = Eigen::Vector3d::Zero();
};

/// Raw readings of the unit at attitude `truth` (heading relative to magnetic north).
/// rng == nullptr gives noise-free readings.
RawReading simulate_reading(const SensorErrorModel& model, const SiteField& site, const Attitude& truth,
                            std::mt19937_64* rng, double temperature_c = 25.0);

/// Bounds of random_error_model: every parameter is drawn uniformly within +- its bound.
struct ErrorModelBounds {
  double mag_scale_error = 0.03;             ///< Ks diagonal in [1 - x, 1 + x]
  double mag_non_orthogonality_deg = 0.5;    ///< Knor off-diagonal angles
  double mag_misalignment_deg = 1.0;         ///< Tmb: rotation about each axis
  double soft_iron_diagonal = 0.03;          ///< Cs diagonal in [1 - x, 1 + x]
  double soft_iron_off_diagonal = 0.03;      ///< Cs off-diagonal (symmetric)
  double hard_iron_uT = 30.0;                ///< h_p per axis
  double zero_offset_uT = 5.0;               ///< h_0 per axis
  double accel_scale_error = 0.02;           ///< C diagonal in [1 - x, 1 + x]
  double accel_non_orthogonality = 0.015;    ///< C above the diagonal
  double accel_bias_mps2 = 0.1;              ///< b_a per axis
  double mag_noise_sigma_rel = 0.0;          ///< copied into the model
  double accel_noise_sigma_mps2 = 0.0;       ///< copied into the model
};

SensorErrorModel random_error_model(std::mt19937_64& rng, const ErrorModelBounds& bounds = {});

}  // namespace compass::calib
