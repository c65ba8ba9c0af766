// Constant intersection angle solvers: round trips against a known rotation over many seeds,
// the two-axis rank deficiency, covariance consistency, degenerate inputs.
#include "compass/calib/cia.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <random>
#include <vector>

#include <Eigen/Geometry>
#include <gtest/gtest.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr double kRadPerDeg = std::numbers::pi / 180.0;

struct Synthetic {
  std::vector<Eigen::Vector3d> h;
  std::vector<Eigen::Vector3d> g;
  Eigen::Matrix3d R_true = Eigen::Matrix3d::Identity();
  double dip_rad = 0.0;
};

Eigen::Matrix3d random_rotation(std::mt19937_64& rng, double max_angle_deg) {
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  const Eigen::Vector3d w(u(rng), u(rng), u(rng));
  return Eigen::AngleAxisd(max_angle_deg * kRadPerDeg * w.norm() / std::sqrt(3.0), w.normalized()).toRotationMatrix();
}

// h_i = R_true^T (body field direction) + noise, g_i = body gravity direction + noise, normalised.
Synthetic make_data(const std::vector<Attitude>& schedule, std::mt19937_64& rng, double sigma_mag, double sigma_grav,
                    double max_angle_deg) {
  Synthetic s;
  std::uniform_real_distribution<double> dip_dist(20.0, 75.0);
  std::normal_distribution<double> noise(0.0, 1.0);
  s.dip_rad = dip_dist(rng) * kRadPerDeg;
  s.R_true = random_rotation(rng, max_angle_deg);
  const Eigen::Vector3d field_ned(std::cos(s.dip_rad), 0.0, std::sin(s.dip_rad));
  for (const Attitude& a : schedule) {
    const Eigen::Matrix3d b_R_n = body_R_ned(a);
    const Eigen::Vector3d mag_body = b_R_n * field_ned;
    const Eigen::Vector3d grav_body = b_R_n * Eigen::Vector3d::UnitZ();
    s.h.push_back(s.R_true.transpose() * mag_body +
                  sigma_mag * Eigen::Vector3d(noise(rng), noise(rng), noise(rng)));
    s.g.push_back((grav_body + sigma_grav * Eigen::Vector3d(noise(rng), noise(rng), noise(rng))).normalized());
  }
  return s;
}

// Angle of a * b^T via the quaternion (atan2): exact near zero, unlike acos of the trace.
double angle_between_deg(const Eigen::Matrix3d& a, const Eigen::Matrix3d& b) {
  return Eigen::AngleAxisd(Eigen::Quaterniond(Eigen::Matrix3d(a * b.transpose()))).angle() * kDegPerRad;
}

bool is_rotation(const Eigen::Matrix3d& r) {
  return (r * r.transpose() - Eigen::Matrix3d::Identity()).norm() < 1e-9 && std::abs(r.determinant() - 1.0) < 1e-9;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

constexpr int kSeeds = 200;

TEST(CiaSo3, RecoversRotationOnTwoAxisScheduleOverSeeds) {
  const auto schedule = paper46_schedule();
  std::vector<double> errors;
  for (int seed = 0; seed < kSeeds; ++seed) {
    std::mt19937_64 rng(1000 + seed);
    const Synthetic d = make_data(schedule, rng, 0.002, 0.002, 3.0);
    const CiaResult r = solve_cia_so3(d.h, d.g);
    ASSERT_EQ(r.status, FitStatus::ok) << "seed " << seed;
    ASSERT_TRUE(is_rotation(r.R));
    EXPECT_NEAR(r.dot_c, std::sin(d.dip_rad), 0.01);
    EXPECT_EQ(r.rank, 4);
    errors.push_back(angle_between_deg(r.R, d.R_true));
  }
  // Measured: median 0.09 deg, max 0.42 deg; thresholds keep a margin.
  EXPECT_LT(median(errors), 0.13);
  EXPECT_LT(*std::max_element(errors.begin(), errors.end()), 0.7);
}

TEST(CiaSo3, RecoversRotationOnThreeAxisScheduleOverSeeds) {
  const auto schedule = three_axis_schedule();
  std::vector<double> errors;
  for (int seed = 0; seed < kSeeds; ++seed) {
    std::mt19937_64 rng(2000 + seed);
    const Synthetic d = make_data(schedule, rng, 0.002, 0.002, 3.0);
    const CiaResult r = solve_cia_so3(d.h, d.g);
    ASSERT_EQ(r.status, FitStatus::ok) << "seed " << seed;
    errors.push_back(angle_between_deg(r.R, d.R_true));
  }
  EXPECT_LT(median(errors), 0.13);
  EXPECT_LT(*std::max_element(errors.begin(), errors.end()), 0.7);
}

TEST(CiaSo3, ExactOnNoiseFreeData) {
  std::mt19937_64 rng(7);
  const Synthetic d = make_data(paper46_schedule(), rng, 0.0, 0.0, 5.0);
  const CiaResult r = solve_cia_so3(d.h, d.g);
  ASSERT_EQ(r.status, FitStatus::ok);
  EXPECT_LT(angle_between_deg(r.R, d.R_true), 1e-6);
  EXPECT_NEAR(r.dot_c, std::sin(d.dip_rad), 1e-9);
  EXPECT_LT(r.residual_rms, 1e-10);
}

TEST(CiaSo3, UnitFieldVectorsIgnoreRadialErrors) {
  // Radial-only errors on h (magnitude noise, residual ellipsoid scale) carry no angle
  // information: with unit h both solvers stay exact, with h as given they do not.
  std::mt19937_64 rng(31);
  Synthetic d = make_data(paper46_schedule(), rng, 0.0, 0.0, 3.0);
  std::normal_distribution<double> radial(0.0, 0.02);
  for (auto& v : d.h) v *= 1.0 + radial(rng);
  CiaSo3Options raw_so3;
  raw_so3.normalize_h = false;
  CiaLinearOptions raw_linear;
  raw_linear.normalize_h = false;
  EXPECT_LT(angle_between_deg(solve_cia_so3(d.h, d.g).R, d.R_true), 1e-6);
  EXPECT_LT(angle_between_deg(solve_cia_linear(d.h, d.g).R, d.R_true), 1e-4);
  EXPECT_GT(angle_between_deg(solve_cia_so3(d.h, d.g, raw_so3).R, d.R_true), 0.01);
  EXPECT_GT(angle_between_deg(solve_cia_linear(d.h, d.g, raw_linear).R, d.R_true), 0.01);
}

TEST(CiaSo3, PredictedSigmaMatchesSpreadOverSeeds) {
  // Same geometry and dip each seed, only the noise changes: the spread of the rotation error
  // about each body axis must match the covariance the solver reports.
  const auto schedule = paper46_schedule();
  std::mt19937_64 geometry(99);
  const Synthetic base = make_data(schedule, geometry, 0.0, 0.0, 2.0);
  Eigen::Vector3d sum_sq = Eigen::Vector3d::Zero();
  Eigen::Vector3d predicted = Eigen::Vector3d::Zero();
  const double sigma = 0.003;
  std::normal_distribution<double> noise(0.0, 1.0);
  for (int seed = 0; seed < kSeeds; ++seed) {
    std::mt19937_64 rng(3000 + seed);
    std::vector<Eigen::Vector3d> h = base.h;
    for (auto& v : h) v += sigma * Eigen::Vector3d(noise(rng), noise(rng), noise(rng));
    const CiaResult r = solve_cia_so3(h, base.g);
    ASSERT_EQ(r.status, FitStatus::ok);
    const Eigen::AngleAxisd err(r.R * base.R_true.transpose());
    const Eigen::Vector3d w = err.angle() * err.axis() * kDegPerRad;
    sum_sq += w.cwiseAbs2();
    predicted += r.rotation_sigma_deg;
  }
  const Eigen::Vector3d empirical = (sum_sq / kSeeds).cwiseSqrt();
  predicted /= kSeeds;
  for (int k = 0; k < 3; ++k) {
    EXPECT_GT(empirical(k), 0.6 * predicted(k)) << "axis " << k;
    EXPECT_LT(empirical(k), 1.6 * predicted(k)) << "axis " << k;
  }
}

TEST(CiaSo3, ConvergesFromLargeMisalignment) {
  std::mt19937_64 rng(11);
  Synthetic d = make_data(paper46_schedule(), rng, 0.001, 0.001, 0.0);
  const Eigen::Matrix3d big = Eigen::AngleAxisd(40.0 * kRadPerDeg, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  for (auto& v : d.h) v = big.transpose() * v;
  const CiaResult r = solve_cia_so3(d.h, d.g);
  ASSERT_EQ(r.status, FitStatus::ok);
  EXPECT_LT(angle_between_deg(r.R, big), 0.2);
}

TEST(CiaSo3, IterationCapGivesDidNotConvergeWithoutNaN) {
  std::mt19937_64 rng(12);
  Synthetic d = make_data(paper46_schedule(), rng, 0.002, 0.002, 0.0);
  const Eigen::Matrix3d big = Eigen::AngleAxisd(30.0 * kRadPerDeg, Eigen::Vector3d::UnitY()).toRotationMatrix();
  for (auto& v : d.h) v = big.transpose() * v;
  CiaSo3Options options;
  options.max_iterations = 1;
  options.retry_from_linear = false;
  const CiaResult r = solve_cia_so3(d.h, d.g, options);
  EXPECT_EQ(r.status, FitStatus::did_not_converge);
  EXPECT_TRUE(r.R.isIdentity());
  EXPECT_TRUE(std::isfinite(r.dot_c));
  EXPECT_TRUE(std::isfinite(r.residual_rms));
}

TEST(CiaLinear, TwoAxisRankDeficiencyStillGivesRotation) {
  const auto schedule = paper46_schedule();
  std::vector<double> errors;
  for (int seed = 0; seed < kSeeds; ++seed) {
    std::mt19937_64 rng(4000 + seed);
    const Synthetic d = make_data(schedule, rng, 0.002, 0.002, 3.0);
    const CiaResult r = solve_cia_linear(d.h, d.g);
    ASSERT_EQ(r.status, FitStatus::ok) << "seed " << seed;
    ASSERT_TRUE(is_rotation(r.R));
    ASSERT_EQ(r.singular_values.size(), 9);
    // g_y ~ noise only: three singular values collapse, the condition number is large.
    EXPECT_LT(r.singular_values(6), 0.05 * r.singular_values(5));
    EXPECT_GT(r.condition_number, 100.0);
    EXPECT_GT(r.lambda, 0.0);
    // The unobserved direction is body y; its row was rebuilt by the projection.
    EXPECT_GT(r.unobserved_direction.y(), 0.999);
    errors.push_back(angle_between_deg(r.R, d.R_true));
  }
  EXPECT_LT(median(errors), 0.15);
  EXPECT_LT(*std::max_element(errors.begin(), errors.end()), 0.6);
}

TEST(CiaLinear, UnobservedRowMustBeRebuiltOnTwoAxisRig) {
  // Left as the solver returns it (the paper, literally), the unobserved middle row carries
  // fitted noise into the projection; without regularisation that is a disaster.
  const auto schedule = paper46_schedule();
  std::vector<double> rebuilt;
  std::vector<double> literal_gcv;
  std::vector<double> literal_plain;
  CiaLinearOptions literal;
  literal.rebuild_unobserved_row = false;
  CiaLinearOptions plain = literal;
  plain.lambda_rule = LambdaRule::fixed;
  plain.fixed_lambda = 0.0;
  for (int seed = 0; seed < 50; ++seed) {
    std::mt19937_64 rng(5000 + seed);
    const Synthetic d = make_data(schedule, rng, 0.002, 0.002, 3.0);
    rebuilt.push_back(angle_between_deg(solve_cia_linear(d.h, d.g).R, d.R_true));
    const CiaResult l = solve_cia_linear(d.h, d.g, literal);
    const CiaResult p = solve_cia_linear(d.h, d.g, plain);
    ASSERT_EQ(l.status, FitStatus::ok);
    ASSERT_EQ(p.status, FitStatus::ok);
    EXPECT_TRUE(l.unobserved_direction.isZero());
    literal_gcv.push_back(angle_between_deg(l.R, d.R_true));
    literal_plain.push_back(angle_between_deg(p.R, d.R_true));
  }
  EXPECT_GT(median(literal_gcv), 3.0 * median(rebuilt));
  EXPECT_GT(median(literal_plain), 5.0);  // tens of degrees (calibration-math.md)
  EXPECT_GT(median(literal_plain), median(literal_gcv));
}

TEST(CiaLinear, FullRankOnThreeAxisSchedule) {
  const auto schedule = three_axis_schedule();
  std::vector<double> errors;
  for (int seed = 0; seed < kSeeds; ++seed) {
    std::mt19937_64 rng(6000 + seed);
    const Synthetic d = make_data(schedule, rng, 0.002, 0.002, 3.0);
    const CiaResult r = solve_cia_linear(d.h, d.g);
    ASSERT_EQ(r.status, FitStatus::ok);
    EXPECT_EQ(r.rank, 9);
    EXPECT_TRUE(r.unobserved_direction.isZero());
    errors.push_back(angle_between_deg(r.R, d.R_true));
  }
  EXPECT_LT(median(errors), 0.15);
}

TEST(CiaLinear, ExactOnNoiseFreeTwoAxisData) {
  std::mt19937_64 rng(8);
  const Synthetic d = make_data(paper46_schedule(), rng, 0.0, 0.0, 4.0);
  const CiaResult r = solve_cia_linear(d.h, d.g);
  ASSERT_EQ(r.status, FitStatus::ok);
  EXPECT_EQ(r.rank, 6);  // g_y == 0 exactly: the middle row of R is absent from Phi
  EXPECT_LT(angle_between_deg(r.R, d.R_true), 1e-4);
}

TEST(CiaLinear, LCurveRuleAlsoRecoversRotation) {
  std::vector<double> errors;
  CiaLinearOptions options;
  options.lambda_rule = LambdaRule::l_curve;
  for (int seed = 0; seed < 100; ++seed) {
    std::mt19937_64 rng(7000 + seed);
    const Synthetic d = make_data(paper46_schedule(), rng, 0.002, 0.002, 3.0);
    const CiaResult r = solve_cia_linear(d.h, d.g, options);
    ASSERT_EQ(r.status, FitStatus::ok);
    ASSERT_TRUE(is_rotation(r.R));
    errors.push_back(angle_between_deg(r.R, d.R_true));
  }
  EXPECT_LT(median(errors), 0.15);
}

TEST(NearestRotation, ProjectsScaledNoisyRotationAndFixesReflection) {
  const Eigen::Matrix3d r = Eigen::AngleAxisd(0.3, Eigen::Vector3d(1, -1, 2).normalized()).toRotationMatrix();
  EXPECT_LT(angle_between_deg(nearest_rotation(2.5 * r), r), 1e-9);
  const Eigen::Matrix3d reflected = r * Eigen::Vector3d(1, 1, -1).asDiagonal();
  EXPECT_TRUE(is_rotation(nearest_rotation(reflected)));
}

// ---- degenerate inputs: a status, never NaN ----

class CiaDegenerate : public ::testing::Test {
 protected:
  void SetUp() override {
    std::mt19937_64 rng(21);
    data_ = make_data(paper46_schedule(), rng, 0.002, 0.002, 2.0);
  }
  static void expect_both(std::span<const Eigen::Vector3d> h, std::span<const Eigen::Vector3d> g, FitStatus expected) {
    const CiaResult lin = solve_cia_linear(h, g);
    const CiaResult so3 = solve_cia_so3(h, g);
    EXPECT_EQ(lin.status, expected) << to_string(lin.status);
    EXPECT_EQ(so3.status, expected) << to_string(so3.status);
    for (const CiaResult* r : {&lin, &so3}) {
      EXPECT_TRUE(r->R.allFinite());
      EXPECT_TRUE(r->R.isIdentity());
      EXPECT_TRUE(std::isfinite(r->dot_c));
      EXPECT_TRUE(std::isfinite(r->residual_rms));
    }
  }
  Synthetic data_;
};

TEST_F(CiaDegenerate, TooFewSamples) {
  expect_both(std::span(data_.h).first(5), std::span(data_.g).first(5), FitStatus::too_few_samples);
  EXPECT_EQ(solve_cia_linear(std::span(data_.h).first(8), std::span(data_.g).first(8)).status,
            FitStatus::too_few_samples);
  expect_both({}, {}, FitStatus::too_few_samples);
}

TEST_F(CiaDegenerate, MismatchedLengths) {
  expect_both(data_.h, std::span(data_.g).first(20), FitStatus::invalid_input);
}

TEST_F(CiaDegenerate, NonFiniteNumbers) {
  auto h = data_.h;
  h[3].y() = std::numeric_limits<double>::quiet_NaN();
  expect_both(h, data_.g, FitStatus::invalid_input);
  auto g = data_.g;
  g[10].z() = std::numeric_limits<double>::infinity();
  expect_both(data_.h, g, FitStatus::invalid_input);
}

TEST_F(CiaDegenerate, ZeroGravityVector) {
  auto g = data_.g;
  g[0].setZero();
  expect_both(data_.h, g, FitStatus::invalid_input);
}

TEST_F(CiaDegenerate, AllGravityParallel) {
  // Level headings only: the rotation about the vertical is unobservable.
  std::mt19937_64 rng(22);
  const Synthetic level = make_data(level36_schedule(), rng, 0.002, 0.0, 2.0);
  expect_both(level.h, level.g, FitStatus::degenerate_coverage);
}

TEST_F(CiaDegenerate, AllFieldDirectionsParallel) {
  std::vector<Eigen::Vector3d> h(data_.h.size(), Eigen::Vector3d(0.5, 0.0, 0.8));
  expect_both(h, data_.g, FitStatus::degenerate_coverage);
}

TEST_F(CiaDegenerate, FieldAndGravityInOneBodyPlane) {
  // One heading, pitch only: field and gravity both stay in the body x-z plane, so the
  // rotation is not determined (rank-deficient design and Jacobian).
  std::vector<Attitude> pitch_only;
  for (int p = -90; p <= 90; p += 15) pitch_only.push_back(Attitude{0.0, static_cast<double>(p), 0.0});
  std::mt19937_64 rng(24);
  const Synthetic d = make_data(pitch_only, rng, 0.0, 0.0, 0.0);
  expect_both(d.h, d.g, FitStatus::degenerate_coverage);
}

TEST(CiaLinear, RejectsNegativeFixedLambda) {
  std::mt19937_64 rng(23);
  const Synthetic d = make_data(paper46_schedule(), rng, 0.002, 0.002, 2.0);
  CiaLinearOptions options;
  options.lambda_rule = LambdaRule::fixed;
  options.fixed_lambda = -1.0;
  EXPECT_EQ(solve_cia_linear(d.h, d.g, options).status, FitStatus::invalid_input);
}

}  // namespace
}  // namespace compass::calib
