#include "compass/calib/ellipsoid.hpp"

#include <cmath>
#include <limits>
#include <random>

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::mag_of;
using testing::simulate_samples;

// True ellipsoid of a model: A = Q^T Q / |m|^2, centre b.
Eigen::Matrix3d true_shape(const SensorErrorModel& model, const SiteField& site) {
  const Eigen::Matrix3d q = model.true_mag_calibration();
  return q.transpose() * q / (site.magnitude_uT * site.magnitude_uT);
}

TEST(EllipsoidFit, RecoversHardIronOffsetAndShapeOfRandomModelsNoiseFree) {
  for (int seed = 0; seed < 200; ++seed) {
    std::mt19937_64 rng(seed);
    const SensorErrorModel model = random_error_model(rng);
    const SiteField site{40.0 + seed % 20, -70.0 + seed % 140};
    const auto samples = simulate_samples(model, site, paper46_schedule(), 1, nullptr);
    const EllipsoidFit fit = fit_ellipsoid(mag_of(samples));
    ASSERT_EQ(fit.status, FitStatus::ok) << "seed " << seed;
    EXPECT_LT((fit.center - model.mag_offset_uT).norm(), 1e-7) << "seed " << seed;
    const Eigen::Matrix3d a = true_shape(model, site);
    EXPECT_LT((fit.A - a).norm() / a.norm(), 1e-9) << "seed " << seed;
    EXPECT_LT(fit.residual_rms, 1e-9);
  }
}

TEST(EllipsoidFit, RecoversOffsetWithinNoiseLevel) {
  std::vector<double> errors;
  for (int seed = 0; seed < 100; ++seed) {
    std::mt19937_64 rng(1000 + seed);
    ErrorModelBounds bounds;
    bounds.mag_noise_sigma_rel = 0.002;
    const SensorErrorModel model = random_error_model(rng, bounds);
    const SiteField site;
    const auto samples = simulate_samples(model, site, paper46_schedule(), 10, &rng);
    const EllipsoidFit fit = fit_ellipsoid(mag_of(samples));
    ASSERT_EQ(fit.status, FitStatus::ok);
    errors.push_back((fit.center - model.mag_offset_uT).norm());
    EXPECT_LT(errors.back(), 0.3) << "seed " << seed;
    EXPECT_NEAR(fit.residual_rms, 0.002, 0.001);
  }
  // Noise 0.1 uT per axis over 460 samples: the centre is good to a few hundredths of a uT.
  EXPECT_LT(testing::median(errors), 0.06);
}

TEST(EllipsoidFit, CalibrationMatrixMapsDataOntoUnitSphere) {
  std::mt19937_64 rng(7);
  const SensorErrorModel model = random_error_model(rng);
  const auto samples = simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr);
  const auto points = mag_of(samples);
  const EllipsoidFit fit = fit_ellipsoid(points);
  ASSERT_EQ(fit.status, FitStatus::ok);
  for (const Eigen::Matrix3d& g : {calibration_matrix_symmetric(fit.A), calibration_matrix_cholesky(fit.A)}) {
    EXPECT_LT((g.transpose() * g - fit.A).norm(), 1e-12 * fit.A.norm());
    for (const auto& p : points) EXPECT_NEAR((g * (p - fit.center)).norm(), 1.0, 1e-9);
  }
}

TEST(EllipsoidFit, SymmetricAndCholeskyRootsDifferByARotation) {
  for (int seed = 0; seed < 50; ++seed) {
    std::mt19937_64 rng(seed);
    const SensorErrorModel model = random_error_model(rng);
    const Eigen::Matrix3d a = true_shape(model, SiteField{});
    const Eigen::Matrix3d gs = calibration_matrix_symmetric(a);
    const Eigen::Matrix3d gc = calibration_matrix_cholesky(a);
    EXPECT_LT((gs - gs.transpose()).norm(), 1e-15 * gs.norm() * 10);
    EXPECT_LT(gc.triangularView<Eigen::StrictlyLower>().toDenseMatrix().norm(), 1e-18);
    EXPECT_GT(gc.diagonal().minCoeff(), 0.0);
    const Eigen::Matrix3d r = gc * gs.inverse();
    EXPECT_LT((r.transpose() * r - Eigen::Matrix3d::Identity()).norm(), 1e-12);
    EXPECT_NEAR(r.determinant(), 1.0, 1e-12);
    // And the true calibration is a rotation of either: Q / |m| = R G.
    const Eigen::Matrix3d rq = model.true_mag_calibration() / SiteField{}.magnitude_uT * gs.inverse();
    EXPECT_LT((rq.transpose() * rq - Eigen::Matrix3d::Identity()).norm(), 1e-12);
  }
}

TEST(EllipsoidFit, ReportsRadiiAxesAndConditionNumber) {
  // Axis-aligned ellipsoid with radii 20, 30, 40 centred at (1, -2, 3).
  std::vector<Eigen::Vector3d> points;
  for (const auto& att : paper46_schedule()) {
    const Eigen::Vector3d u = body_R_ned(att) * Eigen::Vector3d(0.6, 0.0, 0.8);
    points.emplace_back(1.0 + 40.0 * u.x(), -2.0 + 30.0 * u.y(), 3.0 + 20.0 * u.z());
  }
  const EllipsoidFit fit = fit_ellipsoid(points);
  ASSERT_EQ(fit.status, FitStatus::ok);
  EXPECT_NEAR(fit.radii(0), 20.0, 1e-8);
  EXPECT_NEAR(fit.radii(1), 30.0, 1e-8);
  EXPECT_NEAR(fit.radii(2), 40.0, 1e-8);
  EXPECT_NEAR(std::abs(fit.axes.col(0).z()), 1.0, 1e-9);
  EXPECT_NEAR(std::abs(fit.axes.col(2).x()), 1.0, 1e-9);
  EXPECT_NEAR(fit.condition_number, 4.0, 1e-8);
  EXPECT_NEAR(fit.mean_radius, std::cbrt(20.0 * 30.0 * 40.0), 1e-8);
  EXPECT_NEAR(fit.quadric.norm(), 1.0, 1e-12);
  EXPECT_EQ(fit.count, points.size());
}

TEST(EllipsoidFit, TooFewPointsGiveTooFewSamples) {
  std::vector<Eigen::Vector3d> points;
  for (int i = 0; i < 9; ++i) points.emplace_back(std::cos(i), std::sin(i), 0.1 * i);
  const EllipsoidFit fit = fit_ellipsoid(points);
  EXPECT_EQ(fit.status, FitStatus::too_few_samples);
  EXPECT_TRUE(fit.A.allFinite());
  EXPECT_EQ(fit_ellipsoid({}).status, FitStatus::too_few_samples);
}

TEST(EllipsoidFit, CoplanarPointsGiveDegenerateCoverage) {
  // A level sweep: the field traces a circle (coplanar), with and without noise.
  std::mt19937_64 rng(3);
  ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.001;
  const SensorErrorModel model = random_error_model(rng, bounds);
  for (std::mt19937_64* noise : {static_cast<std::mt19937_64*>(nullptr), &rng}) {
    const auto samples = simulate_samples(model, SiteField{}, level36_schedule(), 2, noise);
    const EllipsoidFit fit = fit_ellipsoid(mag_of(samples));
    EXPECT_EQ(fit.status, FitStatus::degenerate_coverage);
    EXPECT_TRUE(fit.A.allFinite());
    EXPECT_TRUE(fit.center.allFinite());
  }
}

TEST(EllipsoidFit, CollinearAndRepeatedPointsGiveDegenerateCoverage) {
  std::vector<Eigen::Vector3d> line;
  for (int i = 0; i < 30; ++i) line.emplace_back(i, 2.0 * i, -i);
  EXPECT_EQ(fit_ellipsoid(line).status, FitStatus::degenerate_coverage);
  const std::vector<Eigen::Vector3d> same(30, Eigen::Vector3d(1.0, 2.0, 3.0));
  EXPECT_EQ(fit_ellipsoid(same).status, FitStatus::degenerate_coverage);
}

TEST(EllipsoidFit, HyperboloidIsNotAnEllipsoid) {
  // x^2 + y^2 - z^2 = 1: one-sheet hyperboloid.
  std::vector<Eigen::Vector3d> points;
  for (int i = 0; i < 24; ++i) {
    for (const double z : {-1.5, -0.7, 0.0, 0.6, 1.4}) {
      const double r = std::sqrt(1.0 + z * z);
      const double t = i * 2.0 * 3.141592653589793 / 24.0;
      points.emplace_back(r * std::cos(t), r * std::sin(t), z);
    }
  }
  const EllipsoidFit fit = fit_ellipsoid(points);
  EXPECT_EQ(fit.status, FitStatus::not_positive_definite);
  EXPECT_TRUE(fit.A.allFinite());
}

TEST(EllipsoidFit, NonFiniteInputGivesInvalidInput) {
  std::mt19937_64 rng(5);
  const SensorErrorModel model = random_error_model(rng);
  auto points = mag_of(simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr));
  points[17].y() = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(fit_ellipsoid(points).status, FitStatus::invalid_input);
  points[17].y() = std::numeric_limits<double>::infinity();
  EXPECT_EQ(fit_ellipsoid(points).status, FitStatus::invalid_input);
}

TEST(EllipsoidFit, CalibrationMatricesOfIndefiniteMatrixAreZero) {
  const Eigen::Matrix3d indefinite = Eigen::Vector3d(1.0, -1.0, 2.0).asDiagonal();
  EXPECT_TRUE(calibration_matrix_symmetric(indefinite).isZero());
  EXPECT_TRUE(calibration_matrix_cholesky(indefinite).isZero());
  Eigen::Matrix3d nan_matrix = Eigen::Matrix3d::Identity();
  nan_matrix(0, 1) = std::numeric_limits<double>::quiet_NaN();
  EXPECT_TRUE(calibration_matrix_symmetric(nan_matrix).isZero());
}

TEST(EllipsoidFit, LargeOffsetsRelativeToRadiusStayAccurate) {
  // 45 uT field with a 400 uT offset: the centring and scaling keep the fit well conditioned.
  std::mt19937_64 rng(11);
  ErrorModelBounds bounds;
  bounds.hard_iron_uT = 0.0;
  SensorErrorModel model = random_error_model(rng, bounds);
  model.mag_offset_uT = Eigen::Vector3d(400.0, -350.0, 250.0);
  const auto samples = simulate_samples(model, SiteField{45.0, 65.0}, paper46_schedule(), 1, nullptr);
  const EllipsoidFit fit = fit_ellipsoid(mag_of(samples));
  ASSERT_EQ(fit.status, FitStatus::ok);
  EXPECT_LT((fit.center - model.mag_offset_uT).norm(), 1e-6);
}

TEST(EllipsoidFit, ResidualsAreDistanceFromUnitSphere) {
  std::mt19937_64 rng(13);
  const SensorErrorModel model = random_error_model(rng);
  auto points = mag_of(simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr));
  const EllipsoidFit fit = fit_ellipsoid(points);
  ASSERT_EQ(fit.status, FitStatus::ok);
  points.push_back(fit.center + 1.1 * (points[3] - fit.center));
  std::vector<double> r(points.size());
  ellipsoid_residuals(fit, points, r);
  EXPECT_NEAR(r[3], 0.0, 1e-9);
  EXPECT_NEAR(r.back(), 0.1, 1e-9);
}

}  // namespace
}  // namespace compass::calib
