#include "compass/calib/heading.hpp"

#include <cmath>
#include <random>

#include <Eigen/Geometry>
#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::simulate_samples;

// Calibration that exactly undoes a model.
Calibration exact_calibration(const SensorErrorModel& model) {
  Calibration cal;
  cal.mag.matrix = model.true_mag_calibration();
  cal.mag.offset_uT = model.mag_offset_uT;
  cal.accel.matrix = model.true_accel_calibration();
  cal.accel.offset_mps2 = model.accel_bias_mps2;
  return cal;
}

TEST(Heading, TiltCompensatedHeadingEqualsTruthForRandomAttitudes) {
  std::mt19937_64 rng(1);
  std::uniform_real_distribution<double> heading(0.0, 360.0), pitch(-75.0, 75.0), roll(-170.0, 170.0),
      dip(-80.0, 80.0);
  for (int i = 0; i < 20000; ++i) {
    const Attitude att{heading(rng), pitch(rng), roll(rng)};
    const SiteField site{50.0, dip(rng)};
    const Eigen::Matrix3d r = body_R_ned(att);
    const double h = tilt_compensated_heading_deg(r * site.ned_uT(), r * site.specific_force_ned_mps2());
    EXPECT_NEAR(wrap_deg_180(h - att.heading_deg), 0.0, 1e-9) << att.heading_deg << " " << att.pitch_deg;
    EXPECT_GE(h, 0.0);
    EXPECT_LT(h, 360.0);
  }
}

TEST(Heading, WrapsAroundNorthAndSouth) {
  for (const double truth : {0.0, 1e-7, 359.9999999, 179.9999999, 180.0, 180.0000001, -0.5}) {
    for (const double pitch : {-30.0, 0.0, 45.0}) {
      const Attitude att{truth, pitch, 10.0};
      const Eigen::Matrix3d r = body_R_ned(att);
      const SiteField site;
      const double h = tilt_compensated_heading_deg(r * site.ned_uT(), r * site.specific_force_ned_mps2());
      EXPECT_NEAR(wrap_deg_180(h - truth), 0.0, 1e-9) << truth;
    }
  }
}

TEST(Heading, MatchesTheDocumentedFormulaAtLevel) {
  // Level, field (x, y, z): heading = atan2(-y, x).
  const Eigen::Vector3d down(0.0, 0.0, -9.8);
  EXPECT_NEAR(tilt_compensated_heading_deg({20.0, 0.0, 40.0}, down), 0.0, 1e-12);
  EXPECT_NEAR(tilt_compensated_heading_deg({0.0, -20.0, 40.0}, down), 90.0, 1e-12);
  EXPECT_NEAR(tilt_compensated_heading_deg({-20.0, 0.0, 40.0}, down), 180.0, 1e-12);
  EXPECT_NEAR(tilt_compensated_heading_deg({0.0, 20.0, 40.0}, down), 270.0, 1e-12);
  EXPECT_EQ(tilt_compensated_heading_deg({1.0, 0.0, 0.0}, Eigen::Vector3d::Zero()), 0.0);
}

TEST(HeadingErrors, ExactCalibrationGivesZeroErrorOnRandomModels) {
  for (int seed = 0; seed < 100; ++seed) {
    std::mt19937_64 rng(seed);
    const SensorErrorModel model = random_error_model(rng);
    const auto samples = simulate_samples(model, SiteField{}, level36_tilt30_schedule(), 2, nullptr);
    const Calibration cal = exact_calibration(model);
    const HeadingErrorStats stats = heading_error_stats(cal.mag, cal.accel, samples, 0.0);
    EXPECT_LT(stats.peak_abs_deg, 1e-9);
    EXPECT_EQ(stats.per_position.size(), 60u);
    EXPECT_EQ(stats.count, 120u);
    EXPECT_EQ(stats.excluded, 0u);
  }
}

TEST(HeadingErrors, NorthOffsetShiftsEveryErrorAndPositionsAggregate) {
  std::mt19937_64 rng(3);
  const SensorErrorModel model = random_error_model(rng);
  const SiteField site;
  // Encoder heading zero points 2 deg east of magnetic north: truth heading = encoder + 2.
  std::vector<Sample> samples = simulate_samples(model, site, level36_schedule(), 3, nullptr);
  for (auto& s : samples) s.truth->heading_deg -= 2.0;
  const Calibration cal = exact_calibration(model);
  const HeadingErrorStats without = heading_error_stats(cal.mag, cal.accel, samples, 0.0);
  EXPECT_NEAR(without.mean_deg, 2.0, 1e-9);
  EXPECT_NEAR(without.peak_abs_deg, 2.0, 1e-9);
  EXPECT_NEAR(without.rms_deg, 2.0, 1e-9);
  const HeadingErrorStats with = heading_error_stats(cal.mag, cal.accel, samples, 2.0);
  EXPECT_LT(with.peak_abs_deg, 1e-9);
  ASSERT_EQ(with.per_position.size(), 36u);
  EXPECT_EQ(with.per_position[5].count, 3u);
  EXPECT_EQ(with.per_position[5].position_index, 5);
}

TEST(HeadingErrors, PerPositionMeanAveragesSamplesAndPeakTracksWorstSample) {
  SensorErrorModel perfect;
  const SiteField site;
  std::vector<Sample> samples;
  // Position 0: errors +1 and -0.5 deg (heading truth shifted per sample).
  for (const double err : {1.0, -0.5}) {
    const RawReading r = simulate_reading(perfect, site, {100.0, 0.0, 0.0}, nullptr);
    samples.push_back({r.mag_uT, r.accel_mps2, Attitude{100.0 - err, 0.0, 0.0}, 0});
  }
  const RawReading r = simulate_reading(perfect, site, {200.0, 0.0, 0.0}, nullptr);
  samples.push_back({r.mag_uT, r.accel_mps2, Attitude{200.0, 0.0, 0.0}, 1});
  samples.push_back({r.mag_uT, r.accel_mps2, std::nullopt, 1});     // no truth: excluded
  samples.push_back({r.mag_uT, r.accel_mps2, Attitude{0.0, 90.0, 0.0}, 2});  // vertical
  const HeadingErrorStats stats = heading_error_stats({}, {}, samples, 0.0);
  ASSERT_EQ(stats.per_position.size(), 2u);
  EXPECT_NEAR(stats.per_position[0].mean_error_deg, 0.25, 1e-9);
  EXPECT_NEAR(stats.per_position[0].peak_abs_error_deg, 1.0, 1e-9);
  EXPECT_NEAR(stats.peak_abs_deg, 0.25, 1e-9);
  EXPECT_NEAR(stats.sample_peak_abs_deg, 1.0, 1e-9);
  EXPECT_EQ(stats.excluded, 2u);
  EXPECT_EQ(stats.count, 3u);
}

TEST(HeadingErrors, SamplesWithoutPositionIndexGroupByAttitude) {
  std::mt19937_64 rng(9);
  const SensorErrorModel model = random_error_model(rng);
  auto samples = simulate_samples(model, SiteField{}, level36_schedule(), 4, nullptr);
  for (auto& s : samples) s.position_index = -1;
  const Calibration cal = exact_calibration(model);
  EXPECT_EQ(heading_error_stats(cal.mag, cal.accel, samples, 0.0).per_position.size(), 36u);
}

TEST(Certify, PassesWithinLimitAndFailsBeyondIt) {
  std::mt19937_64 rng(21);
  const SensorErrorModel model = random_error_model(rng);
  const auto verify = simulate_samples(model, SiteField{}, level36_tilt30_schedule(), 1, nullptr);
  Calibration cal = exact_calibration(model);
  const Certificate good = certify(cal, verify, 0.0, 0.5);
  EXPECT_TRUE(good.pass);
  EXPECT_EQ(good.limit_deg, 0.5);
  EXPECT_LT(good.errors.peak_abs_deg, 1e-9);
  EXPECT_NE(good.reason.find("within"), std::string::npos);
  // A yaw of 1 deg left in the magnetometer calibration: every heading off by ~1 deg.
  cal.mag.matrix = Eigen::AngleAxisd(1.0 * 3.141592653589793 / 180.0, Eigen::Vector3d::UnitZ()).toRotationMatrix() *
                   cal.mag.matrix;
  const Certificate bad = certify(cal, verify, 0.0, 0.5);
  EXPECT_FALSE(bad.pass);
  EXPECT_GT(bad.errors.peak_abs_deg, 0.5);
  EXPECT_TRUE(certify(cal, verify, 0.0, 2.0).pass);
  EXPECT_NE(bad.reason.find("exceeds"), std::string::npos);
}

// Rolled and pitched attitudes: a sign error anywhere in the tilt compensation (roll or pitch)
// turns these exact zeros into degrees.
std::vector<Attitude> rolled_attitudes(std::mt19937_64& rng, int count) {
  std::uniform_real_distribution<double> heading(0.0, 360.0);
  std::uniform_real_distribution<double> pitch(-70.0, 70.0);
  std::uniform_real_distribution<double> roll(-75.0, 75.0);
  std::vector<Attitude> out;
  for (int i = 0; i < count; ++i) {
    Attitude a{heading(rng), pitch(rng), roll(rng)};
    if (std::abs(a.roll_deg) < 10.0) a.roll_deg += a.roll_deg < 0.0 ? -10.0 : 10.0;
    out.push_back(a);
  }
  return out;
}

TEST(HeadingErrors, ExactCalibrationGivesZeroErrorAtRolledAndPitchedAttitudes) {
  for (int seed = 0; seed < 50; ++seed) {
    std::mt19937_64 rng(static_cast<std::uint64_t>(seed) + 1000);
    const SensorErrorModel model = random_error_model(rng);
    const auto attitudes = rolled_attitudes(rng, 40);
    const auto samples = simulate_samples(model, SiteField{}, attitudes, 2, nullptr);
    const Calibration cal = exact_calibration(model);
    const HeadingErrorStats stats = heading_error_stats(cal.mag, cal.accel, samples, 0.0);
    EXPECT_LT(stats.peak_abs_deg, 1e-9) << "seed " << seed;
    EXPECT_LT(stats.sample_peak_abs_deg, 1e-9);
    EXPECT_EQ(stats.per_position.size(), 40u);
    EXPECT_EQ(stats.count, 80u);
    EXPECT_EQ(stats.excluded, 0u);
    // A surveyed north offset shifts every rolled position's error by exactly that much.
    const HeadingErrorStats shifted = heading_error_stats(cal.mag, cal.accel, samples, 1.5);
    for (const PositionError& p : shifted.per_position) EXPECT_NEAR(p.mean_error_deg, -1.5, 1e-9);
    EXPECT_NEAR(shifted.rms_deg, 1.5, 1e-9);
    EXPECT_NEAR(shifted.mean_deg, -1.5, 1e-9);
  }
}

TEST(Certify, JudgesRolledAndPitchedVerificationSweeps) {
  std::mt19937_64 rng(33);
  const SensorErrorModel model = random_error_model(rng);
  const auto verify = simulate_samples(model, SiteField{}, rolled_attitudes(rng, 30), 1, nullptr);
  const Calibration cal = exact_calibration(model);
  const Certificate good = certify(cal, verify, 0.0, 0.5);
  EXPECT_TRUE(good.pass) << good.reason;
  EXPECT_LT(good.errors.peak_abs_deg, 1e-9);
  EXPECT_EQ(good.errors.per_position.size(), 30u);
  // Encoder zero 0.6 deg off magnetic north: every rolled position is 0.6 deg off.
  const Certificate off = certify(cal, verify, 0.6, 0.5);
  EXPECT_FALSE(off.pass);
  EXPECT_NEAR(off.errors.peak_abs_deg, 0.6, 1e-9);
  EXPECT_TRUE(certify(cal, verify, 0.4, 0.5).pass);
  // The three-axis schedule (roll every 45 deg) with its vertical positions left out.
  const auto three = simulate_samples(model, SiteField{}, three_axis_schedule(), 1, nullptr);
  const Certificate t = certify(cal, three, 0.0, 0.5);
  EXPECT_TRUE(t.pass);
  EXPECT_LT(t.errors.peak_abs_deg, 1e-9);
  EXPECT_EQ(t.errors.excluded, 2u);
}

TEST(Certify, FailsWithoutUsableSamplesOrWithInvalidLimit) {
  const std::vector<Sample> none;
  EXPECT_FALSE(certify({}, none, 0.0, 0.5).pass);
  std::mt19937_64 rng(2);
  auto verify = simulate_samples(random_error_model(rng), SiteField{}, level36_schedule(), 1, nullptr);
  for (auto& s : verify) s.truth.reset();
  EXPECT_FALSE(certify({}, verify, 0.0, 0.5).pass);
  EXPECT_FALSE(certify({}, verify, 0.0, std::nan("")).pass);
}

}  // namespace
}  // namespace compass::calib
