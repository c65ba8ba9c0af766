// The calibration dispatcher: ellipsoid, accelerometer, rotation step, outliers, quality
// (calibration.hpp; docs/calibration.md).
#include "compass/calib/calibration.hpp"

#include <algorithm>
#include <array>
#include <cstdint>
#include <cmath>
#include <cstdio>
#include <functional>
#include <limits>
#include <numbers>
#include <string>

#include <Eigen/Geometry>

#include "compass/calib/accel.hpp"
#include "compass/calib/attitude.hpp"
#include "compass/calib/cia_joint.hpp"
#include "compass/calib/ellipsoid.hpp"
#include "fit_internals.hpp"

namespace compass::calib {

namespace {

using detail::CoverageAccumulator;
using detail::SampleSet;
using detail::Vec3View;

constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr double kRadPerDeg = std::numbers::pi / 180.0;

bool truth_finite(const Attitude& a) {
  return std::isfinite(a.heading_deg) && std::isfinite(a.pitch_deg) && std::isfinite(a.roll_deg);
}

struct FitAttempt {
  FitStatus status = FitStatus::invalid_input;
  std::string message;
  Calibration calibration;
  // Field model of the reference fit (for the against-truth residuals).
  double reference_dip_deg = 0.0;
  double reference_field_uT = 0.0;
  // The magnetometer ellipsoid's root and the field scale of the CIA methods: a cia fit is the
  // start of cia-joint.
  Eigen::Matrix3d G = Eigen::Matrix3d::Identity();
  double scale = 0.0;
};

FitAttempt failure(FitStatus status, std::string message) {
  FitAttempt a;
  a.status = status;
  a.message = std::move(message);
  return a;
}

// Mean and sample standard deviation in one pass: sums of the differences from the first
// value (close to the mean, so the sum of squares loses nothing to cancellation).
class RunningStats {
 public:
  void add(double x) {
    if (count_ == 0) shift_ = x;
    const double d = x - shift_;
    sum_ += d;
    sum_sq_ += d * d;
    ++count_;
  }
  double mean() const { return count_ == 0 ? 0.0 : shift_ + sum_ / static_cast<double>(count_); }
  double std() const {
    if (count_ < 2) return 0.0;
    const auto n = static_cast<double>(count_);
    return std::sqrt(std::max(0.0, (sum_sq_ - sum_ * sum_ / n) / (n - 1.0)));
  }

 private:
  double shift_ = 0.0;
  double sum_ = 0.0;
  double sum_sq_ = 0.0;
  std::size_t count_ = 0;
};

// |v|, also for components beyond sqrt(DBL_MAX) (a 1e300 reading).
double safe_norm(const Eigen::Vector3d& v) {
  const double sq = v.squaredNorm();
  return std::isfinite(sq) ? std::sqrt(sq) : v.stableNorm();
}

// Median of v; reorders v (callers pass a scratch copy or values they no longer need in order).
double median_in_place(std::vector<double>& v) {
  if (v.empty()) return 0.0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  double m = *mid;
  if (v.size() % 2 == 0) m = 0.5 * (m + *std::max_element(v.begin(), mid));
  return m;
}

double rotation_angle_deg(const Eigen::Matrix3d& r) {
  return Eigen::AngleAxisd(Eigen::Matrix3d(r)).angle() * kDegPerRad;
}

// Dip angle (deg) between a calibrated field m (|m| = field) and the gravity direction -a/|a|.
double dip_deg_of(const Eigen::Vector3d& m, double field, const Eigen::Vector3d& a, double gravity) {
  if (!(field > 0.0) || !(gravity > 0.0)) return 0.0;
  return std::asin(std::clamp(-m.dot(a) / (field * gravity), -1.0, 1.0)) * kDegPerRad;
}

// Quality figures over the fitted samples under the final calibration; false (and a failure
// message) when a calibrated accelerometer sample vanishes.
bool fill_quality(const SampleSet& samples, Calibration& cal) {
  Quality& q = cal.quality;
  RunningStats field, gravity, dip;
  CoverageAccumulator mag_cov;
  for (std::size_t i = 0; i < samples.size(); ++i) {
    const Sample& s = samples[i];
    const Eigen::Vector3d m = apply(cal.mag, s.mag_raw_uT);
    const Eigen::Vector3d a = apply(cal.accel, s.accel_raw_mps2);
    const double fm = m.norm();
    const double am = a.norm();
    if (!(am > 0.0)) return false;
    field.add(fm);
    gravity.add(am);
    dip.add(dip_deg_of(m, fm, a, am));
    mag_cov.add(m);
  }
  q.field_magnitude_mean_uT = field.mean();
  q.field_magnitude_std_uT = field.std();
  q.gravity_mean_mps2 = gravity.mean();
  q.gravity_std_mps2 = gravity.std();
  q.dip_mean_deg = dip.mean();
  q.dip_std_deg = dip.std();
  const DirectionCoverage coverage = mag_cov.result();
  q.mag_coverage_isotropy = coverage.isotropy;
  q.mag_coverage_bins = coverage.bin_fraction;
  return true;
}

// Shared end of every fit: finite coefficients, quality figures, the reference fit's field model.
FitAttempt finish_attempt(const SampleSet& samples, Calibration cal, Method method) {
  if (!cal.mag.matrix.allFinite() || !cal.mag.offset_uT.allFinite() || !cal.accel.matrix.allFinite() ||
      !cal.accel.offset_mps2.allFinite()) {
    return failure(FitStatus::invalid_input, "the fit produced non-finite coefficients");
  }
  if (!fill_quality(samples, cal)) return failure(FitStatus::invalid_input, "a calibrated accelerometer sample is zero");
  FitAttempt attempt;
  attempt.status = FitStatus::ok;
  if (method == Method::reference) {
    for (const auto& [name, value] : cal.quality.extra) {
      if (name == "reference_dip_deg") attempt.reference_dip_deg = value;
      if (name == "reference_field_magnitude_uT") attempt.reference_field_uT = value;
    }
  }
  attempt.calibration = std::move(cal);
  return attempt;
}

// cia-joint from a finished cia fit of the same samples: the joint refinement only (the
// ellipsoid, accelerometer and rotation steps are those of the cia fit).
FitAttempt joint_from(const SampleSet& samples, const FitAttempt& cia, const CalibrationOptions& options) {
  Calibration cal = cia.calibration;
  cal.method = Method::cia_joint;
  Quality& q = cal.quality;
  // What only the cia method reports.
  std::erase_if(q.extra, [](const auto& e) { return e.first.starts_with("cia_rotation_sigma_"); });
  CiaJointStart start;
  start.mag_matrix = cal.mag.matrix;
  start.mag_offset_uT = cal.mag.offset_uT;
  start.accel_matrix = cal.accel.matrix;
  start.accel_offset_mps2 = cal.accel.offset_mps2;
  start.accel_columns_observed = cal.accel.columns_observed;
  CiaJointOptions joint_options = options.cia_joint;
  joint_options.roll_known = joint_options.roll_known || options.two_axis_table;
  const CiaJointResult j =
      detail::fit_cia_joint(samples.mag(), samples.accel(), start, cia.scale, options.gravity_mps2, joint_options);
  if (j.status != FitStatus::ok) {
    return failure(j.status, std::string("joint fit (cia-joint) failed: ") + to_string(j.status));
  }
  cal.mag.matrix = j.mag_matrix;
  cal.mag.offset_uT = j.mag_offset_uT;
  cal.accel.matrix = j.accel_matrix;
  cal.accel.offset_mps2 = j.accel_offset_mps2;
  q.rotation_angle_deg = rotation_angle_deg(nearest_rotation(j.mag_matrix * cia.G.inverse()));
  q.iterations += j.iterations;
  q.extra.emplace_back("cia_joint_dip_deg", j.dip_deg);
  q.extra.emplace_back("cia_joint_iterations", j.iterations);
  q.extra.emplace_back("cia_joint_parameters", j.parameters);
  q.extra.emplace_back("cia_joint_cost", j.cost);
  q.extra.emplace_back("cia_joint_start_cost", j.start_cost);
  q.extra.emplace_back("cia_joint_mag_sigma_rel", j.mag_sigma_rel);
  q.extra.emplace_back("cia_joint_accel_sigma_rel", j.accel_sigma_rel);
  if (joint_options.roll_known) {
    q.extra.emplace_back("cia_joint_roll_known", j.roll_known ? 1.0 : 0.0);
    if (j.roll_known) q.extra.emplace_back("cia_joint_silent_residual_rms", j.silent_residual_rms);
    if (j.roll_known_rejected) q.extra.emplace_back("cia_joint_roll_known_rejected", 1.0);
  }
  FitAttempt attempt = finish_attempt(samples, std::move(cal), Method::cia_joint);
  attempt.G = cia.G;
  attempt.scale = cia.scale;
  return attempt;
}

// One fit of the chosen method on the given samples (no outlier handling). `rotations`: body_R_ned
// of every sample's truth (reference method), indexed as samples.all().
FitAttempt fit_once(const SampleSet& samples, Method method, const CalibrationOptions& options,
                    detail::SampleRotations rotations = {}) {
  const std::size_t n = samples.size();
  const double g = options.gravity_mps2;
  const Vec3View mag = samples.mag();
  const Vec3View acc = samples.accel();
  Calibration cal;
  cal.method = method;
  Quality& q = cal.quality;

  // Step 1: magnetometer ellipsoid (Li & Griffiths 2004).
  const EllipsoidFit ellipsoid = detail::fit_ellipsoid(mag);
  if (ellipsoid.status != FitStatus::ok && method != Method::reference) {
    return failure(ellipsoid.status, std::string("magnetometer ellipsoid fit failed: ") + to_string(ellipsoid.status));
  }
  const Eigen::Matrix3d G = calibration_matrix_symmetric(ellipsoid.A);
  const double scale = options.field_magnitude_uT.value_or(ellipsoid.mean_radius);
  if (ellipsoid.status == FitStatus::ok) {
    q.mag_residual_rms = ellipsoid.residual_rms;
    q.mag_condition_number = ellipsoid.condition_number;
    q.extra.emplace_back("mag_radius_min_uT", ellipsoid.radii(0));
    q.extra.emplace_back("mag_radius_max_uT", ellipsoid.radii(2));
  }

  // Step 2: accelerometer.
  CoverageAccumulator accel_coverage;
  for (std::size_t i = 0; i < n; ++i) accel_coverage.add(acc[i]);
  const DirectionCoverage accel_cov = accel_coverage.result();
  q.accel_coverage_isotropy = accel_cov.isotropy;
  q.accel_coverage_bins = accel_cov.bin_fraction;
  AccelFit accel;
  if (method == Method::reference) {
    accel = detail::fit_accel_against_truth(samples, g, rotations);
    q.accel_route = "truth";
  } else if (accel_cov.isotropy >= options.accel_min_isotropy && accel_cov.bin_fraction >= options.accel_min_bins) {
    accel = detail::fit_accel_ellipsoid(acc, g);
    q.accel_route = "ellipsoid";
  } else {
    accel = detail::fit_accel_planar(acc, g, accel_cov, false);  // calibrate() checked every reading
    q.accel_route = "planar";
  }
  if (accel.status != FitStatus::ok) {
    return failure(accel.status, "accelerometer calibration (" + q.accel_route + ") failed: " + to_string(accel.status));
  }
  cal.accel.matrix = accel.matrix;
  cal.accel.offset_mps2 = accel.offset_mps2;
  cal.accel.columns_observed = accel.columns_observed;
  q.accel_residual_rms = accel.residual_rms;
  q.accel_condition_number = accel.condition_number;
  const auto zero_accel = [] { return failure(FitStatus::invalid_input, "a calibrated accelerometer sample is zero"); };
  if (method == Method::ellipsoid || method == Method::reference) {
    for (std::size_t i = 0; i < n; ++i) {
      if (!(apply(cal.accel, acc[i]).norm() > 0.0)) return zero_accel();
    }
  }

  // Step 3: rotation (or the full reference fit).
  FitAttempt cia_start;
  switch (method) {
    case Method::ellipsoid:
      cal.mag.matrix = scale * G;
      cal.mag.offset_uT = ellipsoid.center;
      break;
    case Method::cia_linear:
    case Method::cia:
    case Method::cia_joint: {
      // The rotation step reads h_i = G (m_i - b) and g_i = -a_cal_i / |a_cal_i| through their sums.
      const bool normalize_h = method == Method::cia_linear ? options.cia_linear.normalize_h : options.cia_so3.normalize_h;
      const Method solver = method == Method::cia_linear ? method : Method::cia;
      const auto cia_failed = [&](FitStatus status) {
        return failure(status, std::string("constant intersection angle (") + to_string(solver) +
                                   ") failed: " + to_string(status));
      };
      detail::CiaMoments moments;
      for (std::size_t i = 0; i < n; ++i) {
        const Eigen::Vector3d a = apply(cal.accel, acc[i]);
        const double a_norm = a.norm();
        if (!(a_norm > 0.0)) return zero_accel();
        const Eigen::Vector3d h = G * (mag[i] - ellipsoid.center);
        const double h_norm = h.norm();
        if (!h.allFinite() || !(h_norm > 1e-12)) return cia_failed(FitStatus::invalid_input);
        const Eigen::Vector3d direction = h / h_norm;
        moments.add(normalize_h ? direction : h, -a / a_norm, direction);
      }
      moments.finish();
      const CiaResult r = method == Method::cia_linear ? detail::solve_cia_linear(moments, options.cia_linear)
                                                       : detail::solve_cia_so3(moments, options.cia_so3);
      if (r.status != FitStatus::ok) return cia_failed(r.status);
      cal.mag.matrix = scale * r.R * G;
      cal.mag.offset_uT = ellipsoid.center;
      q.rotation_condition_number = r.condition_number;
      q.rotation_angle_deg = rotation_angle_deg(r.R);
      q.lambda = r.lambda;
      q.iterations = r.iterations;
      q.singular_values.assign(r.singular_values.data(), r.singular_values.data() + r.singular_values.size());
      q.extra.emplace_back("cia_dot_c", r.dot_c);
      q.extra.emplace_back("cia_residual_rms", r.residual_rms);
      q.extra.emplace_back("cia_rank", r.rank);
      if (method == Method::cia) {
        for (int k = 0; k < 3; ++k) {
          q.extra.emplace_back(std::string("cia_rotation_sigma_") + "xyz"[k] + "_deg", r.rotation_sigma_deg(k));
        }
      }
      break;
    }
    case Method::reference: {
      ReferenceFitOptions ro = options.reference;
      ro.north_offset_deg = options.north_offset_deg;
      if (options.field_magnitude_uT) ro.field_magnitude_uT = *options.field_magnitude_uT;
      const ReferenceFitResult r = detail::fit_reference(samples, ro, rotations);
      if (r.status != FitStatus::ok) {
        return failure(r.status, std::string("reference fit against encoder truth failed: ") + to_string(r.status));
      }
      cal.mag.matrix = r.Q;
      cal.mag.offset_uT = r.offset_uT;
      q.rotation_condition_number = r.condition_number;
      q.iterations = r.iterations;
      q.predicted_heading_sigma_deg = r.predicted_heading_sigma_deg;
      q.dip_sigma_deg = r.dip_sigma_deg;
      q.noise_sigma_uT = r.noise_sigma_uT;
      if (ellipsoid.status == FitStatus::ok) q.rotation_angle_deg = rotation_angle_deg(nearest_rotation(r.Q * G.inverse()));
      q.extra.emplace_back("reference_residual_rms_uT", r.residual_rms_uT);
      q.extra.emplace_back("reference_dip_deg", r.dip_deg);
      q.extra.emplace_back("reference_field_magnitude_uT", r.field_magnitude_uT);
      q.extra.emplace_back("reference_north_offset_deg", r.north_offset_deg);
      q.extra.emplace_back("reference_north_offset_sigma_deg", r.north_offset_sigma_deg);
      q.extra.emplace_back("reference_offset_sigma_max_uT", r.offset_sigma_uT.maxCoeff());
      q.extra.emplace_back("predicted_heading_sigma_rms_deg", r.predicted_heading_sigma_rms_deg);
      q.extra.emplace_back("reference_samples_downweighted", r.samples_downweighted);
      break;
    }
    case Method::automatic:
      return failure(FitStatus::invalid_input, "automatic is not a fit");
  }
  if (method == Method::cia_joint) {
    FitAttempt cia;
    cia.calibration = std::move(cal);
    cia.calibration.method = Method::cia;
    cia.G = G;
    cia.scale = scale;
    return joint_from(samples, cia, options);
  }
  FitAttempt attempt = finish_attempt(samples, std::move(cal), method);
  attempt.G = G;
  attempt.scale = scale;
  return attempt;
}

// Residual channels of a sample under a fitted calibration, with their sigma floors:
// calibrated field magnitude and gravity magnitude (relative to their means), dip angle; for
// the reference method also the distance from the encoder's prediction (a sample taken while
// the table moved agrees with itself but not with the encoder).
constexpr int kMaxChannels = 5;

// The distance of a sample from the encoder's prediction is the norm of a 3-D Gaussian error:
// chi-distributed, with a long right tail that a median/MAD rule on |e| cuts too early (clean
// samples were rejected). |e|^(2/3) = (|e|^2)^(1/3) is close to Gaussian (Wilson and
// Hilferty 1931), so the same k-sigma rule applies to it.
double gaussianised_norm(double norm) { return std::cbrt(norm * norm); }

// Channel 2 is evaluated as the sine of the dip (asin is the costliest operation of a score);
// outlier_scores turns it into the angle where the angle matters.
constexpr std::size_t kDipSine = 2;

class Channels {
 public:
  // rotations: body_R_ned of each sample's truth at the encoder heading (reference method).
  Channels(const FitAttempt& fit, Method method, const CalibrationOptions& options, detail::SampleRotations rotations)
      : cal_(fit.calibration), reference_(method == Method::reference), gravity_(options.gravity_mps2), rotations_(rotations) {
    field_mean_ = cal_.quality.field_magnitude_mean_uT > 0.0 ? cal_.quality.field_magnitude_mean_uT : 1.0;
    gravity_mean_ = cal_.quality.gravity_mean_mps2 > 0.0 ? cal_.quality.gravity_mean_mps2 : 1.0;
    field_ref_ = fit.reference_field_uT > 0.0 ? fit.reference_field_uT : field_mean_;
    // The field seen from the encoder's heading zero: body_R_ned(heading + offset) =
    // body_R_ned(heading) * body_R_ned(offset, 0, 0).
    m_ned_ = body_R_ned(Attitude{options.north_offset_deg, 0.0, 0.0}) *
             (field_ref_ * Eigen::Vector3d(std::cos(fit.reference_dip_deg * kRadPerDeg), 0.0,
                                           std::sin(fit.reference_dip_deg * kRadPerDeg)));
    floors_ = {options.outliers.min_sigma_rel, options.outliers.min_sigma_rel, options.outliers.min_sigma_deg, 0.0, 0.0};
    if (reference_) {
      // Floor carried through the transform so that, as in the other channels, a distance of
      // k_sigma floors is exactly at the threshold when the noise is below the floor.
      const double k = std::max(options.outliers.k_sigma, 1e-9);
      const double floor = gaussianised_norm(k * options.outliers.min_sigma_rel) / k;
      floors_[3] = floor;
      floors_[4] = floor;
    }
  }
  int count() const { return reference_ ? 5 : 3; }
  double floor(int c) const { return floors_[static_cast<std::size_t>(c)]; }
  void evaluate(const Sample& s, std::size_t i, std::array<double, kMaxChannels>& out) const {
    const Eigen::Vector3d m = apply(cal_.mag, s.mag_raw_uT);
    const Eigen::Vector3d a = apply(cal_.accel, s.accel_raw_mps2);
    const double fm = m.norm();
    const double am = a.norm();
    out[0] = fm / field_mean_ - 1.0;
    out[1] = am / gravity_mean_ - 1.0;
    out[2] = fm > 0.0 && am > 0.0 ? std::clamp(-m.dot(a) / (fm * am), -1.0, 1.0) : 0.0;  // sin(dip): see kDipSine
    if (!reference_) return;
    const Eigen::Matrix3d r = rotations_.empty() ? body_R_ned(*s.truth) : rotations_[i];
    out[3] = gaussianised_norm((m - r * m_ned_).norm() / field_ref_);
    out[4] = gaussianised_norm((a - r * Eigen::Vector3d(0.0, 0.0, -gravity_)).norm() / gravity_);
  }

 private:
  const Calibration& cal_;
  bool reference_;
  double gravity_;
  detail::SampleRotations rotations_;
  double field_mean_ = 1.0;
  double gravity_mean_ = 1.0;
  double field_ref_ = 1.0;
  Eigen::Vector3d m_ned_ = Eigen::Vector3d::Zero();
  std::array<double, kMaxChannels> floors_{};
};

// Outlier scores (docs/calibration.md): max over channels of |r - median| / (k * max(1.4826
// MAD, floor)), median and MAD taken over the currently kept samples only. Above
// kMedianSamples kept samples the median and MAD come from every k-th kept sample (at least
// kMedianSamples of them): their sampling error is then ~2 % of sigma, and the cost no longer
// grows with N.
constexpr std::size_t kMedianSamples = 8192;

struct Scores {
  /// Samples over the threshold (score > 1, or not a number), with their scores (+inf for NaN).
  std::vector<std::pair<std::size_t, double>> over;
  /// Every sample's score (NaN as +inf), when asked for.
  std::vector<double> all;
};

Scores outlier_scores(const Channels& channels, std::span<const Sample> samples, const std::vector<bool>& kept,
                      double k_sigma, bool want_all) {
  const std::size_t n = kept.size();
  const int nc = channels.count();
  const auto kept_count = static_cast<std::size_t>(std::count(kept.begin(), kept.end(), true));
  const std::size_t stride = std::max<std::size_t>(1, kept_count / kMedianSamples);
  std::array<std::vector<double>, kMaxChannels> values;
  for (int c = 0; c < nc; ++c) values[static_cast<std::size_t>(c)].reserve(kept_count / stride + 1);
  std::array<double, kMaxChannels> r{};
  const auto dip_deg = [](double sine) { return std::asin(sine) * kDegPerRad; };
  // Without subsampling every kept sample is evaluated twice: the first evaluation is kept.
  std::vector<std::array<double, kMaxChannels>> evaluated(stride == 1 ? n : 0);
  std::size_t k = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (!kept[i] || k++ % stride != 0) continue;
    channels.evaluate(samples[i], i, r);
    if (stride == 1) evaluated[i] = r;
    r[kDipSine] = dip_deg(r[kDipSine]);
    for (int c = 0; c < nc; ++c) values[static_cast<std::size_t>(c)].push_back(r[static_cast<std::size_t>(c)]);
  }
  std::array<double, kMaxChannels> median{};
  std::array<double, kMaxChannels> inv_width{};
  for (int c = 0; c < nc; ++c) {
    auto& v = values[static_cast<std::size_t>(c)];
    const double med = median_in_place(v);
    for (double& x : v) x = std::abs(x - med);
    const double sigma = std::max(1.4826 * median_in_place(v), channels.floor(c));
    median[static_cast<std::size_t>(c)] = med;
    inv_width[static_cast<std::size_t>(c)] = 1.0 / (k_sigma * sigma);
  }
  // Dip angles within the threshold of the median: sines within [sin(lo), sin(hi)] (asin is
  // increasing). Only the others, and every sample when all scores are wanted, need the angle.
  const double dip_width = 1.0 / inv_width[kDipSine];
  const double sine_lo = std::sin(std::max(-90.0, median[kDipSine] - dip_width) / kDegPerRad);
  const double sine_hi = std::sin(std::min(90.0, median[kDipSine] + dip_width) / kDegPerRad);
  Scores scores;
  if (want_all) scores.all.resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    if (stride == 1 && kept[i]) {
      r = evaluated[i];
    } else {
      channels.evaluate(samples[i], i, r);
    }
    double score = 0.0;
    for (int c = 0; c < nc; ++c) {
      const auto cc = static_cast<std::size_t>(c);
      if (cc == kDipSine) {
        if (!want_all && r[cc] > sine_lo && r[cc] < sine_hi) continue;  // at most 1
        r[cc] = dip_deg(r[cc]);
      }
      score = std::max(score, std::abs(r[cc] - median[cc]) * inv_width[cc]);
      if (std::isnan(r[cc])) score = std::numeric_limits<double>::infinity();
    }
    if (want_all) scores.all[i] = score;
    if (!(score <= 1.0)) scores.over.emplace_back(i, score);
  }
  return scores;
}

// Robust centre of the raw magnetometer readings: a sphere fitted by iteratively reweighted
// least squares (Cauchy weights on the radial residual, scale from its MAD), started from the
// componentwise median after dropping readings more than 3 median radii away. The componentwise
// median alone can be 40 uT off on a two-axis schedule (the field points down most of the
// time); the sphere centre is within the few uT that soft iron and scale errors allow.
// Large inputs are subsampled (every k-th reading, at most ~2048): it is only a start.
Eigen::Vector3d robust_sphere_centre(std::span<const Sample> samples) {
  const std::size_t stride = std::max<std::size_t>(1, samples.size() / 2048);
  std::vector<Eigen::Vector3d> m;
  m.reserve(samples.size() / stride + 1);
  for (std::size_t i = 0; i < samples.size(); i += stride) m.push_back(samples[i].mag_raw_uT);
  std::vector<double> x(m.size()), y(m.size()), z(m.size());
  for (std::size_t i = 0; i < m.size(); ++i) {
    x[i] = m[i].x();
    y[i] = m[i].y();
    z[i] = m[i].z();
  }
  Eigen::Vector3d centre(median_in_place(x), median_in_place(y), median_in_place(z));
  std::vector<double>& r = x;  // reused
  std::vector<double>& r_sorted = y;
  for (std::size_t i = 0; i < m.size(); ++i) r[i] = safe_norm(m[i] - centre);
  r_sorted = r;
  const double r0 = median_in_place(r_sorted);
  if (!(r0 > 0.0) || !std::isfinite(r0)) return centre;
  std::vector<Eigen::Vector3d> near;
  near.reserve(m.size());
  for (std::size_t i = 0; i < m.size(); ++i) {
    if (r[i] <= 3.0 * r0) near.push_back((m[i] - centre) / r0);  // scaled to ~unit radius
  }
  if (near.size() < 10) return centre;
  // |y|^2 = 2 c . y + k, k = R^2 - |c|^2, weighted.
  std::vector<double> w(near.size(), 1.0);
  std::vector<double> e(near.size());
  std::vector<double>& abs_e = z;
  abs_e.resize(near.size());
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (int it = 0; it < 4; ++it) {
    Eigen::Matrix4d normal = Eigen::Matrix4d::Zero();
    Eigen::Vector4d rhs = Eigen::Vector4d::Zero();
    for (std::size_t i = 0; i < near.size(); ++i) {
      const Eigen::Vector4d row(2.0 * near[i].x(), 2.0 * near[i].y(), 2.0 * near[i].z(), 1.0);
      normal += w[i] * row * row.transpose();
      rhs += w[i] * near[i].squaredNorm() * row;
    }
    const Eigen::Vector4d sol = normal.ldlt().solve(rhs);
    const double radius_sq = sol(3) + sol.head<3>().squaredNorm();
    if (!sol.allFinite() || !(radius_sq > 0.0)) break;
    c = sol.head<3>();
    const double radius = std::sqrt(radius_sq);
    for (std::size_t i = 0; i < near.size(); ++i) e[i] = (near[i] - c).norm() - radius;
    for (std::size_t i = 0; i < e.size(); ++i) abs_e[i] = std::abs(e[i]);
    const double scale = std::max(1.4826 * median_in_place(abs_e), 1e-3);
    for (std::size_t i = 0; i < near.size(); ++i) {
      const double u = e[i] / (2.5 * scale);
      w[i] = 1.0 / (1.0 + u * u);
    }
  }
  return centre + r0 * c;
}

// Robust start: samples whose raw magnetometer distance from the robust centre, or raw
// accelerometer magnitude, is more than `fraction` away from the median of those are gross
// (a spike of hundreds of uT, 1e30) and stay out of the first fit. Real data (soft iron and
// scale errors of a few percent) stay within about 10 % of the median radius; the rounds that
// follow judge every sample against a fit again.
std::vector<bool> robust_start(std::span<const Sample> samples, double fraction, double accel_fraction,
                               std::size_t max_rejected) {
  const std::size_t n = samples.size();
  std::vector<bool> kept(n, true);
  if (!(fraction > 0.0) || !(accel_fraction > 0.0) || max_rejected == 0) return kept;
  const Eigen::Vector3d centre = robust_sphere_centre(samples);
  // Medians from at most ~4096 readings (a strided subsample): only a gross screen.
  const std::size_t stride = std::max<std::size_t>(1, n / 4096);
  std::vector<double> radius, accel;
  radius.reserve(n / stride + 1);
  accel.reserve(n / stride + 1);
  for (std::size_t i = 0; i < n; i += stride) {
    radius.push_back(safe_norm(samples[i].mag_raw_uT - centre));
    accel.push_back(safe_norm(samples[i].accel_raw_mps2));
  }
  const double radius_median = median_in_place(radius);
  const double accel_median = median_in_place(accel);
  if (!(radius_median > 0.0) || !(accel_median > 0.0) || !std::isfinite(radius_median) || !std::isfinite(accel_median)) {
    return kept;
  }
  std::vector<std::pair<double, std::size_t>> gross;
  for (std::size_t i = 0; i < n; ++i) {
    const double r = safe_norm(samples[i].mag_raw_uT - centre);
    const double a = safe_norm(samples[i].accel_raw_mps2);
    const double score =
        std::max(std::abs(r / radius_median - 1.0) / fraction, std::abs(a / accel_median - 1.0) / accel_fraction);
    if (!(score <= 1.0)) gross.emplace_back(std::isfinite(score) ? score : std::numeric_limits<double>::max(), i);
  }
  std::sort(gross.begin(), gross.end(), [](const auto& a, const auto& b) { return a.first > b.first; });
  if (gross.size() > max_rejected) gross.resize(max_rejected);
  for (const auto& g : gross) kept[g.second] = false;
  return kept;
}

std::string format_line(const char* format, double a, double b, double c = 0.0) {
  char buffer[256];
  std::snprintf(buffer, sizeof buffer, format, a, b, c);
  return buffer;
}

double extra_value(const Quality& q, const std::string& name, double fallback = 0.0) {
  for (const auto& [key, value] : q.extra) {
    if (key == name) return value;
  }
  return fallback;
}

// Empty when the fit is plausible; else one line saying which figure is beyond its threshold.
std::string implausibility(const Calibration& cal, const PlausibilityOptions& o) {
  if (!o.enabled) return {};
  const Quality& q = cal.quality;
  const double field_sd = q.field_magnitude_mean_uT > 0.0 ? q.field_magnitude_std_uT / q.field_magnitude_mean_uT
                                                          : std::numeric_limits<double>::infinity();
  if (!(field_sd <= o.max_field_sd_rel)) {
    return format_line("calibrated field magnitude varies by %.3g %% (sd/mean), more than %.3g %%", 100.0 * field_sd,
                       100.0 * o.max_field_sd_rel);
  }
  const double gravity_sd =
      q.gravity_mean_mps2 > 0.0 ? q.gravity_std_mps2 / q.gravity_mean_mps2 : std::numeric_limits<double>::infinity();
  if (!(gravity_sd <= o.max_gravity_sd_rel)) {
    return format_line("calibrated gravity magnitude varies by %.3g %% (sd/mean), more than %.3g %%", 100.0 * gravity_sd,
                       100.0 * o.max_gravity_sd_rel);
  }
  // The ellipsoid method leaves the misalignment rotation in: its dip spread is not a residual.
  if (cal.method != Method::ellipsoid && !(q.dip_std_deg <= o.max_dip_sd_deg)) {
    return format_line("dip angle varies by %.3g deg (sd), more than %.3g deg", q.dip_std_deg, o.max_dip_sd_deg);
  }
  if (cal.method == Method::reference) {
    const double noise_uT = std::max(q.mag_residual_rms, o.noise_floor_rel) * q.field_magnitude_mean_uT;
    const double residual_uT = extra_value(q, "reference_residual_rms_uT");
    if (!(residual_uT <= o.max_reference_residual_ratio * noise_uT)) {
      return format_line(
          "residual against encoder truth %.3g uT is %.3g times the noise (%.3g uT): the attitudes do not describe "
          "the data",
          residual_uT, residual_uT / noise_uT, noise_uT);
    }
    if (!(q.predicted_heading_sigma_deg <= o.max_predicted_heading_sigma_deg)) {
      return format_line("predicted heading sigma %.3g deg exceeds %.3g deg", q.predicted_heading_sigma_deg,
                         o.max_predicted_heading_sigma_deg);
    }
  }
  return {};
}

// The outlier procedure of one method (calibration.hpp, OutlierOptions), its final fit and the
// samples that fit used.
struct Procedure {
  CalibrationOutcome outcome;
  FitAttempt best;
};

Procedure run_procedure(std::span<const Sample> samples, Method method, const CalibrationOptions& options) {
  // cia-joint weighs every residual by the noise: a spike left in would pull all parameters at
  // once. Its samples are therefore those the robust cia procedure keeps, and its first fit
  // starts from that procedure's cia fit; its own rounds then judge every sample again against
  // the joint fit.
  Procedure cia;
  bool from_cia = false;
  if (method == Method::cia_joint && options.outliers.enabled) {
    CalibrationOptions cia_options = options;
    cia_options.plausibility.enabled = false;
    cia = run_procedure(samples, Method::cia, cia_options);
    from_cia = cia.outcome.status == FitStatus::ok;
  }
  Procedure result;
  CalibrationOutcome& outcome = result.outcome;
  const std::size_t n = samples.size();
  outcome.rejected.assign(n, false);
  outcome.calibration.method = method;
  outcome.calibration.quality.samples_total = n;

  const auto max_rejected =
      static_cast<std::size_t>(std::floor(std::clamp(options.outliers.max_rejected_fraction, 0.0, 1.0) *
                                          static_cast<double>(n)));
  std::vector<bool> kept(n, true);
  bool concentrated = false;
  if (from_cia) {
    for (std::size_t i = 0; i < n; ++i) kept[i] = !cia.outcome.rejected[i];
    concentrated = true;  // already done by the cia pass
  } else if (options.outliers.enabled) {
    kept = robust_start(samples, options.outliers.gross_fraction, options.outliers.accel_gross_fraction, max_rejected);
  }
  const bool screened = std::find(kept.begin(), kept.end(), false) != kept.end();
  FitAttempt& best = result.best;
  const int rounds = options.outliers.enabled ? std::max(0, options.outliers.max_rounds) : 0;
  std::vector<std::uint32_t> index;
  const auto subset_of = [&](const std::vector<bool>& which) {
    if (std::find(which.begin(), which.end(), false) == which.end()) return SampleSet(samples);
    index.clear();
    for (std::size_t i = 0; i < n; ++i) {
      if (which[i]) index.push_back(static_cast<std::uint32_t>(i));
    }
    return SampleSet(samples, index);
  };
  // The reference method reads every sample's encoder attitude in each fit and round: once.
  std::vector<Eigen::Matrix3d> rotations;
  if (method == Method::reference) {
    rotations.reserve(n);
    for (const Sample& s : samples) rotations.push_back(body_R_ned(*s.truth));
  }
  const auto fit_kept = [&](const std::vector<bool>& which) {
    return fit_once(subset_of(which), method, options, rotations);
  };
  const auto scores_of = [&](const FitAttempt& fit, const std::vector<bool>& which, bool want_all) {
    return outlier_scores(Channels(fit, method, options, rotations), samples, which, options.outliers.k_sigma,
                          want_all);
  };
  for (int round = 0;; ++round) {
    FitAttempt attempt =
        round == 0 && from_cia ? joint_from(subset_of(kept), cia.best, options) : fit_kept(kept);
    if (attempt.status != FitStatus::ok) {
      if (round == 0) {
        outcome.status = attempt.status;
        outcome.message = attempt.message;
        return result;
      }
      break;  // keep the previous round's fit and its rejections
    }
    best = std::move(attempt);
    for (std::size_t i = 0; i < n; ++i) outcome.rejected[i] = !kept[i];
    if (round >= rounds || max_rejected == 0) break;
    // Every sample, rejected ones included, is judged against the current fit, so a sample
    // rejected because an outlier distorted the first fit comes back once the fit is clean.
    // A few tail samples of clean data (or a lone spike) need no concentration: the rounds
    // below handle them. Gross samples or more than 1 % over the threshold do.
    Scores scores = scores_of(best, kept, false);
    if (!concentrated && (screened || scores.over.size() * 100 > n)) {
      // Contaminated data: several outliers bend the first fit and inflate the MAD of every
      // residual, so some hide below the threshold. Concentration steps (as in least trimmed
      // squares) refit on the samples with the lowest scores, leaving out as many as may be
      // rejected, until that set is stable; the rounds below then start from a clean fit and
      // bring every good sample back.
      concentrated = true;
      const std::size_t suspect =
          static_cast<std::size_t>(std::count(kept.begin(), kept.end(), false)) + scores.over.size();
      scores = scores_of(best, kept, true);
      // The largest trim whose fits succeed: as many as may be rejected first, then half of
      // that, then twice the suspects (leaving out every pitch +-90 sample can make a two-axis
      // accelerometer fit degenerate).
      std::vector<std::size_t> trims{max_rejected, max_rejected / 2, std::min(max_rejected, 2 * suspect + 1)};
      std::sort(trims.begin(), trims.end(), std::greater<>());
      trims.erase(std::unique(trims.begin(), trims.end()), trims.end());
      for (const std::size_t trim : trims) {
        if (trim == 0) continue;
        std::vector<bool> trial_kept = kept;
        Scores trial_scores = scores;
        FitAttempt trial_best;
        bool fitted = false;
        for (int step = 0; step < 4; ++step) {
          const std::vector<double>& trial_score = trial_scores.all;
          std::vector<std::size_t> by_score(n);
          for (std::size_t i = 0; i < n; ++i) by_score[i] = i;
          std::stable_sort(by_score.begin(), by_score.end(),
                           [&](std::size_t a, std::size_t b) { return trial_score[a] < trial_score[b]; });
          std::vector<bool> core(n, false);
          for (std::size_t k = 0; k < n - trim; ++k) core[by_score[k]] = true;
          if (core == trial_kept) break;
          FitAttempt trimmed = fit_kept(core);
          if (trimmed.status != FitStatus::ok) break;
          fitted = true;
          trial_kept = std::move(core);
          trial_best = std::move(trimmed);
          trial_scores = scores_of(trial_best, trial_kept, true);
        }
        if (!fitted) continue;
        kept = std::move(trial_kept);
        best = std::move(trial_best);
        scores = std::move(trial_scores);
        break;
      }
    }
    std::vector<std::pair<std::size_t, double>>& order = scores.over;
    std::sort(order.begin(), order.end(), [](const auto& a, const auto& b) { return a.second > b.second; });
    if (order.size() > max_rejected) order.resize(max_rejected);
    std::vector<bool> next(n, true);
    for (const auto& o : order) next[o.first] = false;
    if (next == kept) {
      for (std::size_t i = 0; i < n; ++i) outcome.rejected[i] = !kept[i];
      break;
    }
    kept = std::move(next);
  }
  outcome.calibration = best.calibration;
  Quality& q = outcome.calibration.quality;
  q.samples_total = n;
  q.samples_rejected = static_cast<std::size_t>(std::count(outcome.rejected.begin(), outcome.rejected.end(), true));
  q.samples_used = n - q.samples_rejected;
  const std::string why = implausibility(outcome.calibration, options.plausibility);
  if (!why.empty()) {
    outcome.status = FitStatus::implausible;
    outcome.message = std::string(to_string(method)) + " fit is implausible: " + why;
    return result;
  }
  outcome.status = FitStatus::ok;
  return result;
}

CalibrationOutcome calibrate_with(std::span<const Sample> samples, Method method, const CalibrationOptions& options) {
  return run_procedure(samples, method, options).outcome;
}

}  // namespace

std::optional<Method> parse_method(std::string_view name) {
  for (Method m : {Method::ellipsoid, Method::cia_linear, Method::cia, Method::cia_joint, Method::reference,
                   Method::automatic}) {
    if (name == to_string(m)) return m;
  }
  if (name == "auto") return Method::automatic;
  return std::nullopt;
}

Eigen::Vector3d apply(const MagCalibration& calibration, const Eigen::Vector3d& mag_raw_uT) {
  return calibration.matrix * (mag_raw_uT - calibration.offset_uT);
}

Eigen::Vector3d apply(const AccelCalibration& calibration, const Eigen::Vector3d& accel_raw_mps2) {
  return calibration.matrix * (accel_raw_mps2 - calibration.offset_mps2);
}

CalibrationOutcome calibrate(std::span<const Sample> samples, Method method, const CalibrationOptions& options) {
  CalibrationOutcome outcome;
  outcome.rejected.assign(samples.size(), false);
  outcome.calibration.quality.samples_total = samples.size();
  if (!(options.gravity_mps2 > 0.0) || !std::isfinite(options.gravity_mps2) ||
      (options.field_magnitude_uT && !(*options.field_magnitude_uT > 0.0 && std::isfinite(*options.field_magnitude_uT)))) {
    outcome.status = FitStatus::invalid_input;
    outcome.message = "gravity and field magnitude must be positive and finite";
    return outcome;
  }
  if (samples.size() < 10) {
    outcome.status = FitStatus::too_few_samples;
    outcome.message = "need at least 10 samples, got " + std::to_string(samples.size());
    return outcome;
  }
  bool all_truth = true;
  for (std::size_t i = 0; i < samples.size(); ++i) {
    const Sample& s = samples[i];
    if (!s.mag_raw_uT.allFinite() || !s.accel_raw_mps2.allFinite()) {
      outcome.status = FitStatus::invalid_input;
      outcome.message = "sample " + std::to_string(i) + " has a non-finite reading";
      return outcome;
    }
    if (!s.truth) {
      all_truth = false;
    } else if (!truth_finite(*s.truth)) {
      outcome.status = FitStatus::invalid_input;
      outcome.message = "sample " + std::to_string(i) + " has a non-finite encoder attitude";
      return outcome;
    }
  }
  if (method == Method::reference && !all_truth) {
    outcome.status = FitStatus::invalid_input;
    outcome.message = "the reference method needs encoder truth on every sample";
    return outcome;
  }
  if (method == Method::automatic) {
    // reference when the encoder truth describes the data (plausible fit), else the
    // reference-free cia-joint (and cia if that fails); implausible when nothing is plausible.
    CalibrationOutcome reference;
    if (all_truth) {
      reference = calibrate_with(samples, Method::reference, options);
      if (reference.status == FitStatus::ok) return reference;
    }
    CalibrationOutcome free = calibrate_with(samples, Method::cia_joint, options);
    if (free.status != FitStatus::ok && free.status != FitStatus::implausible) {
      CalibrationOutcome cia = calibrate_with(samples, Method::cia, options);
      if (cia.status == FitStatus::ok || cia.status == FitStatus::implausible) {
        cia.calibration.quality.extra.emplace_back("cia_joint_fallback", 1.0);
        free = std::move(cia);
      }
    }
    if (all_truth) {
      free.calibration.quality.extra.emplace_back("reference_fallback", 1.0);
      if (reference.status == FitStatus::implausible) {
        free.calibration.quality.extra.emplace_back("reference_implausible", 1.0);
        free.calibration.quality.extra.emplace_back("reference_residual_rms_uT",
                                                    extra_value(reference.calibration.quality, "reference_residual_rms_uT"));
        free.calibration.quality.extra.emplace_back("reference_predicted_heading_sigma_deg",
                                                    reference.calibration.quality.predicted_heading_sigma_deg);
      }
      if (free.status == FitStatus::implausible && reference.status == FitStatus::implausible) {
        free.message = "no method gives a plausible fit: " + reference.message + "; " + free.message;
      }
    }
    return free;
  }
  return calibrate_with(samples, method, options);
}

}  // namespace compass::calib
