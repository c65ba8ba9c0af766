#include "compass/calib/heading_bound.hpp"

#include <array>
#include <cmath>
#include <numbers>
#include <random>
#include <vector>

#include <Eigen/Dense>
#include <Eigen/Geometry>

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

// The bound against an independent computation: the Fisher information of the forward model
// m = M R m_ned(dip) + b, a = C R (0, 0, -g) + b_a by central differences, with every sample's
// attitude as nuisance parameters (a small rotation of the body, three angles; or heading and
// pitch with the roll known), marginalised by inverting the whole information matrix; the
// heading gradient by central differences too.
double numerical_level_rms(const SensorErrorModel& model, const SiteField& site, const std::vector<Attitude>& schedule,
                           double mag_sigma_uT, double accel_sigma_mps2, int nuisance_angles) {
  // Globals: M row-major (9), b (3), dip (1), C upper triangle (00 01 02 11 12 22), b_a (3).
  constexpr std::array<std::array<int, 2>, 6> kUpper{{{0, 0}, {0, 1}, {0, 2}, {1, 1}, {1, 2}, {2, 2}}};
  Eigen::VectorXd x0(22);
  for (int k = 0; k < 9; ++k) x0(k) = model.mag_matrix(k / 3, k % 3);
  x0.segment<3>(9) = model.mag_offset_uT;
  x0(12) = site.dip_deg * std::numbers::pi / 180.0;
  for (int e = 0; e < 6; ++e) x0(13 + e) = model.accel_matrix(kUpper[e][0], kUpper[e][1]);
  x0.segment<3>(19) = model.accel_bias_mps2;
  const auto forward_r = [&](const Eigen::VectorXd& x, const Eigen::Matrix3d& r) {
    Eigen::Matrix3d m = Eigen::Matrix3d::Zero();
    Eigen::Matrix3d c = Eigen::Matrix3d::Zero();
    for (int k = 0; k < 9; ++k) m(k / 3, k % 3) = x(k);
    for (int e = 0; e < 6; ++e) c(kUpper[e][0], kUpper[e][1]) = x(13 + e);
    const Eigen::Vector3d m_ned = site.magnitude_uT * Eigen::Vector3d(std::cos(x(12)), 0.0, std::sin(x(12)));
    Eigen::Matrix<double, 6, 1> y;
    y.head<3>() = m * (r * m_ned) + x.segment<3>(9);
    y.tail<3>() = c * (r * Eigen::Vector3d(0.0, 0.0, -site.gravity_mps2)) + x.segment<3>(19);
    return y;
  };
  const auto forward = [&](const Eigen::VectorXd& x, const Attitude& a) { return forward_r(x, body_R_ned(a)); };
  // Free globals: on a two-axis table the y column of C (01, 11) is not excited; with the roll
  // unknown as well its y row (12) and bias are not either (each sample's roll absorbs them).
  bool planar = true;
  for (const Attitude& a : schedule) planar = planar && a.roll_deg == 0.0;
  std::vector<int> free;
  for (int k = 0; k < 22; ++k) {
    if (planar && (k == 14 || k == 16)) continue;
    if (planar && nuisance_angles == 3 && (k == 17 || k == 20)) continue;
    free.push_back(k);
  }
  const int nf = static_cast<int>(free.size());
  const int n = static_cast<int>(schedule.size());
  Eigen::MatrixXd j = Eigen::MatrixXd::Zero(6 * n, nf + nuisance_angles * n);
  for (int i = 0; i < n; ++i) {
    for (int c = 0; c < nf; ++c) {
      const int k = free[static_cast<std::size_t>(c)];
      const double h = 1e-6 * std::max(1.0, std::abs(x0(k)));
      Eigen::VectorXd xp = x0, xm = x0;
      xp(k) += h;
      xm(k) -= h;
      j.block<6, 1>(6 * i, c) = (forward(xp, schedule[static_cast<std::size_t>(i)]) -
                                 forward(xm, schedule[static_cast<std::size_t>(i)])) / (2.0 * h);
    }
    const Attitude& a = schedule[static_cast<std::size_t>(i)];
    for (int q = 0; q < nuisance_angles; ++q) {
      Eigen::Matrix<double, 6, 1> d;
      if (nuisance_angles == 3) {
        // A rotation of the body about its axis q (Euler angles lose one at pitch +-90).
        const Eigen::Matrix3d turn = Eigen::AngleAxisd(1e-7, Eigen::Vector3d::Unit(q)).toRotationMatrix();
        d = (forward_r(x0, turn * body_R_ned(a)) - forward_r(x0, turn.transpose() * body_R_ned(a))) / 2e-7;
      } else {
        Attitude ap = a;
        Attitude am = a;
        (q == 0 ? ap.heading_deg : ap.pitch_deg) += 1e-5;
        (q == 0 ? am.heading_deg : am.pitch_deg) -= 1e-5;
        d = (forward(x0, ap) - forward(x0, am)) / 2e-5;
      }
      j.block<6, 1>(6 * i, nf + nuisance_angles * i + q) = d;
    }
  }
  Eigen::VectorXd w(6 * n);
  for (int i = 0; i < n; ++i) {
    w.segment<3>(6 * i).setConstant(1.0 / (mag_sigma_uT * mag_sigma_uT));
    w.segment<3>(6 * i + 3).setConstant(1.0 / (accel_sigma_mps2 * accel_sigma_mps2));
  }
  const Eigen::MatrixXd info = j.transpose() * w.asDiagonal() * j;
  const Eigen::MatrixXd cov = info.completeOrthogonalDecomposition().pseudoInverse().topLeftCorner(nf, nf);
  double sum = 0.0;
  for (int k = 0; k < 36; ++k) {
    const Attitude level{10.0 * k, 0.0, 0.0};
    const Eigen::Matrix<double, 6, 1> y = forward(x0, level);
    Eigen::RowVectorXd grad(nf);
    for (int c = 0; c < nf; ++c) {
      const int kk = free[static_cast<std::size_t>(c)];
      const auto heading = [&](double d) {
        Eigen::VectorXd x = x0;
        x(kk) += d;
        Eigen::Matrix3d m = Eigen::Matrix3d::Zero();
        Eigen::Matrix3d cm = Eigen::Matrix3d::Zero();
        for (int q = 0; q < 9; ++q) m(q / 3, q % 3) = x(q);
        for (int e = 0; e < 6; ++e) cm(kUpper[e][0], kUpper[e][1]) = x(13 + e);
        return tilt_compensated_heading_deg(m.inverse() * (y.head<3>() - x.segment<3>(9)),
                                            cm.inverse() * (y.tail<3>() - x.segment<3>(19)));
      };
      const double h = 1e-6 * std::max(1.0, std::abs(x0(kk)));
      grad(c) = wrap_deg_180(heading(h) - heading(-h)) / (2.0 * h);
    }
    sum += (grad * cov * grad.transpose())(0, 0);
  }
  return std::sqrt(sum / 36.0);
}

TEST(HeadingBound, AgreesWithTheFisherInformationOfTheForwardModel) {
  const SiteField site;
  const double mag_sigma = 0.002 * site.magnitude_uT;
  const double accel_sigma = 0.002 * site.gravity_mps2;
  for (int seed : {6, 7}) {
    const SensorErrorModel model = model_for(seed);
    HeadingBoundOptions o;
    o.mag_noise_sigma_uT = mag_sigma;
    o.accel_noise_sigma_mps2 = accel_sigma;
    const auto two_axis = paper46_schedule();
    const double known = level_heading_bound(model, site, two_axis, o).rms_deg;
    EXPECT_NEAR(numerical_level_rms(model, site, two_axis, mag_sigma, accel_sigma, 0), known, 1e-4 * known);
    o.attitudes_unknown = true;
    const double unknown = level_heading_bound(model, site, two_axis, o).rms_deg;
    EXPECT_NEAR(numerical_level_rms(model, site, two_axis, mag_sigma, accel_sigma, 3), unknown, 1e-4 * unknown);
    o.roll_known = true;
    const double roll_known = level_heading_bound(model, site, two_axis, o).rms_deg;
    EXPECT_NEAR(numerical_level_rms(model, site, two_axis, mag_sigma, accel_sigma, 2), roll_known, 1e-4 * roll_known);
    // Knowing the roll is worth something on a two-axis table, knowing the attitude more.
    EXPECT_LT(known, 0.7 * roll_known);
    EXPECT_LT(roll_known, 0.95 * unknown);
  }
}

// Every sample's roll known on a three-axis schedule: between the two other bounds.
TEST(HeadingBound, KnownRollLiesBetweenKnownAndUnknownAttitudes) {
  const SensorErrorModel model = model_for(8);
  const SiteField site;
  HeadingBoundOptions o;
  o.mag_noise_sigma_uT = 0.1;
  o.accel_noise_sigma_mps2 = 0.02;
  const auto schedule = three_axis_schedule();
  const double known = level_heading_bound(model, site, schedule, o).rms_deg;
  o.attitudes_unknown = true;
  const double unknown = level_heading_bound(model, site, schedule, o).rms_deg;
  o.roll_known = true;
  const HeadingBound roll_known = level_heading_bound(model, site, schedule, o);
  ASSERT_EQ(roll_known.status, FitStatus::ok);
  EXPECT_GT(roll_known.rms_deg, known);
  EXPECT_LT(roll_known.rms_deg, unknown);
}

// The whole reference calibration (both sensors against truth, outlier rounds on) meets the
// bound with the attitudes known: it is efficient.
TEST(HeadingBound, TheReferenceCalibrationMeetsTheBound) {
  const SiteField site;
  const auto schedule = paper46_schedule();
  double achieved_sq = 0.0;
  double bound_sq = 0.0;
  const int runs = 150;
  for (int r = 0; r < runs; ++r) {
    std::mt19937_64 rng(static_cast<std::uint64_t>(3000 + r));
    ErrorModelBounds bounds;
    bounds.mag_noise_sigma_rel = 0.002;
    bounds.accel_noise_sigma_mps2 = 0.002 * site.gravity_mps2;
    const SensorErrorModel model = random_error_model(rng, bounds);
    const auto samples = simulate_samples(model, site, schedule, 1, &rng);
    const CalibrationOutcome out = calibrate(samples, Method::reference);
    ASSERT_EQ(out.status, FitStatus::ok) << out.message;
    const auto level = simulate_samples(model, site, level36_schedule(), 1, nullptr);
    achieved_sq += std::pow(heading_error_stats(out.calibration.mag, out.calibration.accel, level, 0.0).rms_deg, 2);
    HeadingBoundOptions o;
    o.mag_noise_sigma_uT = 0.002 * site.magnitude_uT;
    o.accel_noise_sigma_mps2 = 0.002 * site.gravity_mps2;
    bound_sq += std::pow(level_heading_bound(model, site, schedule, o).rms_deg, 2);
  }
  const double ratio = std::sqrt(achieved_sq / bound_sq);
  EXPECT_NEAR(ratio, 1.0, 0.08) << "achieved RMS / bound RMS";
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
