// The calibration dispatcher: ellipsoid, accelerometer, rotation step, outliers, quality
// (calibration.hpp; docs/calibration.md).
#include "compass/calib/calibration.hpp"

#include <algorithm>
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
  // Per fitted sample: calibrated field and gravity magnitude, dip (deg), in the fit's order.
  std::vector<double> field;
  std::vector<double> gravity;
  std::vector<double> dip;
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
    case Method::cia:
    case Method::cia_joint: {
      std::vector<Eigen::Vector3d> h(n);
      for (std::size_t i = 0; i < n; ++i) h[i] = G * (mag[i] - ellipsoid.center);
      const CiaResult r = method == Method::cia_linear ? solve_cia_linear(h, g_body, options.cia_linear)
                                                       : solve_cia_so3(h, g_body, options.cia_so3);
      if (r.status != FitStatus::ok) {
        return failure(r.status, std::string("constant intersection angle (") +
                                     to_string(method == Method::cia_linear ? method : Method::cia) +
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
      if (method == Method::cia_joint) {
        CiaJointStart start;
        start.mag_matrix = cal.mag.matrix;
        start.mag_offset_uT = cal.mag.offset_uT;
        start.accel_matrix = cal.accel.matrix;
        start.accel_offset_mps2 = cal.accel.offset_mps2;
        start.accel_columns_observed = cal.accel.columns_observed;
        const CiaJointResult j = fit_cia_joint(mag, acc, start, scale, g, options.cia_joint);
        if (j.status != FitStatus::ok) {
          return failure(j.status, std::string("joint fit (cia-joint) failed: ") + to_string(j.status));
        }
        cal.mag.matrix = j.mag_matrix;
        cal.mag.offset_uT = j.mag_offset_uT;
        cal.accel.matrix = j.accel_matrix;
        cal.accel.offset_mps2 = j.accel_offset_mps2;
        q.rotation_angle_deg = rotation_angle_deg(nearest_rotation(j.mag_matrix * G.inverse()));
        q.iterations += j.iterations;
        q.extra.emplace_back("cia_joint_dip_deg", j.dip_deg);
        q.extra.emplace_back("cia_joint_iterations", j.iterations);
        q.extra.emplace_back("cia_joint_parameters", j.parameters);
        q.extra.emplace_back("cia_joint_cost", j.cost);
        q.extra.emplace_back("cia_joint_start_cost", j.start_cost);
        q.extra.emplace_back("cia_joint_mag_sigma_rel", j.mag_sigma_rel);
        q.extra.emplace_back("cia_joint_accel_sigma_rel", j.accel_sigma_rel);
        for (std::size_t i = 0; i < n; ++i) {
          const Eigen::Vector3d a = apply(cal.accel, acc[i]);
          const double norm = a.norm();
          if (!(norm > 0.0)) return failure(FitStatus::invalid_input, "a calibrated accelerometer sample is zero");
          g_body[i] = -a / norm;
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
  attempt.field = std::move(field);
  attempt.gravity = std::move(gravity);
  attempt.dip = std::move(dip);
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

// The distance of a sample from the encoder's prediction is the norm of a 3-D Gaussian error:
// chi-distributed, with a long right tail that a median/MAD rule on |e| cuts too early (clean
// samples were rejected). |e|^(2/3) = (|e|^2)^(1/3) is close to Gaussian (Wilson and
// Hilferty 1931), so the same k-sigma rule applies to it.
double gaussianised_norm(double norm) { return std::cbrt(norm * norm); }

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
  // A fit of every sample already holds the first three channels.
  const bool reuse = fit.field.size() == n && fit.gravity.size() == n && fit.dip.size() == n;
  if (reuse) {
    for (std::size_t i = 0; i < n; ++i) {
      c.values[0][i] = fit.field[i] / field_mean - 1.0;
      c.values[1][i] = fit.gravity[i] / gravity_mean - 1.0;
      c.values[2][i] = fit.dip[i];
    }
    if (method != Method::reference) return c;
  }
  for (std::size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d m = apply(cal.mag, samples[i].mag_raw_uT);
    const Eigen::Vector3d a = apply(cal.accel, samples[i].accel_raw_mps2);
    if (reuse) {
      Attitude t = *samples[i].truth;
      t.heading_deg += options.north_offset_deg;
      const Eigen::Matrix3d r = body_R_ned(t);
      c.values[3][i] = gaussianised_norm((m - r * m_ned).norm() / field_ref);
      c.values[4][i] = gaussianised_norm((a - r * Eigen::Vector3d(0.0, 0.0, -g)).norm() / g);
      continue;
    }
    const double fm = m.norm();
    const double am = a.norm();
    c.values[0][i] = fm / field_mean - 1.0;
    c.values[1][i] = am / gravity_mean - 1.0;
    c.values[2][i] = fm > 0.0 && am > 0.0 ? std::asin(std::clamp(-m.dot(a) / (fm * am), -1.0, 1.0)) * kDegPerRad : 0.0;
    if (method == Method::reference) {
      Attitude t = *samples[i].truth;
      t.heading_deg += options.north_offset_deg;
      const Eigen::Matrix3d r = body_R_ned(t);
      c.values[3][i] = gaussianised_norm((m - r * m_ned).norm() / field_ref);
      c.values[4][i] = gaussianised_norm((a - r * Eigen::Vector3d(0.0, 0.0, -g)).norm() / g);
    }
  }
  if (method == Method::reference) {
    // Floor carried through the transform so that, as in the other channels, a distance of
    // k_sigma floors is exactly at the threshold when the noise is below the floor.
    const double k = std::max(options.outliers.k_sigma, 1e-9);
    const double floor = gaussianised_norm(k * options.outliers.min_sigma_rel) / k;
    c.floors.push_back(floor);
    c.floors.push_back(floor);
  }
  return c;
}

// Outlier score of every sample: max over channels of |r - median| / (k * max(1.4826 MAD,
// floor)), median and MAD taken over the currently kept samples only.
// Above kMedianSamples kept samples the median and MAD come from every k-th kept sample (at
// least kMedianSamples of them): their sampling error is then ~2 % of sigma, and the cost no
// longer grows with N.
constexpr std::size_t kMedianSamples = 8192;

std::vector<double> outlier_scores(const Channels& channels, const std::vector<bool>& kept, double k_sigma) {
  const std::size_t n = kept.size();
  std::vector<double> score(n, 0.0);
  const auto kept_count = static_cast<std::size_t>(std::count(kept.begin(), kept.end(), true));
  const std::size_t stride = std::max<std::size_t>(1, kept_count / kMedianSamples);
  std::vector<double> kept_values;
  kept_values.reserve(kept_count / stride + 1);
  for (std::size_t c = 0; c < channels.values.size(); ++c) {
    const auto& r = channels.values[c];
    kept_values.clear();
    std::size_t k = 0;
    for (std::size_t i = 0; i < n; ++i) {
      if (kept[i] && k++ % stride == 0) kept_values.push_back(r[i]);
    }
    const double med = median_in_place(kept_values);
    for (double& v : kept_values) v = std::abs(v - med);
    const double sigma = std::max(1.4826 * median_in_place(kept_values), channels.floors[c]);
    for (std::size_t i = 0; i < n; ++i) score[i] = std::max(score[i], std::abs(r[i] - med) / (k_sigma * sigma));
  }
  return score;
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
  for (std::size_t i = 0; i < samples.size(); i += stride) m.push_back(samples[i].mag_raw_uT);
  std::vector<double> x(m.size()), y(m.size()), z(m.size());
  for (std::size_t i = 0; i < m.size(); ++i) {
    x[i] = m[i].x();
    y[i] = m[i].y();
    z[i] = m[i].z();
  }
  Eigen::Vector3d centre(median_in_place(x), median_in_place(y), median_in_place(z));
  std::vector<double> r(m.size());
  for (std::size_t i = 0; i < m.size(); ++i) r[i] = safe_norm(m[i] - centre);
  std::vector<double> r_sorted = r;
  const double r0 = median_in_place(r_sorted);
  if (!(r0 > 0.0) || !std::isfinite(r0)) return centre;
  std::vector<Eigen::Vector3d> near;
  for (std::size_t i = 0; i < m.size(); ++i) {
    if (r[i] <= 3.0 * r0) near.push_back((m[i] - centre) / r0);  // scaled to ~unit radius
  }
  if (near.size() < 10) return centre;
  // |y|^2 = 2 c . y + k, k = R^2 - |c|^2, weighted.
  std::vector<double> w(near.size(), 1.0);
  std::vector<double> e(near.size());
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
    std::vector<double> abs_e(e.size());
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

CalibrationOutcome calibrate_with(std::span<const Sample> samples, Method method, const CalibrationOptions& options) {
  // cia-joint weighs every residual by the noise: a spike left in would pull all parameters at
  // once. Its samples are therefore those the robust cia procedure keeps; its own rounds then
  // judge every sample again against the joint fit.
  std::vector<bool> start_kept;
  if (method == Method::cia_joint && options.outliers.enabled) {
    CalibrationOptions cia_options = options;
    cia_options.plausibility.enabled = false;
    const CalibrationOutcome cia = calibrate_with(samples, Method::cia, cia_options);
    if (cia.status == FitStatus::ok) {
      start_kept.resize(samples.size());
      for (std::size_t i = 0; i < samples.size(); ++i) start_kept[i] = !cia.rejected[i];
    }
  }
  CalibrationOutcome outcome;
  const std::size_t n = samples.size();
  outcome.rejected.assign(n, false);
  outcome.calibration.method = method;
  outcome.calibration.quality.samples_total = n;

  const auto max_rejected =
      static_cast<std::size_t>(std::floor(std::clamp(options.outliers.max_rejected_fraction, 0.0, 1.0) *
                                          static_cast<double>(n)));
  std::vector<bool> kept(n, true);
  bool concentrated = false;
  if (!start_kept.empty()) {
    kept = start_kept;
    concentrated = true;  // already done by the cia pass
  } else if (options.outliers.enabled) {
    kept = robust_start(samples, options.outliers.gross_fraction, options.outliers.accel_gross_fraction, max_rejected);
  }
  const bool screened = std::find(kept.begin(), kept.end(), false) != kept.end();
  FitAttempt best;
  const int rounds = options.outliers.enabled ? std::max(0, options.outliers.max_rounds) : 0;
  std::vector<Sample> subset;
  subset.reserve(n);
  const auto fit_kept = [&](const std::vector<bool>& which) {
    if (std::find(which.begin(), which.end(), false) == which.end()) return fit_once(samples, method, options);
    subset.clear();
    for (std::size_t i = 0; i < n; ++i) {
      if (which[i]) subset.push_back(samples[i]);
    }
    return fit_once(subset, method, options);
  };
  const auto scores_of = [&](const FitAttempt& fit, const std::vector<bool>& which) {
    return outlier_scores(residual_channels(fit, samples, method, options), which, options.outliers.k_sigma);
  };
  for (int round = 0;; ++round) {
    FitAttempt attempt = fit_kept(kept);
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
    std::vector<double> score = scores_of(best, kept);
    std::vector<std::size_t> order;
    for (std::size_t i = 0; i < n; ++i) {
      if (!(score[i] <= 1.0)) order.push_back(i);
    }
    // A few tail samples of clean data (or a lone spike) need no concentration: the rounds
    // below handle them. Gross samples or more than 1 % over the threshold do.
    if (!concentrated && (screened || order.size() * 100 > n)) {
      // Contaminated data: several outliers bend the first fit and inflate the MAD of every
      // residual, so some hide below the threshold. Concentration steps (as in least trimmed
      // squares) refit on the samples with the lowest scores, leaving out as many as may be
      // rejected, until that set is stable; the rounds below then start from a clean fit and
      // bring every good sample back.
      concentrated = true;
      const std::size_t suspect = static_cast<std::size_t>(std::count(kept.begin(), kept.end(), false)) + order.size();
      for (double& v : score) {
        if (std::isnan(v)) v = std::numeric_limits<double>::infinity();
      }
      // The largest trim whose fits succeed: as many as may be rejected first, then half of
      // that, then twice the suspects (leaving out every pitch +-90 sample can make a two-axis
      // accelerometer fit degenerate).
      std::vector<std::size_t> trims{max_rejected, max_rejected / 2, std::min(max_rejected, 2 * suspect + 1)};
      std::sort(trims.begin(), trims.end(), std::greater<>());
      trims.erase(std::unique(trims.begin(), trims.end()), trims.end());
      for (const std::size_t trim : trims) {
        if (trim == 0) continue;
        std::vector<bool> trial_kept = kept;
        std::vector<double> trial_score = score;
        FitAttempt trial_best;
        bool fitted = false;
        for (int step = 0; step < 4; ++step) {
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
          trial_score = scores_of(trial_best, trial_kept);
          for (double& v : trial_score) {
            if (std::isnan(v)) v = std::numeric_limits<double>::infinity();
          }
        }
        if (!fitted) continue;
        kept = std::move(trial_kept);
        best = std::move(trial_best);
        score = std::move(trial_score);
        break;
      }
      order.clear();
      for (std::size_t i = 0; i < n; ++i) {
        if (!(score[i] <= 1.0)) order.push_back(i);
      }
    }
    std::sort(order.begin(), order.end(), [&](std::size_t a, std::size_t b) { return score[a] > score[b]; });
    if (order.size() > max_rejected) order.resize(max_rejected);
    std::vector<bool> next(n, true);
    for (std::size_t i : order) next[i] = false;
    if (next == kept) {
      for (std::size_t i = 0; i < n; ++i) outcome.rejected[i] = !kept[i];
      break;
    }
    kept = std::move(next);
  }
  outcome.calibration = std::move(best.calibration);
  Quality& q = outcome.calibration.quality;
  q.samples_total = n;
  q.samples_rejected = static_cast<std::size_t>(std::count(outcome.rejected.begin(), outcome.rejected.end(), true));
  q.samples_used = n - q.samples_rejected;
  const std::string why = implausibility(outcome.calibration, options.plausibility);
  if (!why.empty()) {
    outcome.status = FitStatus::implausible;
    outcome.message = std::string(to_string(method)) + " fit is implausible: " + why;
    return outcome;
  }
  outcome.status = FitStatus::ok;
  return outcome;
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
