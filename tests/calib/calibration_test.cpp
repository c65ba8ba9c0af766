#include "compass/calib/calibration.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <string>
#include <limits>
#include <random>

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <gtest/gtest.h>

#include "calib_test_data.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/ellipsoid.hpp"
#include "compass/calib/schedule.hpp"

namespace compass::calib {
namespace {

using testing::mag_of;
using testing::median;
using testing::simulate_samples;

struct Dataset {
  SensorErrorModel model;
  std::vector<Sample> calibration;
  std::vector<Sample> verification;
};

Dataset make_dataset(int seed, double sigma_rel, int per_position = 10,
                     const std::vector<Attitude>& schedule = paper46_schedule()) {
  std::mt19937_64 rng(static_cast<std::uint64_t>(seed));
  ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = sigma_rel;
  bounds.accel_noise_sigma_mps2 = sigma_rel > 0.0 ? 0.005 : 0.0;
  Dataset d;
  d.model = random_error_model(rng, bounds);
  std::mt19937_64* noise = sigma_rel > 0.0 ? &rng : nullptr;
  d.calibration = simulate_samples(d.model, SiteField{}, schedule, per_position, noise);
  // Noise-free verification: the errors measure the calibration, not the verification noise.
  d.verification = simulate_samples(d.model, SiteField{}, level36_tilt30_schedule(), 1, nullptr);
  return d;
}

std::vector<Sample> without_truth(std::vector<Sample> samples) {
  for (auto& s : samples) s.truth.reset();
  return samples;
}

double peak_error(const Calibration& cal, const std::vector<Sample>& verification) {
  return certify(cal, verification, 0.0, 1.0).errors.peak_abs_deg;
}

TEST(Method, NamesRoundTrip) {
  for (Method m : {Method::ellipsoid, Method::cia_linear, Method::cia, Method::cia_joint, Method::reference,
                   Method::automatic}) {
    ASSERT_TRUE(parse_method(to_string(m)).has_value());
    EXPECT_EQ(*parse_method(to_string(m)), m);
  }
  EXPECT_EQ(parse_method("auto"), Method::automatic);
  EXPECT_EQ(parse_method("cia_linear"), std::nullopt);
  EXPECT_EQ(parse_method(""), std::nullopt);
  EXPECT_EQ(parse_method("cia-joint"), Method::cia_joint);
  EXPECT_STREQ(to_string(Method::cia_joint), "cia-joint");
  for (const char* name : kMethodNames) EXPECT_TRUE(parse_method(name).has_value());
}

TEST(Calibrate, EllipsoidMethodIsTheSymmetricRootScaledToTheField) {
  const Dataset d = make_dataset(1, 0.0, 1);
  const CalibrationOutcome out = calibrate(d.calibration, Method::ellipsoid);
  ASSERT_EQ(out.status, FitStatus::ok) << out.message;
  const Calibration& cal = out.calibration;
  EXPECT_EQ(cal.method, Method::ellipsoid);
  EXPECT_LT((cal.mag.offset_uT - d.model.mag_offset_uT).norm(), 1e-7);
  const EllipsoidFit fit = fit_ellipsoid(mag_of(d.calibration));
  EXPECT_LT((cal.mag.matrix - fit.mean_radius * calibration_matrix_symmetric(fit.A)).norm(), 1e-9);
  EXPECT_LT((cal.mag.matrix - cal.mag.matrix.transpose()).norm(), 1e-9);
  // Volume preserving: the calibrated magnitude is the geometric mean radius.
  EXPECT_NEAR(cal.quality.field_magnitude_mean_uT, fit.mean_radius, 1e-6);
  EXPECT_LT(cal.quality.field_magnitude_std_uT, 1e-6);
}

TEST(Calibrate, QualityFieldsArePresentAndSane) {
  const Dataset d = make_dataset(2, 0.002);
  const CalibrationOutcome out = calibrate(d.calibration, Method::ellipsoid);
  ASSERT_EQ(out.status, FitStatus::ok) << out.message;
  const Quality& q = out.calibration.quality;
  EXPECT_EQ(q.samples_total, 460u);
  EXPECT_EQ(q.samples_used + q.samples_rejected, 460u);
  EXPECT_LE(q.samples_rejected, 5u);
  EXPECT_NEAR(q.mag_residual_rms, 0.002, 0.001);
  EXPECT_NEAR(q.field_magnitude_mean_uT, 50.0, 3.0);
  EXPECT_NEAR(q.field_magnitude_std_uT / q.field_magnitude_mean_uT, 0.002, 0.001);
  EXPECT_NEAR(q.dip_mean_deg, 60.0, 4.0);
  EXPECT_GT(q.dip_std_deg, 0.0);
  EXPECT_NEAR(q.gravity_mean_mps2, kStandardGravity_mps2, 0.01);
  EXPECT_LT(q.gravity_std_mps2, 0.02);
  EXPECT_EQ(q.accel_route, "planar");
  EXPECT_FALSE(out.calibration.accel.columns_observed[1]);
  EXPECT_LT(q.accel_coverage_isotropy, 0.05);
  EXPECT_GT(q.mag_coverage_bins, 0.5);
  EXPECT_GT(q.mag_coverage_isotropy, 0.2);
  EXPECT_GE(q.mag_condition_number, 1.0);
  EXPECT_EQ(q.rotation_angle_deg, 0.0);
  EXPECT_FALSE(q.extra.empty());
}

TEST(Calibrate, KnownFieldMagnitudeScalesTheCalibratedField) {
  const Dataset d = make_dataset(3, 0.0, 1);
  CalibrationOptions options;
  options.field_magnitude_uT = 48.5;
  const CalibrationOutcome out = calibrate(d.calibration, Method::ellipsoid, options);
  ASSERT_EQ(out.status, FitStatus::ok);
  EXPECT_NEAR(out.calibration.quality.field_magnitude_mean_uT, 48.5, 1e-6);
}

TEST(Calibrate, ThreeAxisDataUseTheAccelerometerEllipsoid) {
  const Dataset d = make_dataset(4, 0.0, 1, three_axis_schedule());
  const CalibrationOutcome out = calibrate(d.calibration, Method::ellipsoid);
  ASSERT_EQ(out.status, FitStatus::ok) << out.message;
  EXPECT_EQ(out.calibration.quality.accel_route, "ellipsoid");
  EXPECT_LT((out.calibration.accel.matrix - d.model.true_accel_calibration()).norm(), 1e-9);
  EXPECT_TRUE(out.calibration.accel.columns_observed[1]);
}

TEST(Calibrate, ReferenceRecoversTheExactModelFromNoiseFreeData) {
  for (int seed = 0; seed < 20; ++seed) {
    const Dataset d = make_dataset(100 + seed, 0.0, 1);
    const CalibrationOutcome out = calibrate(d.calibration, Method::reference);
    ASSERT_EQ(out.status, FitStatus::ok) << out.message;
    const Calibration& cal = out.calibration;
    EXPECT_EQ(cal.method, Method::reference);
    EXPECT_EQ(cal.quality.accel_route, "truth");
    // |det M| = 1 convention: Q = F * M^-1 / F ... compare directions: Q M is a multiple of I.
    const Eigen::Matrix3d qm = cal.mag.matrix * d.model.mag_matrix;
    EXPECT_LT((qm / qm(0, 0) - Eigen::Matrix3d::Identity()).norm(), 1e-6) << "seed " << seed;
    EXPECT_LT((cal.mag.offset_uT - d.model.mag_offset_uT).norm(), 1e-6);
    EXPECT_LT(peak_error(cal, d.verification), 1e-6);
    EXPECT_FALSE(cal.accel.columns_observed[1]);
  }
}

TEST(Calibrate, MethodsRankAsInTheReproductionAtSigma0002) {
  std::vector<double> ellipsoid, cia_linear, cia, reference;
  for (int seed = 0; seed < 30; ++seed) {
    const Dataset d = make_dataset(200 + seed, 0.002);
    const auto free = without_truth(d.calibration);
    const auto run = [&](const std::vector<Sample>& s, Method m) {
      const CalibrationOutcome out = calibrate(s, m);
      EXPECT_EQ(out.status, FitStatus::ok) << to_string(m) << " seed " << seed << ": " << out.message;
      return peak_error(out.calibration, d.verification);
    };
    ellipsoid.push_back(run(free, Method::ellipsoid));
    cia_linear.push_back(run(free, Method::cia_linear));
    cia.push_back(run(free, Method::cia));
    reference.push_back(run(d.calibration, Method::reference));
  }
  const double e = median(ellipsoid), l = median(cia_linear), c = median(cia), r = median(reference);
  EXPECT_GT(e, 0.8);  // misalignment left uncorrected
  EXPECT_LT(l, e);
  EXPECT_LT(c, e);
  EXPECT_LT(c, 0.6);
  EXPECT_LT(r, c);
  EXPECT_LT(r, 0.3);
  std::printf("median peak heading error (deg): ellipsoid %.3f cia-linear %.3f cia %.3f reference %.3f\n", e, l, c,
              r);
}

TEST(Calibrate, ReferenceFreeMethodsNeverReadTruth) {
  const Dataset d = make_dataset(5, 0.002, 3);
  for (Method m : {Method::ellipsoid, Method::cia_linear, Method::cia, Method::cia_joint}) {
    const CalibrationOutcome with = calibrate(d.calibration, m);
    const CalibrationOutcome without = calibrate(without_truth(d.calibration), m);
    ASSERT_EQ(with.status, FitStatus::ok);
    ASSERT_EQ(without.status, FitStatus::ok);
    EXPECT_EQ(with.calibration.mag.matrix, without.calibration.mag.matrix) << to_string(m);
    EXPECT_EQ(with.calibration.accel.matrix, without.calibration.accel.matrix) << to_string(m);
  }
}

TEST(Calibrate, AutomaticPicksReferenceWithTruthAndCiaJointWithout) {
  const Dataset d = make_dataset(6, 0.002, 2);
  const CalibrationOutcome with = calibrate(d.calibration, Method::automatic);
  ASSERT_EQ(with.status, FitStatus::ok);
  EXPECT_EQ(with.calibration.method, Method::reference);
  const CalibrationOutcome without = calibrate(without_truth(d.calibration));
  ASSERT_EQ(without.status, FitStatus::ok);
  EXPECT_EQ(without.calibration.method, Method::cia_joint);
}

TEST(Calibrate, BadInputGivesStatusAndMessage) {
  const Dataset d = make_dataset(7, 0.0, 1);
  const std::vector<Sample> few(d.calibration.begin(), d.calibration.begin() + 9);
  const CalibrationOutcome too_few = calibrate(few, Method::ellipsoid);
  EXPECT_EQ(too_few.status, FitStatus::too_few_samples);
  EXPECT_FALSE(too_few.message.empty());

  auto nan = d.calibration;
  nan[12].mag_raw_uT.z() = std::numeric_limits<double>::quiet_NaN();
  const CalibrationOutcome bad = calibrate(nan, Method::cia);
  EXPECT_EQ(bad.status, FitStatus::invalid_input);
  EXPECT_NE(bad.message.find("sample 12"), std::string::npos);

  auto partial = d.calibration;
  partial[3].truth.reset();
  EXPECT_EQ(calibrate(partial, Method::reference).status, FitStatus::invalid_input);

  // Level-only data: the magnetometer ellipsoid is degenerate.
  const Dataset level = make_dataset(8, 0.0, 1, level36_schedule());
  const CalibrationOutcome flat = calibrate(level.calibration, Method::cia);
  EXPECT_EQ(flat.status, FitStatus::degenerate_coverage);
  EXPECT_NE(flat.message.find("ellipsoid"), std::string::npos);
  EXPECT_TRUE(flat.calibration.mag.matrix.allFinite());
}

TEST(Outliers, SpikesAreRejectedAndTheFitIsUnaffected) {
  for (int seed = 0; seed < 10; ++seed) {
    const Dataset d = make_dataset(300 + seed, 0.002);
    auto corrupted = d.calibration;
    const std::vector<std::size_t> spiked{7, 150, 333};
    corrupted[7].mag_raw_uT.x() += 15.0;
    corrupted[150].mag_raw_uT.z() -= 8.0;
    corrupted[333].accel_raw_mps2.y() += 1.5;
    for (Method m : {Method::ellipsoid, Method::cia, Method::reference}) {
      const CalibrationOutcome clean = calibrate(d.calibration, m);
      const CalibrationOutcome out = calibrate(corrupted, m);
      ASSERT_EQ(out.status, FitStatus::ok) << out.message;
      for (std::size_t i : spiked) EXPECT_TRUE(out.rejected[i]) << to_string(m) << " sample " << i << " seed " << seed;
      EXPECT_EQ(out.calibration.quality.samples_rejected, 3u) << to_string(m) << " seed " << seed;
      EXPECT_EQ(out.calibration.quality.samples_used, 457u);
      EXPECT_LT((out.calibration.mag.offset_uT - clean.calibration.mag.offset_uT).norm(), 0.05);
      EXPECT_LT(std::abs(peak_error(out.calibration, d.verification) - peak_error(clean.calibration, d.verification)),
                0.1);
    }
  }
}

TEST(Outliers, CleanDataRejectNothing) {
  for (int seed = 0; seed < 10; ++seed) {
    const Dataset d = make_dataset(400 + seed, 0.002);
    for (Method m : {Method::cia_linear, Method::cia, Method::reference}) {
      const CalibrationOutcome out = calibrate(d.calibration, m);
      ASSERT_EQ(out.status, FitStatus::ok);
      EXPECT_EQ(out.calibration.quality.samples_rejected, 0u) << to_string(m) << " seed " << seed;
    }
  }
}

TEST(Outliers, ReferenceRejectsSamplesTakenWhileTheTableMoved) {
  const Dataset d = make_dataset(9, 0.002);
  auto moved = d.calibration;
  // The readings are consistent with each other but the encoder says 8 deg elsewhere.
  moved[200].truth->heading_deg += 8.0;
  moved[201].truth->heading_deg += 8.0;
  const CalibrationOutcome out = calibrate(moved, Method::reference);
  ASSERT_EQ(out.status, FitStatus::ok);
  EXPECT_TRUE(out.rejected[200]);
  EXPECT_TRUE(out.rejected[201]);
  EXPECT_EQ(out.calibration.quality.samples_rejected, 2u);
}

TEST(Outliers, RejectionIsCappedAndCanBeDisabled) {
  const Dataset d = make_dataset(10, 0.002, 2);
  auto corrupted = d.calibration;
  std::mt19937_64 rng(1);
  std::normal_distribution<double> spike(0.0, 5.0);
  for (std::size_t i = 0; i < corrupted.size(); i += 3) corrupted[i].mag_raw_uT += Eigen::Vector3d(spike(rng), spike(rng), spike(rng));
  const CalibrationOutcome out = calibrate(corrupted, Method::cia);
  ASSERT_EQ(out.status, FitStatus::ok);
  EXPECT_LE(out.calibration.quality.samples_rejected, corrupted.size() / 5);
  EXPECT_GT(out.calibration.quality.samples_rejected, 0u);
  CalibrationOptions off;
  off.outliers.enabled = false;
  // A third of the samples off by ~5 uT: kept, they make the fit implausible.
  EXPECT_EQ(calibrate(corrupted, Method::cia, off).status, FitStatus::implausible);
  off.plausibility.enabled = false;
  const CalibrationOutcome all = calibrate(corrupted, Method::cia, off);
  ASSERT_EQ(all.status, FitStatus::ok);
  EXPECT_EQ(all.calibration.quality.samples_rejected, 0u);
  EXPECT_EQ(all.calibration.quality.samples_used, corrupted.size());
}

constexpr std::array<Method, 5> kAllMethods{Method::ellipsoid, Method::cia_linear, Method::cia, Method::cia_joint,
                                           Method::reference};

double extra_of(const Quality& q, const std::string& name) {
  for (const auto& [key, value] : q.extra) {
    if (key == name) return value;
  }
  return std::nan("");
}

// Issue: one row of 460 with mx = 5000 gave ellipsoid/cia status ok with a 336 uT field;
// mx = 200 gave not_positive_definite, 1e30 degenerate_coverage for every method.
TEST(Outliers, OneGrossSpikeIsRejectedByEveryMethod) {
  for (int seed = 0; seed < 3; ++seed) {
    const Dataset d = make_dataset(500 + seed, 0.002);
    for (const double spike : {5000.0, 200.0, 1e30, -1e30, 1e300}) {
      auto corrupted = d.calibration;
      corrupted[101].mag_raw_uT.x() = spike;
      for (Method m : kAllMethods) {
        const CalibrationOutcome clean = calibrate(d.calibration, m);
        const CalibrationOutcome out = calibrate(corrupted, m);
        ASSERT_EQ(out.status, FitStatus::ok) << to_string(m) << " mx = " << spike << ": " << out.message;
        EXPECT_TRUE(out.rejected[101]) << to_string(m) << " mx = " << spike;
        EXPECT_LE(out.calibration.quality.samples_rejected, 1u + clean.calibration.quality.samples_rejected);
        EXPECT_NEAR(out.calibration.quality.field_magnitude_mean_uT, clean.calibration.quality.field_magnitude_mean_uT,
                    0.05);
        EXPECT_LT((out.calibration.mag.offset_uT - clean.calibration.mag.offset_uT).norm(), 0.05) << to_string(m);
        EXPECT_NEAR(peak_error(out.calibration, d.verification), peak_error(clean.calibration, d.verification), 0.02)
            << to_string(m) << " mx = " << spike;
      }
    }
    // A gross accelerometer spike too.
    auto corrupted = d.calibration;
    corrupted[250].accel_raw_mps2.z() = -500.0;
    for (Method m : kAllMethods) {
      const CalibrationOutcome out = calibrate(corrupted, m);
      ASSERT_EQ(out.status, FitStatus::ok) << to_string(m) << ": " << out.message;
      EXPECT_TRUE(out.rejected[250]) << to_string(m);
    }
  }
}

// Spikes at 5 % of the rows (one axis, random sign, 0.2 to 100 times the field or g) leave the
// median heading error within 10 % of the clean figure.
TEST(Outliers, FivePercentSpikesLeaveTheMedianErrorWithinTenPercent) {
  for (Method m : {Method::cia, Method::cia_joint, Method::reference}) {
    std::vector<double> clean_errors;
    std::vector<double> spiked_errors;
    for (int seed = 0; seed < 40; ++seed) {
      const Dataset d = make_dataset(600 + seed, 0.002);
      auto corrupted = d.calibration;
      std::mt19937_64 rng(static_cast<std::uint64_t>(seed) + 77);
      std::vector<std::size_t> rows(corrupted.size());
      for (std::size_t i = 0; i < rows.size(); ++i) rows[i] = i;
      std::shuffle(rows.begin(), rows.end(), rng);
      std::uniform_int_distribution<int> axis(0, 5);
      std::uniform_real_distribution<double> log_size(std::log(0.2), std::log(100.0));
      for (std::size_t k = 0; k < 23; ++k) {
        const int a = axis(rng);
        const double size = std::exp(log_size(rng)) * (k % 2 == 0 ? 1.0 : -1.0);
        if (a < 3) {
          corrupted[rows[k]].mag_raw_uT(a) += 50.0 * size;
        } else {
          corrupted[rows[k]].accel_raw_mps2(a - 3) += kStandardGravity_mps2 * size;
        }
      }
      const CalibrationOutcome clean = calibrate(d.calibration, m);
      const CalibrationOutcome out = calibrate(corrupted, m);
      ASSERT_EQ(clean.status, FitStatus::ok) << clean.message;
      ASSERT_EQ(out.status, FitStatus::ok) << to_string(m) << " seed " << seed << ": " << out.message;
      for (std::size_t k = 0; k < 23; ++k) EXPECT_TRUE(out.rejected[rows[k]]) << to_string(m) << " seed " << seed;
      clean_errors.push_back(peak_error(clean.calibration, d.verification));
      spiked_errors.push_back(peak_error(out.calibration, d.verification));
    }
    EXPECT_LE(median(spiked_errors), 1.1 * median(clean_errors)) << to_string(m);
  }
}

// The documented rule: a sample is an outlier when a residual channel is more than k_sigma
// robust sigmas (1.4826 MAD over the kept samples, floored) from the median. On noise-free data
// the sigma is the floor, so a sample with a known residual sits at a known multiple of it.
TEST(Outliers, ThresholdIsPinnedFromBothSides) {
  // 460 samples with noise far below the floors (1e-5 of the field and of g): the robust sigma
  // is the floor, and the fits behave as with real noise.
  Dataset d;
  {
    std::mt19937_64 rng(11);
    ErrorModelBounds bounds;
    bounds.mag_noise_sigma_rel = 1e-5;
    bounds.accel_noise_sigma_mps2 = 1e-5 * kStandardGravity_mps2;
    d.model = random_error_model(rng, bounds);
    d.calibration = simulate_samples(d.model, SiteField{}, paper46_schedule(), 10, &rng);
  }
  ASSERT_EQ(d.calibration.size(), 460u);
  CalibrationOptions options;
  options.outliers.min_sigma_rel = 1e-3;   // field and gravity magnitude channels
  options.outliers.min_sigma_deg = 0.05;   // dip channel
  const double k = options.outliers.k_sigma;
  ASSERT_EQ(k, 6.0);  // the documented default
  for (Method m : kAllMethods) {
    auto data = d.calibration;
    // Field magnitude: scale the raw reading about the offset (the calibrated magnitude scales
    // with it): 0.95 k sigma is kept, 1.05 k sigma is rejected.
    const auto scale_mag = [&](std::size_t i, double rel) {
      data[i].mag_raw_uT = d.model.mag_offset_uT + (1.0 + rel) * (data[i].mag_raw_uT - d.model.mag_offset_uT);
    };
    scale_mag(20, 0.95 * k * 1e-3);
    scale_mag(140, -1.05 * k * 1e-3);
    // Gravity magnitude likewise.
    const auto scale_acc = [&](std::size_t i, double rel) {
      data[i].accel_raw_mps2 =
          d.model.accel_bias_mps2 + (1.0 + rel) * (data[i].accel_raw_mps2 - d.model.accel_bias_mps2);
    };
    scale_acc(60, -0.95 * k * 1e-3);
    scale_acc(80, 1.05 * k * 1e-3);
    const CalibrationOutcome out = calibrate(data, m, options);
    ASSERT_EQ(out.status, FitStatus::ok) << to_string(m) << ": " << out.message;
    EXPECT_FALSE(out.rejected[20]) << to_string(m) << ": field residual 0.95 k sigma must be kept";
    EXPECT_TRUE(out.rejected[140]) << to_string(m) << ": field residual 1.05 k sigma must be rejected";
    EXPECT_FALSE(out.rejected[60]) << to_string(m) << ": gravity residual 0.95 k sigma must be kept";
    EXPECT_TRUE(out.rejected[80]) << to_string(m) << ": gravity residual 1.05 k sigma must be rejected";
    EXPECT_EQ(out.calibration.quality.samples_rejected, 2u) << to_string(m);
  }
  // Dip channel (reference-free methods): rotate a calibrated field reading towards or away
  // from gravity by a known angle, in the plane of both.
  for (Method m : {Method::cia, Method::cia_joint}) {
    auto data = d.calibration;
    const Eigen::Matrix3d q = d.model.true_mag_calibration();
    const auto tilt_dip = [&](std::size_t i, double angle_deg) {
      const Eigen::Vector3d g = -(d.model.true_accel_calibration() * (data[i].accel_raw_mps2 - d.model.accel_bias_mps2)).normalized();
      const Eigen::Vector3d m_cal = q * (data[i].mag_raw_uT - d.model.mag_offset_uT);
      const Eigen::Vector3d axis = m_cal.cross(g).normalized();
      const Eigen::Vector3d turned = Eigen::AngleAxisd(angle_deg * 3.141592653589793 / 180.0, axis) * m_cal;
      data[i].mag_raw_uT = d.model.mag_matrix * turned + d.model.mag_offset_uT;
    };
    tilt_dip(30, 0.95 * k * 0.05);
    tilt_dip(130, -1.05 * k * 0.05);
    const CalibrationOutcome out = calibrate(data, m, options);
    ASSERT_EQ(out.status, FitStatus::ok) << to_string(m) << ": " << out.message;
    EXPECT_FALSE(out.rejected[30]) << to_string(m) << ": dip residual 0.95 k sigma must be kept";
    EXPECT_TRUE(out.rejected[130]) << to_string(m) << ": dip residual 1.05 k sigma must be rejected";
    EXPECT_EQ(out.calibration.quality.samples_rejected, 1u) << to_string(m);
  }
}

// Issue: a three-axis CSV without its roll column gave status ok and a 177 deg heading error
// (reference residual 21.7 uT, predicted heading sigma 86 deg).
TEST(Plausibility, ReferenceAgainstWrongTruthIsImplausibleAndAutomaticFallsBack) {
  for (int seed = 0; seed < 5; ++seed) {
    const Dataset d = make_dataset(700 + seed, 0.002, 10, three_axis_schedule());
    auto no_roll = d.calibration;
    for (auto& s : no_roll) s.truth->roll_deg = 0.0;
    const CalibrationOutcome reference = calibrate(no_roll, Method::reference);
    EXPECT_NE(reference.status, FitStatus::ok) << "seed " << seed;
    if (reference.status == FitStatus::implausible) {
      EXPECT_NE(reference.message.find("implausible"), std::string::npos) << reference.message;
    }
    const CalibrationOutcome automatic = calibrate(no_roll, Method::automatic);
    ASSERT_EQ(automatic.status, FitStatus::ok) << automatic.message;
    EXPECT_EQ(automatic.calibration.method, Method::cia_joint);
    EXPECT_EQ(extra_of(automatic.calibration.quality, "reference_fallback"), 1.0);
    EXPECT_LT(peak_error(automatic.calibration, d.verification), 1.0) << "seed " << seed;
    // With the right truth the reference fit is plausible and chosen.
    const CalibrationOutcome right = calibrate(d.calibration, Method::automatic);
    ASSERT_EQ(right.status, FitStatus::ok);
    EXPECT_EQ(right.calibration.method, Method::reference);
  }
}

TEST(Plausibility, NoPlausibleMethodIsMarked) {
  // Magnetometer and accelerometer from unrelated attitudes: no constant dip, and the encoder
  // truth describes neither.
  const Dataset d = make_dataset(12, 0.002, 10);
  auto scrambled = d.calibration;
  std::mt19937_64 rng(5);
  std::vector<std::size_t> order(scrambled.size());
  for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::shuffle(order.begin(), order.end(), rng);
  for (std::size_t i = 0; i < scrambled.size(); ++i) scrambled[i].mag_raw_uT = d.calibration[order[i]].mag_raw_uT;
  for (Method m : {Method::cia, Method::cia_joint, Method::reference}) {
    const CalibrationOutcome out = calibrate(scrambled, m);
    EXPECT_NE(out.status, FitStatus::ok) << to_string(m);
  }
  const CalibrationOutcome automatic = calibrate(scrambled, Method::automatic);
  EXPECT_EQ(automatic.status, FitStatus::implausible);
  EXPECT_NE(automatic.message.find("no method gives a plausible fit"), std::string::npos) << automatic.message;
  CalibrationOptions off;
  off.plausibility.enabled = false;
  EXPECT_EQ(calibrate(scrambled, Method::cia, off).status, FitStatus::ok);
}

TEST(Plausibility, CleanFitsOfEveryMethodArePlausible) {
  for (int seed = 0; seed < 10; ++seed) {
    for (double sigma : {0.0, 0.002, 0.01}) {
      const Dataset d = make_dataset(800 + seed, sigma, 1);
      for (Method m : kAllMethods) {
        const CalibrationOutcome out = calibrate(d.calibration, m);
        EXPECT_EQ(out.status, FitStatus::ok) << to_string(m) << " sigma " << sigma << ": " << out.message;
      }
    }
  }
}

}  // namespace
}  // namespace compass::calib
