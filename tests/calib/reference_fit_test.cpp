// Reference fit against encoder truth: recovery of M, b and dip over random error models,
// covariance and predicted heading sigma against the spread over seeds, field-magnitude
// convention, north offset, outliers, degenerate inputs.
#include "compass/calib/reference_fit.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <random>
#include <vector>

#include <Eigen/LU>
#include <gtest/gtest.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::calib {
namespace {

constexpr double kDegPerRad = 180.0 / std::numbers::pi;

struct Rig {
  SensorErrorModel model;
  SiteField site;
  std::vector<Sample> samples;
};

// Samples of a random unit on `schedule`; `north_offset_deg` is the magnetic heading of the
// encoder zero: the table physically points at encoder + offset, the sample records the encoder.
Rig make_rig(const std::vector<Attitude>& schedule, std::uint64_t seed, double sigma_rel,
             double north_offset_deg = 0.0) {
  Rig rig;
  std::mt19937_64 rng(seed);
  ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = sigma_rel;
  rig.model = random_error_model(rng, bounds);
  std::uniform_real_distribution<double> dip(20.0, 75.0);
  std::uniform_real_distribution<double> field(25.0, 65.0);
  rig.site.dip_deg = dip(rng);
  rig.site.magnitude_uT = field(rng);
  int index = 0;
  for (const Attitude& encoder : schedule) {
    Attitude physical = encoder;
    physical.heading_deg += north_offset_deg;
    const RawReading r = simulate_reading(rig.model, rig.site, physical, sigma_rel > 0.0 ? &rng : nullptr);
    rig.samples.push_back(Sample{r.mag_uT, r.accel_mps2, encoder, index++});
  }
  return rig;
}

// Level heading error (deg) of a magnetometer calibration with a perfect accelerometer.
double level_heading_error_deg(const ReferenceFitResult& fit, const Rig& rig, double heading_deg) {
  const Attitude level{heading_deg, 0.0, 0.0};
  const Eigen::Vector3d raw = rig.model.mag_matrix * (body_R_ned(level) * rig.site.ned_uT()) + rig.model.mag_offset_uT;
  const Eigen::Vector3d cal = fit.Q * (raw - fit.offset_uT);
  return wrap_deg_180(std::atan2(-cal.y(), cal.x()) * kDegPerRad - heading_deg);
}

double peak_level_error_deg(const ReferenceFitResult& fit, const Rig& rig) {
  double peak = 0.0;
  for (int k = 0; k < 36; ++k) peak = std::max(peak, std::abs(level_heading_error_deg(fit, rig, 10.0 * k)));
  return peak;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

ReferenceFitOptions known_field(const Rig& rig) {
  ReferenceFitOptions options;
  options.field_magnitude_uT = rig.site.magnitude_uT;
  return options;
}

constexpr int kSeeds = 150;

TEST(ReferenceFit, ExactOnNoiseFreeData) {
  const Rig rig = make_rig(paper46_schedule(), 1, 0.0);
  const ReferenceFitResult fit = fit_reference(rig.samples, known_field(rig));
  ASSERT_EQ(fit.status, FitStatus::ok);
  EXPECT_LT((fit.M - rig.model.mag_matrix).cwiseAbs().maxCoeff(), 1e-9);
  EXPECT_LT((fit.offset_uT - rig.model.mag_offset_uT).cwiseAbs().maxCoeff(), 1e-7);
  EXPECT_NEAR(fit.dip_deg, rig.site.dip_deg, 1e-8);
  EXPECT_NEAR(fit.field_magnitude_uT, rig.site.magnitude_uT, 1e-12);
  EXPECT_LT(fit.residual_rms_uT, 1e-8);
  EXPECT_LT(peak_level_error_deg(fit, rig), 1e-7);
}

TEST(ReferenceFit, RecoversModelOverRandomSeeds) {
  std::vector<double> peaks;
  Eigen::Vector3d z_offset_sq = Eigen::Vector3d::Zero();
  double z_dip_sq = 0.0;
  double z_m_sq = 0.0;
  for (int seed = 0; seed < kSeeds; ++seed) {
    const Rig rig = make_rig(paper46_schedule(), 100 + seed, 0.002);
    const ReferenceFitResult fit = fit_reference(rig.samples, known_field(rig));
    ASSERT_EQ(fit.status, FitStatus::ok) << "seed " << seed;
    ASSERT_EQ(fit.covariance.rows(), 13);
    const double noise_uT = 0.002 * rig.site.magnitude_uT;
    EXPECT_NEAR(fit.noise_sigma_uT, noise_uT, 0.35 * noise_uT);
    EXPECT_LT((fit.M - rig.model.mag_matrix).cwiseAbs().maxCoeff(), 0.01);
    EXPECT_LT((fit.offset_uT - rig.model.mag_offset_uT).cwiseAbs().maxCoeff(), 0.5);
    EXPECT_NEAR(fit.dip_deg, rig.site.dip_deg, 0.3);
    // Normalised errors for the covariance check.
    for (int k = 0; k < 3; ++k) {
      const double z = (fit.offset_uT(k) - rig.model.mag_offset_uT(k)) / fit.offset_sigma_uT(k);
      z_offset_sq(k) += z * z;
    }
    const double zd = (fit.dip_deg - rig.site.dip_deg) / fit.dip_sigma_deg;
    z_dip_sq += zd * zd;
    const double zm = (fit.M(0, 1) - rig.model.mag_matrix(0, 1)) / std::sqrt(fit.covariance(1, 1));
    z_m_sq += zm * zm;
    peaks.push_back(peak_level_error_deg(fit, rig));
  }
  // The reported covariance matches the spread over seeds (RMS z-score near 1).
  for (int k = 0; k < 3; ++k) {
    const double rms_z = std::sqrt(z_offset_sq(k) / kSeeds);
    EXPECT_GT(rms_z, 0.7) << "offset axis " << k;
    EXPECT_LT(rms_z, 1.4) << "offset axis " << k;
  }
  EXPECT_GT(std::sqrt(z_dip_sq / kSeeds), 0.7);
  EXPECT_LT(std::sqrt(z_dip_sq / kSeeds), 1.4);
  EXPECT_GT(std::sqrt(z_m_sq / kSeeds), 0.7);
  EXPECT_LT(std::sqrt(z_m_sq / kSeeds), 1.4);
  // Magnetometer-only peak level heading error: measured median ~0.07 deg.
  EXPECT_LT(median(peaks), 0.12);
}

TEST(ReferenceFit, PredictedHeadingSigmaMatchesObservedErrors) {
  // Same unit, fresh noise each seed: the RMS heading error over seeds at level equals the
  // propagated covariance.
  double sum_sq = 0.0;
  double predicted_sq = 0.0;
  int count = 0;
  for (int seed = 0; seed < kSeeds; ++seed) {
    Rig rig = make_rig(paper46_schedule(), 7, 0.0);
    std::mt19937_64 rng(5000 + seed);
    std::normal_distribution<double> noise(0.0, 0.003 * rig.site.magnitude_uT);
    for (auto& s : rig.samples) s.mag_raw_uT += Eigen::Vector3d(noise(rng), noise(rng), noise(rng));
    const ReferenceFitResult fit = fit_reference(rig.samples, known_field(rig));
    ASSERT_EQ(fit.status, FitStatus::ok);
    for (int k = 0; k < 36; ++k) {
      const double e = level_heading_error_deg(fit, rig, 10.0 * k);
      sum_sq += e * e;
      ++count;
    }
    predicted_sq += fit.predicted_heading_sigma_rms_deg * fit.predicted_heading_sigma_rms_deg;
    EXPECT_GE(fit.predicted_heading_sigma_deg, fit.predicted_heading_sigma_rms_deg);
  }
  const double observed = std::sqrt(sum_sq / count);
  const double predicted = std::sqrt(predicted_sq / kSeeds);
  EXPECT_GT(observed, 0.7 * predicted);
  EXPECT_LT(observed, 1.4 * predicted);
}

TEST(ReferenceFit, UnknownFieldUsesUnitDeterminantConvention) {
  const Rig rig = make_rig(paper46_schedule(), 3, 0.002);
  const ReferenceFitResult fit = fit_reference(rig.samples);
  ASSERT_EQ(fit.status, FitStatus::ok);
  EXPECT_NEAR(std::abs(fit.M.determinant()), 1.0, 1e-9);
  const double expected_field = rig.site.magnitude_uT * std::cbrt(std::abs(rig.model.mag_matrix.determinant()));
  EXPECT_NEAR(fit.field_magnitude_uT, expected_field, 0.01 * expected_field);
  // |m_cal| equals the fitted field magnitude.
  for (const Sample& s : rig.samples) {
    EXPECT_NEAR((fit.Q * (s.mag_raw_uT - fit.offset_uT)).norm(), fit.field_magnitude_uT, 0.02 * fit.field_magnitude_uT);
  }
  // Heading does not depend on the convention.
  const ReferenceFitResult known = fit_reference(rig.samples, known_field(rig));
  ASSERT_EQ(known.status, FitStatus::ok);
  EXPECT_NEAR(peak_level_error_deg(fit, rig), peak_level_error_deg(known, rig), 1e-6);
}

TEST(ReferenceFit, ThreeAxisSchedule) {
  std::vector<double> peaks;
  for (int seed = 0; seed < 50; ++seed) {
    const Rig rig = make_rig(three_axis_schedule(), 300 + seed, 0.002);
    const ReferenceFitResult fit = fit_reference(rig.samples, known_field(rig));
    ASSERT_EQ(fit.status, FitStatus::ok);
    EXPECT_NEAR(fit.dip_deg, rig.site.dip_deg, 0.3);
    peaks.push_back(peak_level_error_deg(fit, rig));
  }
  EXPECT_LT(median(peaks), 0.12);
}

TEST(ReferenceFit, SurveyedNorthOffsetIsApplied) {
  const Rig rig = make_rig(paper46_schedule(), 4, 0.002, 7.0);
  ReferenceFitOptions options = known_field(rig);
  options.north_offset_deg = 7.0;
  const ReferenceFitResult fit = fit_reference(rig.samples, options);
  ASSERT_EQ(fit.status, FitStatus::ok);
  EXPECT_LT(peak_level_error_deg(fit, rig), 0.2);
  // Ignoring it leaves the sensor apparently yawed by the offset: a fit, but a wrong one.
  const ReferenceFitResult ignored = fit_reference(rig.samples, known_field(rig));
  EXPECT_GT(ignored.residual_rms_uT, 3.0 * fit.residual_rms_uT);
}

TEST(ReferenceFit, EstimatesNorthOffsetFromTiltedPositions) {
  std::vector<double> offset_errors;
  std::vector<double> z_sq;
  for (int seed = 0; seed < 60; ++seed) {
    const Rig rig = make_rig(paper46_schedule(), 400 + seed, 0.002, 12.0);
    ReferenceFitOptions options = known_field(rig);
    options.estimate_north_offset = true;
    const ReferenceFitResult fit = fit_reference(rig.samples, options);
    ASSERT_EQ(fit.status, FitStatus::ok) << "seed " << seed;
    ASSERT_EQ(fit.covariance.rows(), 14);
    offset_errors.push_back(std::abs(fit.north_offset_deg - 12.0));
    const double z = (fit.north_offset_deg - 12.0) / fit.north_offset_sigma_deg;
    z_sq.push_back(z * z);
    EXPECT_LT(peak_level_error_deg(fit, rig), 1.0);
  }
  EXPECT_LT(median(offset_errors), 0.5);
  double mean_z_sq = 0.0;
  for (double v : z_sq) mean_z_sq += v;
  mean_z_sq /= static_cast<double>(z_sq.size());
  EXPECT_GT(std::sqrt(mean_z_sq), 0.6);
  EXPECT_LT(std::sqrt(mean_z_sq), 1.6);
}

TEST(ReferenceFit, HuberRejectsOutliersWithoutBiasingCleanData) {
  std::vector<double> robust_peaks;
  std::vector<double> plain_peaks;
  ReferenceFitOptions plain;
  plain.robust = RobustLoss::none;
  for (int seed = 0; seed < 40; ++seed) {
    Rig rig = make_rig(paper46_schedule(), 600 + seed, 0.002);
    plain.field_magnitude_uT = rig.site.magnitude_uT;
    // Clean data: the robust fit is the least-squares fit (to a small fraction of sigma).
    const ReferenceFitResult clean_robust = fit_reference(rig.samples, known_field(rig));
    const ReferenceFitResult clean_plain = fit_reference(rig.samples, plain);
    ASSERT_EQ(clean_robust.status, FitStatus::ok);
    ASSERT_EQ(clean_plain.status, FitStatus::ok);
    EXPECT_LT((clean_robust.offset_uT - clean_plain.offset_uT).cwiseAbs().maxCoeff(),
              0.3 * clean_plain.offset_sigma_uT.maxCoeff());
    EXPECT_LE(clean_robust.samples_downweighted, 2);
    // Three gross outliers (a magnetic disturbance passing by).
    for (int i : {5, 17, 30}) rig.samples[static_cast<std::size_t>(i)].mag_raw_uT += Eigen::Vector3d(15.0, -10.0, 8.0);
    const ReferenceFitResult robust = fit_reference(rig.samples, known_field(rig));
    const ReferenceFitResult ls = fit_reference(rig.samples, plain);
    ASSERT_EQ(robust.status, FitStatus::ok);
    EXPECT_GE(robust.samples_downweighted, 3);
    for (int i : {5, 17, 30}) EXPECT_LT(robust.weights[static_cast<std::size_t>(i)], 0.2);
    robust_peaks.push_back(peak_level_error_deg(robust, rig));
    plain_peaks.push_back(peak_level_error_deg(ls, rig));
  }
  EXPECT_LT(median(robust_peaks), 0.2);
  EXPECT_GT(median(plain_peaks), 2.0 * median(robust_peaks));
}

TEST(ReferenceFit, SkipsSamplesWithoutTruth) {
  Rig rig = make_rig(paper46_schedule(), 8, 0.002);
  rig.samples[0].truth.reset();
  rig.samples[1].truth.reset();
  const ReferenceFitResult fit = fit_reference(rig.samples, known_field(rig));
  ASSERT_EQ(fit.status, FitStatus::ok);
  EXPECT_EQ(fit.samples_without_truth, 2);
  EXPECT_EQ(fit.samples_used, 44);
  EXPECT_EQ(fit.weights.size(), 44u);
}

// ---- degenerate inputs: a status, never NaN ----

void expect_clean_failure(const ReferenceFitResult& fit, FitStatus expected) {
  EXPECT_EQ(fit.status, expected) << to_string(fit.status);
  EXPECT_TRUE(fit.Q.allFinite());
  EXPECT_TRUE(fit.offset_uT.allFinite());
  EXPECT_TRUE(std::isfinite(fit.dip_deg));
  EXPECT_TRUE(std::isfinite(fit.predicted_heading_sigma_deg));
}

TEST(ReferenceFitDegenerate, TooFewSamples) {
  const Rig rig = make_rig(paper46_schedule(), 9, 0.002);
  expect_clean_failure(fit_reference(std::span(rig.samples).first(5)), FitStatus::too_few_samples);
  expect_clean_failure(fit_reference(std::span<const Sample>{}), FitStatus::too_few_samples);
  std::vector<Sample> no_truth = rig.samples;
  for (auto& s : no_truth) s.truth.reset();
  expect_clean_failure(fit_reference(no_truth), FitStatus::too_few_samples);
}

TEST(ReferenceFitDegenerate, NonFiniteInput) {
  Rig rig = make_rig(paper46_schedule(), 10, 0.002);
  rig.samples[4].mag_raw_uT.x() = std::numeric_limits<double>::quiet_NaN();
  expect_clean_failure(fit_reference(rig.samples), FitStatus::invalid_input);
  Rig rig2 = make_rig(paper46_schedule(), 10, 0.002);
  rig2.samples[4].truth->pitch_deg = std::numeric_limits<double>::infinity();
  expect_clean_failure(fit_reference(rig2.samples), FitStatus::invalid_input);
}

TEST(ReferenceFitDegenerate, BadOptions) {
  const Rig rig = make_rig(paper46_schedule(), 11, 0.002);
  ReferenceFitOptions options;
  options.dip_min_deg = 10.0;
  options.dip_max_deg = 5.0;
  expect_clean_failure(fit_reference(rig.samples, options), FitStatus::invalid_input);
  options = {};
  options.north_offset_deg = std::numeric_limits<double>::quiet_NaN();
  expect_clean_failure(fit_reference(rig.samples, options), FitStatus::invalid_input);
}

TEST(ReferenceFitDegenerate, LevelHeadingsOnlyCannotSeparateVerticalColumn) {
  const Rig rig = make_rig(level36_schedule(), 12, 0.002);
  expect_clean_failure(fit_reference(rig.samples), FitStatus::degenerate_coverage);
}

TEST(ReferenceFitDegenerate, SinglePositionRepeated) {
  Rig rig = make_rig(paper46_schedule(), 13, 0.002);
  for (auto& s : rig.samples) {
    s.truth = rig.samples[0].truth;
    s.mag_raw_uT = rig.samples[0].mag_raw_uT;
  }
  expect_clean_failure(fit_reference(rig.samples), FitStatus::degenerate_coverage);
}

TEST(ReferenceFitDegenerate, MismatchedArrays) {
  const std::vector<Eigen::Vector3d> mag(10, Eigen::Vector3d(20, 0, 40));
  const std::vector<Attitude> truth(9);
  expect_clean_failure(fit_reference(mag, truth), FitStatus::invalid_input);
}

}  // namespace
}  // namespace compass::calib
