// Reference fit of the magnetometer against encoder truth (see reference_fit.hpp).
#include "compass/calib/reference_fit.hpp"
#include "scalar_search.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <vector>

#include <Eigen/Dense>
#include <Eigen/Geometry>

namespace compass::calib {

namespace {

constexpr double kRadPerDeg = std::numbers::pi / 180.0;
constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr int kParamsFixedOffset = 13;  // M (9), b (3), dip (1)
/// Median of the chi distribution with 3 degrees of freedom: the median of |e| / sigma for an
/// isotropic Gaussian 3-vector e.
constexpr double kChi3Median = 1.5381722;
constexpr std::size_t kMinSamples = 8;

// NED field direction for a dip angle, scaled by the field magnitude used in the fit.
Eigen::Vector3d field_ned(double field, double dip_rad) {
  return field * Eigen::Vector3d(std::cos(dip_rad), 0.0, std::sin(dip_rad));
}

Eigen::Matrix3d rz_passive(double angle_rad) {
  return Eigen::AngleAxisd(-angle_rad, Eigen::Vector3d::UnitZ()).toRotationMatrix();
}

struct Problem {
  std::span<const Eigen::Vector3d> m;
  std::vector<Eigen::Matrix3d> body_R_ned;  // at the encoder heading (north offset excluded)
  double field = 1.0;
};

struct LinearFit {
  bool ok = false;
  Eigen::Matrix3d M = Eigen::Matrix3d::Zero();
  Eigen::Vector3d b = Eigen::Vector3d::Zero();
  double cost = std::numeric_limits<double>::max();
};

// Weighted sums that make the linear fit at any dip O(1). The field direction in the body frame
// is u_i(dip) = cos(dip) a_i + sin(dip) c_i, with a_i, c_i the body images of the rotated NED
// north and down axes (scaled by the field), so the normal equations of [u^T 1] are fixed
// combinations of these sums: one pass over the samples serves the whole dip search.
struct DipMoments {
  Eigen::Matrix3d aa = Eigen::Matrix3d::Zero();  // sum w a a^T
  Eigen::Matrix3d ac = Eigen::Matrix3d::Zero();  // sum w a c^T
  Eigen::Matrix3d cc = Eigen::Matrix3d::Zero();  // sum w c c^T
  Eigen::Vector3d a1 = Eigen::Vector3d::Zero();  // sum w a
  Eigen::Vector3d c1 = Eigen::Vector3d::Zero();  // sum w c
  Eigen::Matrix3d am = Eigen::Matrix3d::Zero();  // sum w a m^T
  Eigen::Matrix3d cm = Eigen::Matrix3d::Zero();  // sum w c m^T
  Eigen::Vector3d m1 = Eigen::Vector3d::Zero();  // sum w m
  double w1 = 0.0;                               // sum w
  double m_sq = 0.0;                             // sum w |m|^2
};

DipMoments dip_moments(const Problem& p, const std::vector<double>& w, double north_rad) {
  DipMoments mo;
  const Eigen::Matrix3d rz = rz_passive(north_rad);
  const Eigen::Vector3d north = rz * field_ned(p.field, 0.0);
  const Eigen::Vector3d down = rz * (p.field * Eigen::Vector3d::UnitZ());
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    const Eigen::Vector3d a = p.body_R_ned[i] * north;
    const Eigen::Vector3d c = p.body_R_ned[i] * down;
    const Eigen::Vector3d wa = w[i] * a;
    const Eigen::Vector3d wc = w[i] * c;
    mo.aa.noalias() += wa * a.transpose();
    mo.ac.noalias() += wa * c.transpose();
    mo.cc.noalias() += wc * c.transpose();
    mo.a1 += wa;
    mo.c1 += wc;
    mo.am.noalias() += wa * p.m[i].transpose();
    mo.cm.noalias() += wc * p.m[i].transpose();
    mo.m1 += w[i] * p.m[i];
    mo.w1 += w[i];
    mo.m_sq += w[i] * p.m[i].squaredNorm();
  }
  return mo;
}

// Weighted linear least squares for (M, b) at fixed dip (and the north offset of the moments):
// every raw axis k is m_k = M.row(k) u + b_k, all three sharing the design [u^T 1]. With
// check_conditioning the normal matrix must be well conditioned (else ok = false); the dip
// search skips that check.
LinearFit fit_at_dip(const DipMoments& mo, double dip_rad, bool check_conditioning = true) {
  LinearFit fit;
  const double cs = std::cos(dip_rad);
  const double sn = std::sin(dip_rad);
  Eigen::Matrix4d normal;
  normal.topLeftCorner<3, 3>() = cs * cs * mo.aa + cs * sn * (mo.ac + mo.ac.transpose()) + sn * sn * mo.cc;
  normal.topRightCorner<3, 1>() = cs * mo.a1 + sn * mo.c1;
  normal.bottomLeftCorner<1, 3>() = normal.topRightCorner<3, 1>().transpose();
  normal(3, 3) = mo.w1;
  Eigen::Matrix<double, 4, 3> rhs;
  rhs.topRows<3>() = cs * mo.am + sn * mo.cm;
  rhs.row(3) = mo.m1.transpose();
  // Scale to unit diagonal before judging the conditioning and solving.
  const Eigen::Vector4d diag = normal.diagonal();
  if (!(diag.minCoeff() > 0.0)) return fit;
  const Eigen::Vector4d scale = diag.cwiseSqrt().cwiseInverse();
  const Eigen::Matrix4d scaled = scale.asDiagonal() * normal * scale.asDiagonal();
  if (check_conditioning) {
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> eig(scaled, Eigen::EigenvaluesOnly);
    if (!(eig.eigenvalues()(0) > 1e-10 * eig.eigenvalues()(3))) return fit;
  }
  const Eigen::LDLT<Eigen::Matrix4d> ldlt(scaled);
  if (ldlt.info() != Eigen::Success) return fit;
  const Eigen::Matrix<double, 4, 3> x = scale.asDiagonal() * ldlt.solve(scale.asDiagonal() * rhs);
  fit.M = x.topRows<3>().transpose();
  fit.b = x.row(3).transpose();
  // Residual sum of squares from the normal equations: sum w |m|^2 - trace(X^T rhs).
  fit.cost = std::max(0.0, mo.m_sq - (x.cwiseProduct(rhs)).sum());
  fit.ok = std::isfinite(fit.cost) && fit.M.allFinite() && fit.b.allFinite();
  return fit;
}

// Variable projection over the dip: coarse grid, then golden section around the best node.
double search_dip(const DipMoments& mo, double lo_deg, double hi_deg) {
  auto cost = [&](double dip_deg) {
    const LinearFit f = fit_at_dip(mo, dip_deg * kRadPerDeg, false);
    return f.ok ? f.cost : std::numeric_limits<double>::max();
  };
  constexpr double kGridStepDeg = 3.0;
  const int nodes = std::max(2, static_cast<int>(std::ceil((hi_deg - lo_deg) / kGridStepDeg)) + 1);
  // 30 golden steps shrink the bracket below 1e-5 deg; Gauss-Newton refines the dip anyway.
  return detail::minimize_on_grid_then_golden(cost, lo_deg, hi_deg, nodes - 1, 30);
}

struct Params {
  Eigen::Matrix3d M = Eigen::Matrix3d::Identity();
  Eigen::Vector3d b = Eigen::Vector3d::Zero();
  double dip_rad = 0.0;
  double north_rad = 0.0;
};

double weighted_cost(const Problem& p, const std::vector<double>& w, const Params& x) {
  const Eigen::Vector3d n = rz_passive(x.north_rad) * field_ned(p.field, x.dip_rad);
  double cost = 0.0;
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    cost += w[i] * (p.m[i] - x.M * (p.body_R_ned[i] * n) - x.b).squaredNorm();
  }
  return cost;
}

// Residuals e_i = m_i - M u_i - b (stacked, 3N) and their Jacobian with respect to
// (M row-major, b, dip, [north offset]).
void residuals_and_jacobian(const Problem& p, const Params& x, bool with_north, Eigen::VectorXd& e,
                            Eigen::MatrixXd& jac) {
  const auto count = static_cast<Eigen::Index>(p.m.size());
  const int params = kParamsFixedOffset + (with_north ? 1 : 0);
  e.resize(3 * count);
  jac.setZero(3 * count, params);
  const Eigen::Matrix3d rz = rz_passive(x.north_rad);
  const Eigen::Vector3d n0 = field_ned(p.field, x.dip_rad);
  const Eigen::Vector3d w = rz * n0;
  const Eigen::Vector3d dn_ddip = rz * (p.field * Eigen::Vector3d(-std::sin(x.dip_rad), 0.0, std::cos(x.dip_rad)));
  const Eigen::Vector3d dw_dnorth = -Eigen::Vector3d::UnitZ().cross(w);
  for (Eigen::Index i = 0; i < count; ++i) {
    const auto si = static_cast<std::size_t>(i);
    const Eigen::Vector3d u = p.body_R_ned[si] * w;
    e.segment<3>(3 * i) = p.m[si] - x.M * u - x.b;
    for (int k = 0; k < 3; ++k) {
      for (int j = 0; j < 3; ++j) jac(3 * i + k, 3 * k + j) = -u(j);
      jac(3 * i + k, 9 + k) = -1.0;
    }
    jac.block<3, 1>(3 * i, 12) = -x.M * (p.body_R_ned[si] * dn_ddip);
    if (with_north) jac.block<3, 1>(3 * i, 13) = -x.M * (p.body_R_ned[si] * dw_dnorth);
  }
}

void apply_step(Params& x, const Eigen::VectorXd& step, bool with_north) {
  for (int k = 0; k < 3; ++k) {
    for (int j = 0; j < 3; ++j) x.M(k, j) += step(3 * k + j);
  }
  x.b += step.segment<3>(9);
  x.dip_rad += step(12);
  if (with_north) x.north_rad += step(13);
}

// Huber IRLS weights on the per-sample residual norm; scale from the median norm.
bool update_weights(const Problem& p, const Params& x, double k, std::vector<double>& w) {
  const Eigen::Vector3d n = rz_passive(x.north_rad) * field_ned(p.field, x.dip_rad);
  std::vector<double> norms(p.m.size());
  for (std::size_t i = 0; i < p.m.size(); ++i) norms[i] = (p.m[i] - x.M * (p.body_R_ned[i] * n) - x.b).norm();
  std::vector<double> sorted = norms;
  std::nth_element(sorted.begin(), sorted.begin() + static_cast<std::ptrdiff_t>(sorted.size() / 2), sorted.end());
  const double scale = sorted[sorted.size() / 2] / kChi3Median;
  double typical = 0.0;
  for (const auto& m : p.m) typical += m.norm();
  typical /= static_cast<double>(p.m.size());
  bool changed = false;
  for (std::size_t i = 0; i < w.size(); ++i) {
    double wi = 1.0;
    if (scale > 1e-12 * typical && norms[i] > k * scale) wi = k * scale / norms[i];
    changed = changed || std::abs(wi - w[i]) > 1e-9;
    w[i] = wi;
  }
  return changed;
}

ReferenceFitResult fit_core(std::span<const Eigen::Vector3d> m, std::span<const Attitude> truth,
                            const ReferenceFitOptions& opt) {
  ReferenceFitResult result;
  if (m.size() != truth.size()) return result;  // invalid_input
  if (!std::isfinite(opt.north_offset_deg) || !std::isfinite(opt.field_magnitude_uT) ||
      !std::isfinite(opt.dip_min_deg) || !std::isfinite(opt.dip_max_deg) || !(opt.dip_min_deg < opt.dip_max_deg) ||
      opt.dip_min_deg < -90.0 || opt.dip_max_deg > 90.0 || opt.max_iterations < 1 || !(opt.huber_k > 0.0)) {
    return result;
  }
  for (std::size_t i = 0; i < m.size(); ++i) {
    if (!m[i].allFinite() || !std::isfinite(truth[i].heading_deg) || !std::isfinite(truth[i].pitch_deg) ||
        !std::isfinite(truth[i].roll_deg)) {
      return result;
    }
  }
  result.samples_used = static_cast<int>(m.size());
  if (m.size() < kMinSamples) {
    result.status = FitStatus::too_few_samples;
    return result;
  }

  Problem p;
  p.m = m;
  p.body_R_ned.reserve(m.size());
  for (const Attitude& a : truth) p.body_R_ned.push_back(body_R_ned(a));
  const bool fixed_field = opt.field_magnitude_uT > 0.0;
  p.field = fixed_field ? opt.field_magnitude_uT : 1.0;
  const bool with_north = opt.estimate_north_offset;
  const int params = kParamsFixedOffset + (with_north ? 1 : 0);

  std::vector<double> w(m.size(), 1.0);
  Params x;
  x.north_rad = opt.north_offset_deg * kRadPerDeg;

  // 1. Variable projection over the dip (twice with robust weights: the first pass may be
  //    pulled by outliers).
  const int passes = opt.robust == RobustLoss::huber ? 2 : 1;
  for (int pass = 0; pass < passes; ++pass) {
    const DipMoments moments = dip_moments(p, w, x.north_rad);
    x.dip_rad = search_dip(moments, opt.dip_min_deg, opt.dip_max_deg) * kRadPerDeg;
    const LinearFit lin = fit_at_dip(moments, x.dip_rad);
    if (!lin.ok) {
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
    x.M = lin.M;
    x.b = lin.b;
    if (opt.robust == RobustLoss::huber) {
      update_weights(p, x, opt.huber_k, w);
      if (std::all_of(w.begin(), w.end(), [](double v) { return v == 1.0; })) break;  // nothing to redo
    }
  }

  // 2. Gauss-Newton on all parameters (IRLS: weights follow the residuals).
  Eigen::VectorXd e;
  Eigen::MatrixXd jac;
  bool converged = false;
  int it = 0;
  for (it = 1; it <= opt.max_iterations; ++it) {
    if (opt.robust == RobustLoss::huber) update_weights(p, x, opt.huber_k, w);
    residuals_and_jacobian(p, x, with_north, e, jac);
    Eigen::VectorXd sw(e.size());
    for (std::size_t i = 0; i < m.size(); ++i) sw.segment<3>(3 * static_cast<Eigen::Index>(i)).setConstant(std::sqrt(w[i]));
    const Eigen::MatrixXd wj = sw.asDiagonal() * jac;
    const Eigen::VectorXd we = sw.cwiseProduct(e);
    const Eigen::VectorXd col_norm = wj.colwise().norm().transpose();
    if (!(col_norm.minCoeff() > 0.0)) {
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
    const Eigen::VectorXd scale = col_norm.cwiseInverse();
    const Eigen::MatrixXd normal = scale.asDiagonal() * (wj.transpose() * wj) * scale.asDiagonal();
    const Eigen::VectorXd grad = scale.asDiagonal() * (wj.transpose() * we);
    const Eigen::VectorXd z = normal.ldlt().solve(-grad);
    Eigen::VectorXd step = scale.asDiagonal() * z;
    if (!step.allFinite()) {
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
    const double cost0 = we.squaredNorm();
    Params trial = x;
    apply_step(trial, step, with_north);
    double cost1 = weighted_cost(p, w, trial);
    for (int halving = 0; halving < 20 && !(cost1 <= cost0); ++halving) {
      step *= 0.5;
      trial = x;
      apply_step(trial, step, with_north);
      cost1 = weighted_cost(p, w, trial);
    }
    if (!(cost1 <= cost0)) {
      // No descent along the Gauss-Newton direction: at the minimum to rounding.
      converged = true;
      break;
    }
    x = trial;
    const double predicted = (jac * step).cwiseProduct(sw).squaredNorm();
    double signal = 0.0;
    for (const auto& mi : m) signal += mi.squaredNorm();
    if (predicted <= opt.step_tolerance * std::max(cost1, 1e-20 * signal)) {
      converged = true;
      break;
    }
  }
  result.iterations = std::min(it, opt.max_iterations);
  if (opt.robust == RobustLoss::huber) update_weights(p, x, opt.huber_k, w);

  // 3. Covariance from the weighted Jacobian and the residual variance.
  residuals_and_jacobian(p, x, with_north, e, jac);
  Eigen::VectorXd sw(e.size());
  for (std::size_t i = 0; i < m.size(); ++i) sw.segment<3>(3 * static_cast<Eigen::Index>(i)).setConstant(std::sqrt(w[i]));
  const Eigen::MatrixXd wj = sw.asDiagonal() * jac;
  const Eigen::VectorXd col_norm = wj.colwise().norm().transpose();
  if (!(col_norm.minCoeff() > 0.0) || !x.M.allFinite() || !x.b.allFinite() || !std::isfinite(x.dip_rad)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  const Eigen::VectorXd scale = col_norm.cwiseInverse();
  const Eigen::MatrixXd normal = scale.asDiagonal() * (wj.transpose() * wj) * scale.asDiagonal();
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(normal);
  const Eigen::VectorXd ev = eig.eigenvalues();
  result.condition_number = ev(0) > 0.0 ? std::sqrt(ev(params - 1) / ev(0)) : std::numeric_limits<double>::max();
  if (!(ev(0) > 1e-14 * ev(params - 1)) || std::abs(x.M.determinant()) < 1e-12 * std::pow(x.M.norm(), 3)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  const Eigen::MatrixXd normal_inv =
      eig.eigenvectors() * ev.cwiseInverse().asDiagonal() * eig.eigenvectors().transpose();
  double weighted_ss = 0.0;
  double wsum = 0.0;
  double plain_ss = 0.0;
  for (std::size_t i = 0; i < m.size(); ++i) {
    const double r2 = e.segment<3>(3 * static_cast<Eigen::Index>(i)).squaredNorm();
    weighted_ss += w[i] * r2;
    plain_ss += r2;
    wsum += w[i];
  }
  const double dof = std::max(1.0, 3.0 * wsum - params);
  const double sigma2 = weighted_ss / dof;
  Eigen::MatrixXd cov = sigma2 * (scale.asDiagonal() * normal_inv * scale.asDiagonal());

  // 4. Field magnitude convention: |det M| = 1 unless the field was given.
  double field = p.field;
  if (!fixed_field) {
    const double s = std::cbrt(std::abs(x.M.determinant()));
    x.M /= s;
    field = s;
    for (int k = 0; k < 9; ++k) {
      cov.row(k) /= s;
      cov.col(k) /= s;
    }
  }

  result.M = x.M;
  result.Q = x.M.inverse();
  result.offset_uT = x.b;
  result.dip_deg = x.dip_rad * kDegPerRad;
  result.field_magnitude_uT = field;
  result.north_offset_deg = x.north_rad * kDegPerRad;
  result.residual_rms_uT = std::sqrt(plain_ss / (3.0 * static_cast<double>(m.size())));
  result.noise_sigma_uT = std::sqrt(sigma2);
  result.covariance = cov;
  result.dip_sigma_deg = std::sqrt(std::max(0.0, cov(12, 12))) * kDegPerRad;
  if (with_north) result.north_offset_sigma_deg = std::sqrt(std::max(0.0, cov(13, 13))) * kDegPerRad;
  for (int k = 0; k < 3; ++k) result.offset_sigma_uT(k) = std::sqrt(std::max(0.0, cov(9 + k, 9 + k)));
  result.weights = w;
  result.samples_downweighted = static_cast<int>(std::count_if(w.begin(), w.end(), [](double v) { return v < 1.0; }));

  // 5. Heading uncertainty at level: m_cal = Q (m_raw - b) = u for the fitted model, so
  //    d m_cal = -Q (dM u + db) and heading = atan2(-y, x) of m_cal.
  const int headings = std::max(1, opt.prediction_headings);
  double worst = 0.0;
  double sum_sq = 0.0;
  const Eigen::Vector3d n = field_ned(field, x.dip_rad);
  for (int k = 0; k < headings; ++k) {
    const Attitude level{360.0 * k / headings, 0.0, 0.0};
    const Eigen::Vector3d u = body_R_ned(level) * n;
    const double h2 = u(0) * u(0) + u(1) * u(1);
    const Eigen::RowVector3d dtheta_dmcal(u(1) / h2, -u(0) / h2, 0.0);
    const Eigen::RowVector3d a = -dtheta_dmcal * result.Q;
    Eigen::RowVectorXd grad = Eigen::RowVectorXd::Zero(params);
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) grad(3 * r + c) = a(r) * u(c);
      grad(9 + r) = a(r);
    }
    const double var = (grad * cov * grad.transpose())(0, 0);
    const double sigma_deg = std::sqrt(std::max(0.0, var)) * kDegPerRad;
    worst = std::max(worst, sigma_deg);
    sum_sq += sigma_deg * sigma_deg;
  }
  result.predicted_heading_sigma_deg = worst;
  result.predicted_heading_sigma_rms_deg = std::sqrt(sum_sq / headings);

  const bool finite = result.Q.allFinite() && result.covariance.allFinite() && std::isfinite(result.dip_deg) &&
                      std::isfinite(result.predicted_heading_sigma_deg);
  if (!finite) {
    result = ReferenceFitResult{};
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  result.status = converged ? FitStatus::ok : FitStatus::did_not_converge;
  return result;
}

}  // namespace

ReferenceFitResult fit_reference(std::span<const Eigen::Vector3d> mag_raw_uT, std::span<const Attitude> truth,
                                 const ReferenceFitOptions& options) {
  return fit_core(mag_raw_uT, truth, options);
}

ReferenceFitResult fit_reference(std::span<const Sample> samples, const ReferenceFitOptions& options) {
  std::vector<Eigen::Vector3d> mag;
  std::vector<Attitude> truth;
  mag.reserve(samples.size());
  truth.reserve(samples.size());
  int without_truth = 0;
  for (const Sample& s : samples) {
    if (!s.truth) {
      ++without_truth;
      continue;
    }
    mag.push_back(s.mag_raw_uT);
    truth.push_back(*s.truth);
  }
  ReferenceFitResult result = fit_core(mag, truth, options);
  result.samples_without_truth = without_truth;
  return result;
}

}  // namespace compass::calib
