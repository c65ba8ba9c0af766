// Forward sensor model: composes the error model and simulates raw readings (sensor_model.hpp).
#include "compass/calib/sensor_model.hpp"

#include <cmath>
#include <numbers>

#include <Eigen/Geometry>
#include <Eigen/LU>

namespace compass::calib {

namespace {
constexpr double kRadPerDeg = std::numbers::pi / 180.0;

double uniform(std::mt19937_64& rng, double bound) {
  return std::uniform_real_distribution<double>(-bound, bound)(rng);
}

Eigen::Vector3d gaussian3(std::mt19937_64& rng, double sigma) {
  std::normal_distribution<double> normal(0.0, sigma);
  return {normal(rng), normal(rng), normal(rng)};
}
}  // namespace

Eigen::Vector3d SiteField::ned_uT() const {
  const double dip = dip_deg * kRadPerDeg;
  return magnitude_uT * Eigen::Vector3d(std::cos(dip), 0.0, std::sin(dip));
}

Eigen::Vector3d SiteField::specific_force_ned_mps2() const { return {0.0, 0.0, -gravity_mps2}; }

Eigen::Matrix3d MagErrorFactors::matrix() const { return scale * non_orthogonality * misalignment * soft_iron; }

Eigen::Vector3d MagErrorFactors::offset_uT() const {
  return scale * non_orthogonality * misalignment * hard_iron_uT + zero_offset_uT;
}

Eigen::Matrix3d SensorErrorModel::true_mag_calibration() const { return mag_matrix.inverse(); }

Eigen::Matrix3d SensorErrorModel::true_accel_calibration() const {
  Eigen::Matrix3d u = accel_matrix.inverse();
  u.triangularView<Eigen::StrictlyLower>().setZero();
  return u;
}

Eigen::Vector3d SensorErrorModel::mag_offset_at_uT(double temperature_c) const {
  return mag_offset_uT + mag_offset_drift_uT_per_degC * (temperature_c - reference_temperature_c);
}

SensorErrorModel make_error_model(const MagErrorFactors& mag_factors, const Eigen::Matrix3d& accel_matrix,
                                  const Eigen::Vector3d& accel_bias_mps2) {
  SensorErrorModel model;
  model.mag_factors = mag_factors;
  model.mag_matrix = mag_factors.matrix();
  model.mag_offset_uT = mag_factors.offset_uT();
  model.accel_matrix = accel_matrix;
  model.accel_bias_mps2 = accel_bias_mps2;
  return model;
}

RawReading simulate_reading(const SensorErrorModel& model, const SiteField& site, const Attitude& truth,
                            std::mt19937_64* rng, double temperature_c) {
  const Eigen::Matrix3d r = body_R_ned(truth);
  RawReading reading;
  reading.mag_uT = model.mag_matrix * (r * site.ned_uT()) + model.mag_offset_at_uT(temperature_c);
  reading.accel_mps2 = model.accel_matrix * (r * site.specific_force_ned_mps2()) + model.accel_bias_mps2;
  if (rng != nullptr) {
    if (model.mag_noise_sigma_rel > 0.0) {
      reading.mag_uT += gaussian3(*rng, model.mag_noise_sigma_rel * site.magnitude_uT);
    }
    if (model.accel_noise_sigma_mps2 > 0.0) reading.accel_mps2 += gaussian3(*rng, model.accel_noise_sigma_mps2);
  }
  return reading;
}

SensorErrorModel random_error_model(std::mt19937_64& rng, const ErrorModelBounds& bounds) {
  MagErrorFactors f;
  f.scale = Eigen::Vector3d(1.0 + uniform(rng, bounds.mag_scale_error), 1.0 + uniform(rng, bounds.mag_scale_error),
                            1.0 + uniform(rng, bounds.mag_scale_error))
                .asDiagonal();
  // Knor: axis k expressed in an orthogonal frame, lower triangular with small angles.
  const double no = bounds.mag_non_orthogonality_deg * kRadPerDeg;
  f.non_orthogonality = Eigen::Matrix3d::Identity();
  f.non_orthogonality(1, 0) = std::sin(uniform(rng, no));
  f.non_orthogonality(2, 0) = std::sin(uniform(rng, no));
  f.non_orthogonality(2, 1) = std::sin(uniform(rng, no));
  const double mis = bounds.mag_misalignment_deg * kRadPerDeg;
  f.misalignment = (Eigen::AngleAxisd(uniform(rng, mis), Eigen::Vector3d::UnitZ()) *
                    Eigen::AngleAxisd(uniform(rng, mis), Eigen::Vector3d::UnitY()) *
                    Eigen::AngleAxisd(uniform(rng, mis), Eigen::Vector3d::UnitX()))
                       .toRotationMatrix();
  f.soft_iron = Eigen::Matrix3d::Identity();
  for (int i = 0; i < 3; ++i) f.soft_iron(i, i) += uniform(rng, bounds.soft_iron_diagonal);
  for (int i = 0; i < 3; ++i) {
    for (int j = i + 1; j < 3; ++j) {
      f.soft_iron(i, j) = uniform(rng, bounds.soft_iron_off_diagonal);
      f.soft_iron(j, i) = f.soft_iron(i, j);
    }
  }
  for (int i = 0; i < 3; ++i) {
    f.hard_iron_uT(i) = uniform(rng, bounds.hard_iron_uT);
    f.zero_offset_uT(i) = uniform(rng, bounds.zero_offset_uT);
  }
  Eigen::Matrix3d c = Eigen::Matrix3d::Identity();
  for (int i = 0; i < 3; ++i) c(i, i) += uniform(rng, bounds.accel_scale_error);
  c(0, 1) = uniform(rng, bounds.accel_non_orthogonality);
  c(0, 2) = uniform(rng, bounds.accel_non_orthogonality);
  c(1, 2) = uniform(rng, bounds.accel_non_orthogonality);
  Eigen::Vector3d bias;
  for (int i = 0; i < 3; ++i) bias(i) = uniform(rng, bounds.accel_bias_mps2);
  SensorErrorModel model = make_error_model(f, c, bias);
  model.mag_noise_sigma_rel = bounds.mag_noise_sigma_rel;
  model.accel_noise_sigma_mps2 = bounds.accel_noise_sigma_mps2;
  return model;
}

}  // namespace compass::calib
