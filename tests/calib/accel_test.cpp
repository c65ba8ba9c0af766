#include "compass/calib/accel.hpp"

#include <cmath>
#include <random>

#include <Eigen/LU>
#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::accel_of;
using testing::simulate_samples;

TEST(AccelCalibration, EllipsoidRecoversUpperTriangularMatrixAndBiasOnThreeAxisData) {
  for (int seed = 0; seed < 150; ++seed) {
    std::mt19937_64 rng(seed);
    const SensorErrorModel model = random_error_model(rng);
    const auto samples = simulate_samples(model, SiteField{}, three_axis_schedule(), 1, nullptr);
    const AccelFit fit = fit_accel_ellipsoid(accel_of(samples));
    ASSERT_EQ(fit.status, FitStatus::ok) << "seed " << seed;
    EXPECT_LT((fit.matrix - model.true_accel_calibration()).norm(), 1e-9) << "seed " << seed;
    EXPECT_LT((fit.offset_mps2 - model.accel_bias_mps2).norm(), 1e-9) << "seed " << seed;
    EXPECT_EQ(fit.matrix(1, 0), 0.0);
    EXPECT_EQ(fit.matrix(2, 0), 0.0);
    EXPECT_EQ(fit.matrix(2, 1), 0.0);
    EXPECT_TRUE(fit.columns_observed[0] && fit.columns_observed[1] && fit.columns_observed[2]);
  }
}

TEST(AccelCalibration, AgainstTruthOnTwoAxisRigRecoversExcitedColumnsAndFillsTheOther) {
  for (int seed = 0; seed < 150; ++seed) {
    std::mt19937_64 rng(seed);
    const SensorErrorModel model = random_error_model(rng);
    const auto samples = simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr);
    const AccelFit fit = fit_accel_against_truth(samples);
    ASSERT_EQ(fit.status, FitStatus::ok) << "seed " << seed;
    EXPECT_TRUE(fit.columns_observed[0]);
    EXPECT_FALSE(fit.columns_observed[1]);
    EXPECT_TRUE(fit.columns_observed[2]);
    const Eigen::Matrix3d c = fit.matrix.inverse();
    const Eigen::Matrix3d& c_true = model.accel_matrix;
    // Excited columns x and z, and the bias, exactly; the y column is the mean diagonal scale.
    EXPECT_LT((c.col(0) - c_true.col(0)).norm(), 1e-9) << "seed " << seed;
    EXPECT_LT((c.col(2) - c_true.col(2)).norm(), 1e-9) << "seed " << seed;
    EXPECT_LT((fit.offset_mps2 - model.accel_bias_mps2).norm(), 1e-9);
    EXPECT_NEAR(c(1, 1), 0.5 * (c_true(0, 0) + c_true(2, 2)), 1e-9);
    EXPECT_NEAR(c(0, 1), 0.0, 1e-12);
    EXPECT_LT(fit.residual_rms, 1e-10);
  }
}

TEST(AccelCalibration, UnexcitedColumnFillDoesNotAmplifyNoise) {
  // The filled y scale is the mean of the observed ones, close to the real C_yy.
  std::mt19937_64 rng(17);
  ErrorModelBounds bounds;
  bounds.accel_noise_sigma_mps2 = 0.005;
  const SensorErrorModel model = random_error_model(rng, bounds);
  const auto samples = simulate_samples(model, SiteField{}, paper46_schedule(), 10, &rng);
  const AccelFit fit = fit_accel_against_truth(samples);
  ASSERT_EQ(fit.status, FitStatus::ok);
  const double filled = 1.0 / fit.matrix(1, 1);
  EXPECT_NEAR(filled, model.accel_matrix(1, 1), 0.03);
  EXPECT_LT((fit.offset_mps2 - model.accel_bias_mps2).norm(), 0.005);
}

TEST(AccelCalibration, PlanarRouteWithoutTruthMatchesTruthFitOnTwoAxisRig) {
  for (int seed = 0; seed < 100; ++seed) {
    std::mt19937_64 rng(500 + seed);
    const SensorErrorModel model = random_error_model(rng);
    const auto samples = simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr);
    const AccelFit planar = fit_accel_planar(accel_of(samples));
    ASSERT_EQ(planar.status, FitStatus::ok) << "seed " << seed;
    EXPECT_FALSE(planar.columns_observed[1]);
    const Eigen::Matrix3d c = planar.matrix.inverse();
    EXPECT_LT((c.col(0) - model.accel_matrix.col(0)).norm(), 1e-8) << "seed " << seed;
    EXPECT_LT((c.col(2) - model.accel_matrix.col(2)).norm(), 1e-8) << "seed " << seed;
    EXPECT_LT((planar.offset_mps2 - model.accel_bias_mps2).norm(), 1e-8) << "seed " << seed;
    EXPECT_NEAR(c(1, 1), 0.5 * (model.accel_matrix(0, 0) + model.accel_matrix(2, 2)), 1e-8);
  }
}

TEST(AccelCalibration, DegenerateInputsGiveStatusNotNaN) {
  std::mt19937_64 rng(2);
  const SensorErrorModel model = random_error_model(rng);
  // Level only: gravity along one axis.
  const auto level = simulate_samples(model, SiteField{}, level36_schedule(), 1, nullptr);
  EXPECT_EQ(fit_accel_against_truth(level).status, FitStatus::degenerate_coverage);
  EXPECT_EQ(fit_accel_planar(accel_of(level)).status, FitStatus::degenerate_coverage);
  EXPECT_NE(fit_accel_ellipsoid(accel_of(level)).status, FitStatus::ok);
  // Too few.
  const std::vector<Sample> few(level.begin(), level.begin() + 5);
  EXPECT_EQ(fit_accel_against_truth(few).status, FitStatus::too_few_samples);
  // Missing truth / NaN.
  auto no_truth = simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr);
  no_truth[4].truth.reset();
  EXPECT_EQ(fit_accel_against_truth(no_truth).status, FitStatus::invalid_input);
  auto nan = accel_of(simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr));
  nan[3].x() = std::nan("");
  EXPECT_EQ(fit_accel_planar(nan).status, FitStatus::invalid_input);
  EXPECT_EQ(fit_accel_ellipsoid(nan).status, FitStatus::invalid_input);
  const AccelFit bad = fit_accel_planar(nan);
  EXPECT_TRUE(bad.matrix.allFinite());
}

TEST(DirectionCoverage, DistinguishesTwoAxisFromThreeAxisGravity) {
  std::mt19937_64 rng(4);
  const SensorErrorModel model = random_error_model(rng);
  const auto two = direction_coverage(accel_of(simulate_samples(model, SiteField{}, paper46_schedule(), 1, nullptr)));
  const auto three =
      direction_coverage(accel_of(simulate_samples(model, SiteField{}, three_axis_schedule(), 1, nullptr)));
  EXPECT_LT(two.isotropy, 0.01);
  EXPECT_NEAR(std::abs(two.weakest_direction.y()), 1.0, 0.05);
  EXPECT_LT(two.axis_excitation.y(), kMinAxisExcitation);
  EXPECT_GT(three.isotropy, 0.5);
  EXPECT_GT(three.bin_fraction, two.bin_fraction);
  EXPECT_GE(three.bin_fraction, 0.6);
  const std::vector<Eigen::Vector3d> none;
  EXPECT_EQ(direction_coverage(none).bin_fraction, 0.0);
}

}  // namespace
}  // namespace compass::calib
