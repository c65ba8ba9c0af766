#include "compass/calib/sensor_model.hpp"

#include <cmath>
#include <map>
#include <random>

#include <Eigen/Eigenvalues>
#include <Eigen/Geometry>
#include <Eigen/LU>
#include <gtest/gtest.h>

#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

TEST(SensorModel, SiteFieldPointsNorthAndDownByDip) {
  const SiteField site{50.0, 60.0};
  const Eigen::Vector3d m = site.ned_uT();
  EXPECT_NEAR(m.norm(), 50.0, 1e-12);
  EXPECT_NEAR(m.x(), 25.0, 1e-12);
  EXPECT_NEAR(m.y(), 0.0, 1e-12);
  EXPECT_NEAR(m.z(), 50.0 * std::sqrt(3.0) / 2.0, 1e-12);
  EXPECT_DOUBLE_EQ(site.specific_force_ned_mps2().z(), -kStandardGravity_mps2);
}

TEST(SensorModel, PerfectUnitReadsFieldAndSpecificForceInBodyFrame) {
  const SensorErrorModel perfect;
  const RawReading level = simulate_reading(perfect, SiteField{}, {0.0, 0.0, 0.0}, nullptr);
  EXPECT_NEAR(level.accel_mps2.z(), -kStandardGravity_mps2, 1e-12);
  EXPECT_NEAR(level.mag_uT.x(), 25.0, 1e-12);
  const RawReading east = simulate_reading(perfect, SiteField{}, {90.0, 0.0, 0.0}, nullptr);
  EXPECT_NEAR(east.mag_uT.y(), -25.0, 1e-12);  // north is on the body's left
}

TEST(SensorModel, ComposesMatrixAndOffsetFromFactors) {
  std::mt19937_64 rng(1);
  const SensorErrorModel model = random_error_model(rng);
  const MagErrorFactors& f = model.mag_factors;
  EXPECT_LT((model.mag_matrix - f.scale * f.non_orthogonality * f.misalignment * f.soft_iron).norm(), 1e-15);
  EXPECT_LT((model.mag_offset_uT - (f.scale * f.non_orthogonality * f.misalignment * f.hard_iron_uT +
                                    f.zero_offset_uT)).norm(), 1e-12);
  EXPECT_LT((f.misalignment.transpose() * f.misalignment - Eigen::Matrix3d::Identity()).norm(), 1e-12);
  EXPECT_LT((f.soft_iron - f.soft_iron.transpose()).norm(), 1e-15);
  EXPECT_LT((model.true_mag_calibration() * model.mag_matrix - Eigen::Matrix3d::Identity()).norm(), 1e-12);
  const Eigen::Matrix3d u = model.true_accel_calibration();
  EXPECT_LT((u * model.accel_matrix - Eigen::Matrix3d::Identity()).norm(), 1e-12);
  EXPECT_EQ(u(1, 0), 0.0);
  EXPECT_EQ(model.accel_matrix(2, 0), 0.0);
}

TEST(SensorModel, RandomModelsStayWithinRealisticBounds) {
  const ErrorModelBounds bounds;
  for (int seed = 0; seed < 200; ++seed) {
    std::mt19937_64 rng(seed);
    const SensorErrorModel model = random_error_model(rng, bounds);
    const Eigen::AngleAxisd mis(model.mag_factors.misalignment);
    EXPECT_LE(mis.angle() * 180.0 / 3.141592653589793, 1.01 * std::sqrt(3.0) * bounds.mag_misalignment_deg);
    EXPECT_LE((model.mag_factors.soft_iron - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff(), 0.03 + 1e-12);
    EXPECT_LE(model.mag_factors.hard_iron_uT.cwiseAbs().maxCoeff(), bounds.hard_iron_uT);
    EXPECT_LE((model.accel_matrix.diagonal() - Eigen::Vector3d::Ones()).cwiseAbs().maxCoeff(), 0.02);
    EXPECT_LE(model.accel_bias_mps2.cwiseAbs().maxCoeff(), bounds.accel_bias_mps2);
  }
  std::mt19937_64 a(42), b(42);
  EXPECT_EQ(random_error_model(a).mag_matrix, random_error_model(b).mag_matrix);
}

TEST(SensorModel, NoiseIsRelativeToFieldMagnitude) {
  std::mt19937_64 rng(3);
  SensorErrorModel model;
  model.mag_noise_sigma_rel = 0.002;
  model.accel_noise_sigma_mps2 = 0.01;
  const SiteField site{50.0, 60.0};
  const RawReading clean = simulate_reading(model, site, {30.0, 10.0, 0.0}, nullptr);
  double sum_sq = 0.0;
  double acc_sq = 0.0;
  const int n = 20000;
  for (int i = 0; i < n; ++i) {
    const RawReading r = simulate_reading(model, site, {30.0, 10.0, 0.0}, &rng);
    sum_sq += (r.mag_uT - clean.mag_uT).squaredNorm();
    acc_sq += (r.accel_mps2 - clean.accel_mps2).squaredNorm();
  }
  EXPECT_NEAR(std::sqrt(sum_sq / (3.0 * n)), 0.1, 0.003);
  EXPECT_NEAR(std::sqrt(acc_sq / (3.0 * n)), 0.01, 0.0003);
}

TEST(SensorModel, MagOffsetDriftsWithTemperature) {
  SensorErrorModel model;
  model.mag_offset_uT = Eigen::Vector3d(1.0, 2.0, 3.0);
  model.mag_offset_drift_uT_per_degC = Eigen::Vector3d(0.1, 0.0, -0.2);
  const RawReading cold = simulate_reading(model, SiteField{}, {}, nullptr, 15.0);
  const RawReading warm = simulate_reading(model, SiteField{}, {}, nullptr, 25.0);
  EXPECT_NEAR(warm.mag_uT.x() - cold.mag_uT.x(), 1.0, 1e-12);
  EXPECT_NEAR(warm.mag_uT.z() - cold.mag_uT.z(), -2.0, 1e-12);
  EXPECT_NEAR(model.mag_offset_at_uT(25.0).y(), 2.0, 1e-12);
}

TEST(Schedule, Paper46HasThePapersPositions) {
  const auto s = paper46_schedule();
  ASSERT_EQ(s.size(), 46u);
  std::map<double, int> per_pitch;
  for (const auto& a : s) {
    ++per_pitch[a.pitch_deg];
    EXPECT_EQ(a.roll_deg, 0.0);
    EXPECT_GE(a.heading_deg, 0.0);
    EXPECT_LT(a.heading_deg, 360.0);
  }
  EXPECT_EQ(per_pitch[-90.0], 1);
  EXPECT_EQ(per_pitch[-60.0], 6);
  EXPECT_EQ(per_pitch[-30.0], 10);
  EXPECT_EQ(per_pitch[0.0], 12);
  EXPECT_EQ(per_pitch[30.0], 10);
  EXPECT_EQ(per_pitch[60.0], 6);
  EXPECT_EQ(per_pitch[90.0], 1);
  EXPECT_DOUBLE_EQ(s[0].heading_deg, 6.0);
  EXPECT_DOUBLE_EQ(s[1].heading_deg, 6.0);
  EXPECT_DOUBLE_EQ(s[2].heading_deg, 66.0);    // 60 deg steps at -60
  EXPECT_DOUBLE_EQ(s[8].heading_deg, 42.0);    // 36 deg steps at -30
  EXPECT_DOUBLE_EQ(s[18].heading_deg, 36.0);   // 30 deg steps at 0
}

TEST(Schedule, VerificationSweepSharesNoPositionWithPaper46) {
  const auto verify = level36_tilt30_schedule();
  ASSERT_EQ(verify.size(), 60u);
  for (const auto& v : verify) {
    for (const auto& c : paper46_schedule()) {
      EXPECT_FALSE(v.heading_deg == c.heading_deg && v.pitch_deg == c.pitch_deg && v.roll_deg == c.roll_deg);
    }
  }
  EXPECT_EQ(level36_schedule().size(), 36u);
  EXPECT_DOUBLE_EQ(level36_schedule()[1].heading_deg, 10.0);
}

TEST(Schedule, ThreeAxisGravityCoversTheSphere) {
  const auto s = three_axis_schedule();
  Eigen::Matrix3d t = Eigen::Matrix3d::Zero();
  for (const auto& a : s) {
    const Eigen::Vector3d d = body_R_ned(a) * Eigen::Vector3d::UnitZ();
    t += d * d.transpose();
  }
  t /= static_cast<double>(s.size());
  EXPECT_GT(3.0 * Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d>(t).eigenvalues()(0), 0.5);
}

TEST(Schedule, PresetsByName) {
  for (const auto name : schedule_preset_names()) EXPECT_TRUE(schedule_preset(name).has_value()) << name;
  EXPECT_EQ(schedule_preset("paper46")->size(), 46u);
  EXPECT_EQ(schedule_preset("level36+tilt30")->size(), 60u);
  EXPECT_EQ(schedule_preset("level36")->size(), 36u);
  EXPECT_EQ(schedule_preset("three-axis")->size(), three_axis_schedule().size());
  EXPECT_FALSE(schedule_preset("paper47").has_value());
}

}  // namespace
}  // namespace compass::calib
