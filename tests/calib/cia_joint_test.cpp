#include "compass/calib/cia_joint.hpp"

#include <cmath>
#include <numbers>
#include <optional>
#include <random>
#include <string_view>
#include <vector>

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/heading.hpp"
#include "compass/calib/heading_bound.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::accel_of;
using testing::mag_of;
using testing::median;
using testing::simulate_samples;

// Roll known, against the bound of its model (RMS level error): what the fit reaches on the
// test's seeds and the roll-unknown fit does not (docs/benchmarks.md).
constexpr double kRollKnownMinEfficiency = 0.96;

struct Dataset {
  SensorErrorModel model;
  std::vector<Sample> calibration;
  std::vector<Sample> verification;
};

Dataset make_dataset(int seed, double sigma_rel, const std::vector<Attitude>& schedule, int per_position = 1) {
  std::mt19937_64 rng(static_cast<std::uint64_t>(seed));
  ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = sigma_rel;
  bounds.accel_noise_sigma_mps2 = sigma_rel * kStandardGravity_mps2;
  Dataset d;
  d.model = random_error_model(rng, bounds);
  d.calibration = simulate_samples(d.model, SiteField{}, schedule, per_position, sigma_rel > 0.0 ? &rng : nullptr);
  d.verification = simulate_samples(d.model, SiteField{}, level36_schedule(), 1, nullptr);
  for (auto& s : d.calibration) s.truth.reset();  // reference-free: no truth to read
  return d;
}

double peak_error(const Calibration& cal, const std::vector<Sample>& verification) {
  return certify(cal, verification, 0.0, 1.0).errors.peak_abs_deg;
}

// Noise-free data: the joint fit lands on the true model (Q up to the field scale, b, U, b_a
// in the excited columns) from the cia start, on both kinds of rig.
TEST(CiaJoint, RecoversTheKnownErrorModelFromNoiseFreeData) {
  for (const bool three_axis : {false, true}) {
    for (int seed = 0; seed < 20; ++seed) {
      const Dataset d = make_dataset(900 + seed, 0.0, three_axis ? three_axis_schedule() : paper46_schedule());
      const CalibrationOutcome out = calibrate(d.calibration, Method::cia_joint);
      ASSERT_EQ(out.status, FitStatus::ok) << out.message;
      const Calibration& cal = out.calibration;
      EXPECT_EQ(cal.method, Method::cia_joint);
      const Eigen::Matrix3d qm = cal.mag.matrix * d.model.mag_matrix;
      EXPECT_LT((qm / qm(0, 0) - Eigen::Matrix3d::Identity()).norm(), 1e-6) << "seed " << seed << " 3-axis " << three_axis;
      EXPECT_LT((cal.mag.offset_uT - d.model.mag_offset_uT).norm(), 1e-5) << "seed " << seed;
      const Eigen::Matrix3d u_true = d.model.true_accel_calibration();
      for (int j = 0; j < 3; ++j) {
        if (!cal.accel.columns_observed[static_cast<std::size_t>(j)]) continue;
        EXPECT_LT((cal.accel.matrix * d.model.accel_matrix.col(j) - Eigen::Vector3d::Unit(j)).norm(), 1e-7)
            << "seed " << seed << " column " << j;
      }
      EXPECT_NEAR(std::abs(cal.quality.dip_mean_deg), 60.0, 1e-6);
      EXPECT_LT(peak_error(cal, d.verification), 1e-5) << "seed " << seed;
      (void)u_true;
    }
  }
}

// With noise, over many seeds: at least as good as cia (its start), and within the targets.
TEST(CiaJoint, BeatsCiaOverSeedsWithNoise) {
  for (const bool three_axis : {false, true}) {
    std::vector<double> cia;
    std::vector<double> joint;
    for (int seed = 0; seed < 60; ++seed) {
      const Dataset d = make_dataset(1000 + seed, 0.002, three_axis ? three_axis_schedule() : paper46_schedule());
      const CalibrationOutcome c = calibrate(d.calibration, Method::cia);
      const CalibrationOutcome j = calibrate(d.calibration, Method::cia_joint);
      ASSERT_EQ(c.status, FitStatus::ok) << c.message;
      ASSERT_EQ(j.status, FitStatus::ok) << j.message;
      cia.push_back(peak_error(c.calibration, d.verification));
      joint.push_back(peak_error(j.calibration, d.verification));
    }
    EXPECT_LT(median(joint), median(cia)) << "three-axis " << three_axis;
    EXPECT_LT(median(joint), 0.22) << "three-axis " << three_axis;
  }
}

TEST(CiaJoint, BadInputGivesStatusNotNaN) {
  const Dataset d = make_dataset(3, 0.002, paper46_schedule());
  const auto m = mag_of(d.calibration);
  const auto a = accel_of(d.calibration);
  CiaJointStart start;
  EXPECT_EQ(fit_cia_joint(std::span(m).first(5), std::span(a).first(5), start, 50.0, 9.8).status,
            FitStatus::too_few_samples);
  EXPECT_EQ(fit_cia_joint(m, std::span(a).first(10), start, 50.0, 9.8).status, FitStatus::invalid_input);
  EXPECT_EQ(fit_cia_joint(m, a, start, -1.0, 9.8).status, FitStatus::invalid_input);
  auto bad = m;
  bad[4].x() = std::nan("");
  const CiaJointResult r = fit_cia_joint(bad, a, start, 50.0, 9.8);
  EXPECT_EQ(r.status, FitStatus::invalid_input);
  EXPECT_TRUE(r.mag_matrix.allFinite());
  // Zero matrices make every field vector vanish.
  CiaJointStart zero;
  zero.mag_matrix.setZero();
  EXPECT_EQ(fit_cia_joint(m, a, zero, 50.0, 9.8).status, FitStatus::degenerate_coverage);
}

std::optional<double> extra_of(const Quality& q, std::string_view name) {
  for (const auto& [key, value] : q.extra) {
    if (key == name) return value;
  }
  return std::nullopt;
}

CalibrationOptions two_axis_table() {
  CalibrationOptions o;
  o.two_axis_table = true;
  return o;
}

// Roll known (a table without a roll axis), nearly noise-free (sigma 1e-6; exactly noise-free
// data leave the weights at their floor): the silent axis's row of U and its bias are
// recovered as well (the calibrated specific force has no y component), to the noise.
TEST(CiaJointRollKnown, RecoversTheSilentAxisRowFromNearlyNoiseFreeTwoAxisData) {
  for (int seed = 0; seed < 20; ++seed) {
    const Dataset d = make_dataset(2900 + seed, 1e-6, paper46_schedule());
    const CalibrationOutcome out = calibrate(d.calibration, Method::cia_joint, two_axis_table());
    ASSERT_EQ(out.status, FitStatus::ok) << out.message;
    const Calibration& cal = out.calibration;
    EXPECT_EQ(extra_of(cal.quality, "cia_joint_roll_known"), 1.0) << "seed " << seed;
    EXPECT_EQ(extra_of(cal.quality, "cia_joint_parameters"), 20.0);  // Q, b, U 00 02 12 22, 3 biases, dip
    ASSERT_FALSE(cal.accel.columns_observed[1]);
    // U C maps the excited columns onto the unit vectors, the silent row included.
    for (const int j : {0, 2}) {
      EXPECT_LT((cal.accel.matrix * d.model.accel_matrix.col(j) - Eigen::Vector3d::Unit(j)).norm(), 1e-4)
          << "seed " << seed << " column " << j;
    }
    EXPECT_LT((cal.accel.matrix * (d.model.accel_bias_mps2 - cal.accel.offset_mps2)).norm(), 1e-3) << "seed " << seed;
    const Eigen::Matrix3d qm = cal.mag.matrix * d.model.mag_matrix;
    EXPECT_LT((qm / qm(0, 0) - Eigen::Matrix3d::Identity()).norm(), 1e-4) << "seed " << seed;
    EXPECT_LT(peak_error(cal, d.verification), 1e-3) << "seed " << seed;
  }
}

// With noise over many seeds (paper46, one sample per position, sigma 0.002): the roll-known
// fit is efficient against the bound of its own model (attitudes unknown, roll known), an
// efficiency the roll-unknown fit does not reach against that bound, and its median peak level
// error is below what the roll-unknown fit achieves and below that fit's own bound.
TEST(CiaJointRollKnown, ReachesTheRollKnownBoundOverSeeds) {
  std::vector<double> unknown_peak;
  std::vector<double> known_peak;
  double unknown_ms = 0.0;
  double known_ms = 0.0;
  double bound_ms = 0.0;
  double bound_unknown_ms = 0.0;
  const auto schedule = paper46_schedule();
  constexpr int kSeeds = 100;
  constexpr double kSigma = 0.002;
  for (int seed = 0; seed < kSeeds; ++seed) {
    const Dataset d = make_dataset(4000 + seed, kSigma, schedule);
    const CalibrationOutcome u = calibrate(d.calibration, Method::cia_joint);
    const CalibrationOutcome k = calibrate(d.calibration, Method::cia_joint, two_axis_table());
    ASSERT_EQ(u.status, FitStatus::ok) << u.message;
    ASSERT_EQ(k.status, FitStatus::ok) << k.message;
    ASSERT_EQ(extra_of(k.calibration.quality, "cia_joint_roll_known"), 1.0) << "seed " << seed;
    EXPECT_FALSE(extra_of(u.calibration.quality, "cia_joint_roll_known").has_value());
    const HeadingErrorStats su = certify(u.calibration, d.verification, 0.0, 1.0).errors;
    const HeadingErrorStats sk = certify(k.calibration, d.verification, 0.0, 1.0).errors;
    unknown_peak.push_back(su.peak_abs_deg);
    known_peak.push_back(sk.peak_abs_deg);
    unknown_ms += su.rms_deg * su.rms_deg;
    known_ms += sk.rms_deg * sk.rms_deg;
    HeadingBoundOptions bo;
    bo.mag_noise_sigma_uT = kSigma * SiteField{}.magnitude_uT;
    bo.accel_noise_sigma_mps2 = kSigma * kStandardGravity_mps2;
    bo.attitudes_unknown = true;
    const HeadingBound unknown_bound = level_heading_bound(d.model, SiteField{}, schedule, bo);
    bo.roll_known = true;
    const HeadingBound known_bound = level_heading_bound(d.model, SiteField{}, schedule, bo);
    ASSERT_EQ(known_bound.status, FitStatus::ok);
    bound_ms += known_bound.rms_deg * known_bound.rms_deg;
    bound_unknown_ms += unknown_bound.rms_deg * unknown_bound.rms_deg;
  }
  const double known_efficiency = std::sqrt(bound_ms / known_ms);
  const double unknown_efficiency = std::sqrt(bound_ms / unknown_ms);
  EXPECT_GE(known_efficiency, kRollKnownMinEfficiency) << "roll-unknown fit: " << unknown_efficiency;
  EXPECT_LT(unknown_efficiency, kRollKnownMinEfficiency);
  EXPECT_LT(std::sqrt(known_ms / kSeeds), std::sqrt(bound_unknown_ms / kSeeds));  // below the roll-unknown bound
  EXPECT_LT(median(known_peak), 0.95 * median(unknown_peak));
}

// Three-axis data (gravity over the sphere, every accelerometer column excited) cannot come
// from a table without a roll axis: told otherwise, cia-joint says the data contradict it and
// gives exactly the roll-unknown fit. Likewise when nothing says so (a three-axis file without
// its roll column: the angles are never read).
TEST(CiaJointRollKnown, ThreeAxisDataAreNeverTreatedAsRollKnown) {
  for (int seed = 0; seed < 10; ++seed) {
    Dataset d = make_dataset(5000 + seed, 0.002, three_axis_schedule());
    const CalibrationOutcome plain = calibrate(d.calibration, Method::cia_joint);
    const CalibrationOutcome told = calibrate(d.calibration, Method::cia_joint, two_axis_table());
    ASSERT_EQ(plain.status, FitStatus::ok) << plain.message;
    ASSERT_EQ(told.status, FitStatus::ok) << told.message;
    EXPECT_EQ(extra_of(told.calibration.quality, "cia_joint_roll_known"), 0.0) << "seed " << seed;
    EXPECT_EQ(extra_of(told.calibration.quality, "cia_joint_roll_known_rejected"), 1.0) << "seed " << seed;
    EXPECT_EQ(told.calibration.mag.matrix, plain.calibration.mag.matrix) << "seed " << seed;
    EXPECT_EQ(told.calibration.accel.matrix, plain.calibration.accel.matrix) << "seed " << seed;
    EXPECT_EQ(told.calibration.accel.offset_mps2, plain.calibration.accel.offset_mps2) << "seed " << seed;
    // Truth with the roll column missing (read as 0), automatic method, nothing told.
    Dataset with_truth = make_dataset(5000 + seed, 0.002, three_axis_schedule());
    std::mt19937_64 rng(static_cast<std::uint64_t>(5000 + seed));
    with_truth.calibration = simulate_samples(with_truth.model, SiteField{}, three_axis_schedule(), 1, &rng);
    for (auto& s : with_truth.calibration) s.truth->roll_deg = 0.0;
    const CalibrationOutcome automatic = calibrate(with_truth.calibration, Method::automatic);
    EXPECT_NE(automatic.calibration.method, Method::reference) << "seed " << seed;
    EXPECT_NE(extra_of(automatic.calibration.quality, "cia_joint_roll_known"), 1.0) << "seed " << seed;
  }
}

// A two-axis recording whose silent axis does read gravity (the unit turned 3 deg about z in
// its fixture, so the pitch axis is not its y axis) contradicts roll 0 beyond the noise: the
// roll-known fit is rejected and the roll-unknown one returned.
TEST(CiaJointRollKnown, SilentAxisReadingGravityRejectsRollKnown) {
  for (int seed = 0; seed < 10; ++seed) {
    Dataset d = make_dataset(6000 + seed, 0.002, paper46_schedule());
    const Eigen::Matrix3d c = d.model.accel_matrix;
    const double yaw = 3.0 * std::numbers::pi / 180.0;
    const Eigen::Matrix3d turn = Eigen::AngleAxisd(yaw, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    for (auto& s : d.calibration) {
      s.accel_raw_mps2 = c * turn * c.inverse() * (s.accel_raw_mps2 - d.model.accel_bias_mps2) + d.model.accel_bias_mps2;
    }
    const CalibrationOutcome told = calibrate(d.calibration, Method::cia_joint, two_axis_table());
    ASSERT_EQ(told.status, FitStatus::ok) << told.message;
    EXPECT_EQ(extra_of(told.calibration.quality, "cia_joint_roll_known"), 0.0) << "seed " << seed;
    EXPECT_EQ(extra_of(told.calibration.quality, "cia_joint_roll_known_rejected"), 1.0) << "seed " << seed;
  }
}

// The automatic method on a two-axis table without truth: cia-joint with the roll known.
TEST(CiaJointRollKnown, AutomaticUsesItOnATwoAxisTable) {
  const Dataset d = make_dataset(7000, 0.002, paper46_schedule());
  const CalibrationOutcome out = calibrate(d.calibration, Method::automatic, two_axis_table());
  ASSERT_EQ(out.status, FitStatus::ok) << out.message;
  EXPECT_EQ(out.calibration.method, Method::cia_joint);
  EXPECT_EQ(extra_of(out.calibration.quality, "cia_joint_roll_known"), 1.0);
}

}  // namespace
}  // namespace compass::calib
