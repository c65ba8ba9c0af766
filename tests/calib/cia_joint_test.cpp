#include "compass/calib/cia_joint.hpp"

#include <cmath>
#include <random>
#include <vector>

#include <Eigen/LU>
#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::accel_of;
using testing::mag_of;
using testing::median;
using testing::simulate_samples;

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

}  // namespace
}  // namespace compass::calib
