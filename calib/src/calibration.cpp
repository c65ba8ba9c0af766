// The calibration dispatcher: ellipsoid, accelerometer, rotation step, outliers, quality
// (calibration.hpp; docs/calibration.md).
#include "compass/calib/calibration.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <string>

#include <Eigen/Geometry>

#include "compass/calib/accel.hpp"
#include "compass/calib/attitude.hpp"
#include "compass/calib/ellipsoid.hpp"

namespace compass::calib {

namespace {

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
};

FitAttempt failure(FitStatus status, std::string message) {
  FitAttempt a;
  a.status = status;
  a.message = std::move(message);
  return a;
}

double mean_of(const std::vector<double>& v) {
  double s = 0.0;
  for (double x : v) s += x;
  return v.empty() ? 0.0 : s / static_cast<double>(v.size());
}

double std_of(const std::vector<double>& v, double mean) {
  if (v.size() < 2) return 0.0;
  double s = 0.0;
  for (double x : v) s += (x - mean) * (x - mean);
  return std::sqrt(s / static_cast<double>(v.size() - 1));
}

double median_of(std::vector<double> v) {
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

// One fit of the chosen method on the given samples (no outlier handling).
FitAttempt fit_once(std::span<const Sample> samples, Method method, const CalibrationOptions& options) {
  const std::size_t n = samples.size();
  const double g = options.gravity_mps2;
  std::vector<Eigen::Vector3d> mag(n);
  std::vector<Eigen::Vector3d> acc(n);
  for (std::size_t i = 0; i < n; ++i) {
    mag[i] = samples[i].mag_raw_uT;
    acc[i] = samples[i].accel_raw_mps2;
  }
  Calibration cal;
  cal.method = method;
  Quality& q = cal.quality;

  // Step 1: magnetometer ellipsoid (Li & Griffiths 2004).
  const EllipsoidFit ellipsoid = fit_ellipsoid(mag);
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
  const DirectionCoverage accel_cov = direction_coverage(acc);
  q.accel_coverage_isotropy = accel_cov.isotropy;
  q.accel_coverage_bins = accel_cov.bin_fraction;
  AccelFit accel;
  if (method == Method::reference) {
    accel = fit_accel_against_truth(samples, g);
    q.accel_route = "truth";
  } else if (accel_cov.isotropy >= options.accel_min_isotropy && accel_cov.bin_fraction >= options.accel_min_bins) {
    accel = fit_accel_ellipsoid(acc, g);
    q.accel_route = "ellipsoid";
  } else {
    accel = fit_accel_planar(acc, g);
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

  std::vector<Eigen::Vector3d> g_body(n);
  for (std::size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d a = apply(cal.accel, acc[i]);
    const double norm = a.norm();
    if (!(norm > 0.0)) return failure(FitStatus::invalid_input, "a calibrated accelerometer sample is zero");
    g_body[i] = -a / norm;
  }

  // Step 3: rotation (or the full reference fit).
  switch (method) {
    case Method::ellipsoid:
    case Method::automatic: {
      cal.method = Method::ellipsoid;
      cal.mag.matrix = scale * G;
      cal.mag.offset_uT = ellipsoid.center;
      break;
    }
    case Method::cia_linear:
    case Method::cia: {
      std::vector<Eigen::Vector3d> h(n);
      for (std::size_t i = 0; i < n; ++i) h[i] = G * (mag[i] - ellipsoid.center);
      const CiaResult r = method == Method::cia_linear ? solve_cia_linear(h, g_body, options.cia_linear)
                                                       : solve_cia_so3(h, g_body, options.cia_so3);
      if (r.status != FitStatus::ok) {
        return failure(r.status, std::string("constant intersection angle (") + to_string(method) +
                                     ") failed: " + to_string(r.status));
      }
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
      const ReferenceFitResult r = fit_reference(samples, ro);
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
  }
  if (!cal.mag.matrix.allFinite() || !cal.mag.offset_uT.allFinite() || !cal.accel.matrix.allFinite() ||
      !cal.accel.offset_mps2.allFinite()) {
    return failure(FitStatus::invalid_input, "the fit produced non-finite coefficients");
  }

  // Quality and residual channels over the fitted samples.
  std::vector<double> field(n), gravity(n), dip(n);
  std::vector<Eigen::Vector3d> m_cal(n);
  for (std::size_t i = 0; i < n; ++i) {
    m_cal[i] = apply(cal.mag, mag[i]);
    field[i] = m_cal[i].norm();
    gravity[i] = apply(cal.accel, acc[i]).norm();
    const double s = field[i] > 0.0 ? std::clamp(m_cal[i].dot(g_body[i]) / field[i], -1.0, 1.0) : 0.0;
    dip[i] = std::asin(s) * kDegPerRad;
  }
  q.field_magnitude_mean_uT = mean_of(field);
  q.field_magnitude_std_uT = std_of(field, q.field_magnitude_mean_uT);
  q.gravity_mean_mps2 = mean_of(gravity);
  q.gravity_std_mps2 = std_of(gravity, q.gravity_mean_mps2);
  q.dip_mean_deg = mean_of(dip);
  q.dip_std_deg = std_of(dip, q.dip_mean_deg);
  const DirectionCoverage mag_cov = direction_coverage(m_cal);
  q.mag_coverage_isotropy = mag_cov.isotropy;
  q.mag_coverage_bins = mag_cov.bin_fraction;

  FitAttempt attempt;
  attempt.status = FitStatus::ok;
  if (method == Method::reference) {
    for (const auto& [name, value] : q.extra) {
      if (name == "reference_dip_deg") attempt.reference_dip_deg = value;
      if (name == "reference_field_magnitude_uT") attempt.reference_field_uT = value;
    }
  }
  attempt.calibration = std::move(cal);
  return attempt;
}

// Residual channels of every sample under a fitted calibration, with their sigma floors:
// calibrated field magnitude and gravity magnitude (relative to their means), dip angle; for
// the reference method also the distance from the encoder's prediction (a sample taken while
// the table moved agrees with itself but not with the encoder).
struct Channels {
  std::vector<std::vector<double>> values;
  std::vector<double> floors;
};

Channels residual_channels(const FitAttempt& fit, std::span<const Sample> samples, Method method,
                           const CalibrationOptions& options) {
  const Calibration& cal = fit.calibration;
  const std::size_t n = samples.size();
  const double g = options.gravity_mps2;
  const double field_mean = cal.quality.field_magnitude_mean_uT > 0.0 ? cal.quality.field_magnitude_mean_uT : 1.0;
  const double gravity_mean = cal.quality.gravity_mean_mps2 > 0.0 ? cal.quality.gravity_mean_mps2 : 1.0;
  Channels c;
  c.values.assign(method == Method::reference ? 5 : 3, std::vector<double>(n, 0.0));
  c.floors = {options.outliers.min_sigma_rel, options.outliers.min_sigma_rel, options.outliers.min_sigma_deg};
  const double field_ref = fit.reference_field_uT > 0.0 ? fit.reference_field_uT : field_mean;
  const Eigen::Vector3d m_ned = field_ref * Eigen::Vector3d(std::cos(fit.reference_dip_deg * kRadPerDeg), 0.0,
                                                            std::sin(fit.reference_dip_deg * kRadPerDeg));
  for (std::size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d m = apply(cal.mag, samples[i].mag_raw_uT);
    const Eigen::Vector3d a = apply(cal.accel, samples[i].accel_raw_mps2);
    const double fm = m.norm();
    const double am = a.norm();
    c.values[0][i] = fm / field_mean - 1.0;
    c.values[1][i] = am / gravity_mean - 1.0;
    c.values[2][i] = fm > 0.0 && am > 0.0 ? std::asin(std::clamp(-m.dot(a) / (fm * am), -1.0, 1.0)) * kDegPerRad : 0.0;
    if (method == Method::reference) {
      Attitude t = *samples[i].truth;
      t.heading_deg += options.north_offset_deg;
      const Eigen::Matrix3d r = body_R_ned(t);
      c.values[3][i] = (m - r * m_ned).norm() / field_ref;
      c.values[4][i] = (a - r * Eigen::Vector3d(0.0, 0.0, -g)).norm() / g;
    }
  }
  if (method == Method::reference) {
    c.floors.push_back(options.outliers.min_sigma_rel);
    c.floors.push_back(options.outliers.min_sigma_rel);
  }
  return c;
}

// Outlier score of every sample: max over channels of |r - median| / (k * max(1.4826 MAD,
// floor)), median and MAD taken over the currently kept samples only.
std::vector<double> outlier_scores(const Channels& channels, const std::vector<bool>& kept, double k_sigma) {
  const std::size_t n = kept.size();
  std::vector<double> score(n, 0.0);
  for (std::size_t c = 0; c < channels.values.size(); ++c) {
    const auto& r = channels.values[c];
    std::vector<double> kept_values;
    for (std::size_t i = 0; i < n; ++i) {
      if (kept[i]) kept_values.push_back(r[i]);
    }
    const double med = median_of(kept_values);
    for (double& v : kept_values) v = std::abs(v - med);
    const double sigma = std::max(1.4826 * median_of(kept_values), channels.floors[c]);
    for (std::size_t i = 0; i < n; ++i) score[i] = std::max(score[i], std::abs(r[i] - med) / (k_sigma * sigma));
  }
  return score;
}

CalibrationOutcome calibrate_with(std::span<const Sample> samples, Method method, const CalibrationOptions& options) {
  CalibrationOutcome outcome;
  const std::size_t n = samples.size();
  outcome.rejected.assign(n, false);
  outcome.calibration.method = method;
  outcome.calibration.quality.samples_total = n;

  const auto max_rejected =
      static_cast<std::size_t>(std::floor(std::clamp(options.outliers.max_rejected_fraction, 0.0, 1.0) *
                                          static_cast<double>(n)));
  std::vector<bool> kept(n, true);
  FitAttempt best;
  const int rounds = options.outliers.enabled ? std::max(0, options.outliers.max_rounds) : 0;
  for (int round = 0;; ++round) {
    std::vector<Sample> subset;
    subset.reserve(n);
    for (std::size_t i = 0; i < n; ++i) {
      if (kept[i]) subset.push_back(samples[i]);
    }
    FitAttempt attempt = fit_once(subset, method, options);
    if (attempt.status != FitStatus::ok) {
      if (round == 0) {
        outcome.status = attempt.status;
        outcome.message = attempt.message;
        return outcome;
      }
      break;  // keep the previous round's fit and its rejections
    }
    best = std::move(attempt);
    for (std::size_t i = 0; i < n; ++i) outcome.rejected[i] = !kept[i];
    if (round >= rounds || max_rejected == 0) break;
    // Every sample, rejected ones included, is judged against the current fit, so a sample
    // rejected because an outlier distorted the first fit comes back once the fit is clean.
    const std::vector<double> score =
        outlier_scores(residual_channels(best, samples, method, options), kept, options.outliers.k_sigma);
    std::vector<std::size_t> order;
    for (std::size_t i = 0; i < n; ++i) {
      if (score[i] > 1.0) order.push_back(i);
    }
    std::sort(order.begin(), order.end(), [&](std::size_t a, std::size_t b) { return score[a] > score[b]; });
    if (order.size() > max_rejected) order.resize(max_rejected);
    std::vector<bool> next(n, true);
    for (std::size_t i : order) next[i] = false;
    if (next == kept) break;
    kept = std::move(next);
  }
  outcome.status = FitStatus::ok;
  outcome.calibration = std::move(best.calibration);
  Quality& q = outcome.calibration.quality;
  q.samples_total = n;
  q.samples_rejected = static_cast<std::size_t>(std::count(outcome.rejected.begin(), outcome.rejected.end(), true));
  q.samples_used = n - q.samples_rejected;
  return outcome;
}

}  // namespace

std::optional<Method> parse_method(std::string_view name) {
  for (Method m : {Method::ellipsoid, Method::cia_linear, Method::cia, Method::reference, Method::automatic}) {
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
    if (all_truth) {
      CalibrationOutcome reference = calibrate_with(samples, Method::reference, options);
      if (reference.status == FitStatus::ok) return reference;
      CalibrationOutcome cia = calibrate_with(samples, Method::cia, options);
      cia.calibration.quality.extra.emplace_back("reference_fallback", 1.0);
      return cia;
    }
    return calibrate_with(samples, Method::cia, options);
  }
  return calibrate_with(samples, method, options);
}

}  // namespace compass::calib
