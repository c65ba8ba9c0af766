#include "compass/calib/heading_bound.hpp"

#include <cmath>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/accel.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/heading.hpp"
#include "compass/calib/reference_fit.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::simulate_samples;

SensorErrorModel model_for(int seed) {
  std::mt19937_64 rng(static_cast<std::uint64_t>(seed));
  return random_error_model(rng);
}

TEST(HeadingBound, ScalesWithTheNoiseAndTheSampleCount) {
  const SensorErrorModel model = model_for(1);
  const SiteField site;
  const auto schedule = paper46_schedule();
  HeadingBoundOptions o;
  o.mag_noise_sigma_uT = 0.1;
  o.accel_noise_sigma_mps2 = 0.02;
  const HeadingBound b1 = level_heading_bound(model, site, schedule, o);
  ASSERT_EQ(b1.status, FitStatus::ok);
  EXPECT_EQ(b1.mag_parameters, 13);
  EXPECT_EQ(b1.accel_parameters, 7);  // two-axis: the y column of C is not excited
  EXPECT_EQ(b1.sigma_deg.size(), 36u);
  o.mag_noise_sigma_uT = 0.2;
  o.accel_noise_sigma_mps2 = 0.04;
  const HeadingBound b2 = level_heading_bound(model, site, schedule, o);
  EXPECT_NEAR(b2.rms_deg, 2.0 * b1.rms_deg, 1e-9 * b1.rms_deg);
  o.samples_per_position = 4;
  const HeadingBound b3 = level_heading_bound(model, site, schedule, o);
  EXPECT_NEAR(b3.rms_deg, b1.rms_deg, 1e-9 * b1.rms_deg);
  // The two sensors add in quadrature.
  EXPECT_NEAR(b1.rms_deg * b1.rms_deg, b1.mag_rms_deg * b1.mag_rms_deg + b1.accel_rms_deg * b1.accel_rms_deg,
              1e-12);
  // A noise-free sensor contributes nothing.
  o = {};
  o.mag_noise_sigma_uT = 0.1;
  EXPECT_EQ(level_heading_bound(model, site, schedule, o).accel_rms_deg, 0.0);
  const HeadingBound three = level_heading_bound(model, site, three_axis_schedule(), o);
  EXPECT_EQ(three.accel_parameters, 9);
  // Without the attitudes the bound can only grow, and it still scales with the noise.
  HeadingBoundOptions f;
  f.mag_noise_sigma_uT = 0.1;
  f.accel_noise_sigma_mps2 = 0.02;
  f.attitudes_unknown = true;
  for (const auto& sch : {paper46_schedule(), three_axis_schedule()}) {
    HeadingBoundOptions k = f;
    k.attitudes_unknown = false;
    const HeadingBound known = level_heading_bound(model, site, sch, k);
    const HeadingBound unknown = level_heading_bound(model, site, sch, f);
    ASSERT_EQ(unknown.status, FitStatus::ok);
    EXPECT_GT(unknown.rms_deg, known.rms_deg);
    HeadingBoundOptions f2 = f;
    f2.mag_noise_sigma_uT *= 3.0;
    f2.accel_noise_sigma_mps2 *= 3.0;
    EXPECT_NEAR(level_heading_bound(model, site, sch, f2).rms_deg, 3.0 * unknown.rms_deg, 1e-9 * unknown.rms_deg);
  }
  // Level positions only: the magnetometer model is not identifiable.
  EXPECT_EQ(level_heading_bound(model, site, level36_schedule(), o).status, FitStatus::degenerate_coverage);
}

// Sub-problem with a perfect magnetometer: the accelerometer fit against truth is linear least
// squares, an efficient unbiased estimator, so its RMS level heading error meets the bound.
TEST(HeadingBound, TheLinearAccelerometerFitMeetsTheBound) {
  const SiteField site;
  const auto schedule = paper46_schedule();
  for (int seed : {2, 3}) {
    SensorErrorModel model = model_for(seed);
    model.accel_noise_sigma_mps2 = 0.02;
    HeadingBoundOptions o;
    o.accel_noise_sigma_mps2 = 0.02;
    const HeadingBound bound = level_heading_bound(model, site, schedule, o);
    ASSERT_EQ(bound.status, FitStatus::ok);
    std::mt19937_64 rng(static_cast<std::uint64_t>(seed) + 100);
    const auto verify = simulate_samples(model, site, level36_schedule(), 1, nullptr);
    double sum_sq = 0.0;
    const int runs = 400;
    for (int r = 0; r < runs; ++r) {
      const auto samples = simulate_samples(model, site, schedule, 1, &rng);
      const AccelFit fit = fit_accel_against_truth(samples);
      ASSERT_EQ(fit.status, FitStatus::ok);
      MagCalibration mag{model.true_mag_calibration(), model.mag_offset_uT};
      AccelCalibration accel{fit.matrix, fit.offset_mps2, fit.columns_observed};
      const HeadingErrorStats stats = heading_error_stats(mag, accel, verify, 0.0);
      sum_sq += stats.rms_deg * stats.rms_deg;
    }
    const double achieved = std::sqrt(sum_sq / runs);
    EXPECT_NEAR(achieved / bound.rms_deg, 1.0, 0.1) << "seed " << seed << ": bound " << bound.rms_deg << " achieved "
                                                    << achieved;
  }
}

// Sub-problem with a perfect accelerometer: the magnetometer reference fit is the maximum-
// likelihood estimate, efficient at this sample size to within the Monte-Carlo spread.
TEST(HeadingBound, TheMaximumLikelihoodReferenceFitMeetsTheBound) {
  const SiteField site;
  const auto schedule = paper46_schedule();
  SensorErrorModel model = model_for(4);
  model.mag_noise_sigma_rel = 0.004;
  HeadingBoundOptions o;
  o.mag_noise_sigma_uT = 0.004 * site.magnitude_uT;
  const HeadingBound bound = level_heading_bound(model, site, schedule, o);
  ASSERT_EQ(bound.status, FitStatus::ok);
  std::mt19937_64 rng(7);
  const auto verify = simulate_samples(model, site, level36_schedule(), 1, nullptr);
  ReferenceFitOptions ro;
  ro.robust = RobustLoss::none;
  ro.field_magnitude_uT = site.magnitude_uT;
  double sum_sq = 0.0;
  const int runs = 400;
  for (int r = 0; r < runs; ++r) {
    const auto samples = simulate_samples(model, site, schedule, 2, &rng);
    const ReferenceFitResult fit = fit_reference(samples, ro);
    ASSERT_EQ(fit.status, FitStatus::ok);
    MagCalibration mag{fit.Q, fit.offset_uT};
    AccelCalibration accel{model.true_accel_calibration(), model.accel_bias_mps2, {true, true, true}};
    sum_sq += std::pow(heading_error_stats(mag, accel, verify, 0.0).rms_deg, 2);
  }
  HeadingBoundOptions o2 = o;
  o2.samples_per_position = 2;
  const double b = level_heading_bound(model, site, schedule, o2).rms_deg;
  const double achieved = std::sqrt(sum_sq / runs);
  EXPECT_NEAR(achieved / b, 1.0, 0.1) << "bound " << b << " achieved " << achieved;
}

TEST(HeadingBound, PeakDrawsFollowTheCovariance) {
  const SensorErrorModel model = model_for(5);
  HeadingBoundOptions o;
  o.mag_noise_sigma_uT = 0.1;
  o.accel_noise_sigma_mps2 = 0.02;
  const HeadingBound b = level_heading_bound(model, SiteField{}, paper46_schedule(), o);
  std::mt19937_64 rng(1);
  const std::vector<double> peaks = peak_draws(b, 2000, rng);
  ASSERT_EQ(peaks.size(), 2000u);
  double largest_sigma = 0.0;
  for (double s : b.sigma_deg) largest_sigma = std::max(largest_sigma, s);
  // The peak over the sweep is at least the error at its worst heading, and a 36-point
  // Gaussian process stays within a few of its largest sigmas.
  const double med = testing::median(peaks);
  EXPECT_GT(med, 0.6745 * largest_sigma);
  EXPECT_LT(med, 4.0 * largest_sigma);
  EXPECT_TRUE(peak_draws(HeadingBound{}, 10, rng).empty());
}

}  // namespace
}  // namespace compass::calib
