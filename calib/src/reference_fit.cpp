// Reference fit of the magnetometer against encoder truth (see reference_fit.hpp).
#include "compass/calib/reference_fit.hpp"
#include "fit_internals.hpp"
#include "scalar_search.hpp"

#include <algorithm>
#include <cstdint>
#include <cmath>
#include <limits>
#include <numbers>
#include <utility>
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

// body_R_ned of every sample at the encoder heading (north offset excluded): the caller's, or
// computed here.
class Rotations {
 public:
  Rotations(const detail::RotationSource& source, std::span<const Attitude> truth) {
    if (source.data != nullptr) {
      data_ = source.data;
      index_ = source.index.empty() ? nullptr : source.index.data();
      return;
    }
    own_.reserve(truth.size());
    for (const Attitude& a : truth) own_.push_back(body_R_ned(a));
    data_ = own_.data();
  }
  Rotations(const Rotations&) = delete;
  Rotations& operator=(const Rotations&) = delete;
  const Eigen::Matrix3d& operator[](std::size_t i) const { return data_[index_ != nullptr ? index_[i] : i]; }

 private:
  std::vector<Eigen::Matrix3d> own_;
  const Eigen::Matrix3d* data_ = nullptr;
  const std::uint32_t* index_ = nullptr;
};

struct Problem {
  detail::Vec3View m;
  const Rotations* rotations = nullptr;
  double field = 1.0;
  const Eigen::Matrix3d& body_R_ned(std::size_t i) const { return (*rotations)[i]; }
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
    const Eigen::Vector3d a = p.body_R_ned(i) * north;
    const Eigen::Vector3d c = p.body_R_ned(i) * down;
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

// The search's form of the moments: the offset b eliminated in closed form (the moments
// centred on their weighted means), so that each cost is a 3x3 solve instead of a 4x4 one.
// With P(dip) = cs^2 Paa + cs sn Pac + sn^2 Pcc and Y(dip) = cs Yam + sn Ycm, the cost is
// sum w |m|^2 - |m1|^2 / w1 - trace(Y^T P^-1 Y).
struct CentredDipMoments {
  Eigen::Matrix3d paa, pac, pcc, yam, ycm;
  double base = 0.0;
};

CentredDipMoments centred(const DipMoments& mo) {
  CentredDipMoments c;
  const double inv_w = mo.w1 > 0.0 ? 1.0 / mo.w1 : 0.0;
  c.paa = mo.aa - inv_w * mo.a1 * mo.a1.transpose();
  c.pac = (mo.ac + mo.ac.transpose()) - inv_w * (mo.a1 * mo.c1.transpose() + mo.c1 * mo.a1.transpose());
  c.pcc = mo.cc - inv_w * mo.c1 * mo.c1.transpose();
  c.yam = mo.am - inv_w * mo.a1 * mo.m1.transpose();
  c.ycm = mo.cm - inv_w * mo.c1 * mo.m1.transpose();
  c.base = mo.m_sq - inv_w * mo.m1.squaredNorm();
  return c;
}

// The variable-projection cost alone, for the search (only costs are compared): Cholesky
// factor L of P (upper triangle read), then |L^-1 Y|^2.
double cost_at_dip(const CentredDipMoments& mo, double dip_rad) {
  const double cs = std::cos(dip_rad);
  const double sn = std::sin(dip_rad);
  const double cc2 = cs * cs;
  const double cs_sn = cs * sn;
  const double sn2 = sn * sn;
  double p[3][3];
  double y[3][3];
  for (int r = 0; r < 3; ++r) {
    for (int c = r; c < 3; ++c) p[r][c] = cc2 * mo.paa(r, c) + cs_sn * mo.pac(r, c) + sn2 * mo.pcc(r, c);
    for (int c = 0; c < 3; ++c) y[r][c] = cs * mo.yam(r, c) + sn * mo.ycm(r, c);
  }
  // L in the lower triangle, y becomes L^-1 Y row by row.
  double projected = 0.0;
  for (int c = 0; c < 3; ++c) {
    double d = p[c][c];
    for (int k = 0; k < c; ++k) d -= p[c][k] * p[c][k];
    if (!(d > 0.0)) return std::numeric_limits<double>::max();
    const double inv_l = 1.0 / std::sqrt(d);
    for (int r = c + 1; r < 3; ++r) {
      double v = p[c][r];
      for (int k = 0; k < c; ++k) v -= p[r][k] * p[c][k];
      p[r][c] = v * inv_l;
    }
    for (int j = 0; j < 3; ++j) {
      double v = y[c][j];
      for (int k = 0; k < c; ++k) v -= p[c][k] * y[k][j];
      y[c][j] = v * inv_l;
      projected += y[c][j] * y[c][j];
    }
  }
  const double cost = mo.base - projected;
  return std::isfinite(cost) ? std::max(0.0, cost) : std::numeric_limits<double>::max();
}

// Variable projection over the dip: coarse grid, then golden section around the best node.
double search_dip(const DipMoments& mo, double lo_deg, double hi_deg) {
  const CentredDipMoments centred_moments = centred(mo);
  auto cost = [&](double dip_deg) { return cost_at_dip(centred_moments, dip_deg * kRadPerDeg); };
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
    cost += w[i] * (p.m[i] - x.M * (p.body_R_ned(i) * n) - x.b).squaredNorm();
  }
  return cost;
}

// Weighted Gauss-Newton system of the residuals e_i = m_i - M u_i - b with respect to
// (M row-major, b, dip, [north offset]), u_i = body_R_ned_i w. The Jacobian rows of sample i
// are -(u^T in the columns of row k of M, 1 in column 9 + k, q_k, t_k), q = M body_R_ned_i
// dw/d(dip) and t the same for the north offset, so J^T W J and J^T W e are fixed combinations
// of per-sample sums with [u; 1]: one pass, no 3N x 13 Jacobian.
struct GaussNewton {
  Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 14, 14> normal;  // J^T W J
  Eigen::Matrix<double, Eigen::Dynamic, 1, 0, 14, 1> grad;                  // J^T W e
  double cost = 0.0;                                                         // sum w |e|^2
  double plain_cost = 0.0;                                                   // sum |e|^2
  double weight_sum = 0.0;
};

GaussNewton gauss_newton(const Problem& p, const std::vector<double>& w, const Params& x, bool with_north) {
  const Eigen::Matrix3d rz = rz_passive(x.north_rad);
  const Eigen::Vector3d field_dir = rz * field_ned(p.field, x.dip_rad);
  const Eigen::Vector3d dn_ddip = rz * (p.field * Eigen::Vector3d(-std::sin(x.dip_rad), 0.0, std::cos(x.dip_rad)));
  const Eigen::Vector3d dw_dnorth = -Eigen::Vector3d::UnitZ().cross(field_dir);
  Eigen::Matrix4d uu = Eigen::Matrix4d::Zero();
  Eigen::Matrix<double, 4, 3> uq = Eigen::Matrix<double, 4, 3>::Zero();
  Eigen::Matrix<double, 4, 3> ut = Eigen::Matrix<double, 4, 3>::Zero();
  Eigen::Matrix<double, 4, 3> ue = Eigen::Matrix<double, 4, 3>::Zero();
  double qq = 0.0, qt = 0.0, tt = 0.0, qe = 0.0, te = 0.0;
  GaussNewton gn;
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    const Eigen::Matrix3d& r = p.body_R_ned(i);
    Eigen::Vector4d u;
    u.head<3>() = r * field_dir;
    u(3) = 1.0;
    const Eigen::Vector3d e = p.m[i] - x.M * u.head<3>() - x.b;
    const Eigen::Vector3d q = x.M * (r * dn_ddip);
    const double wi = w[i];
    const Eigen::Vector4d wu = wi * u;
    uu.noalias() += wu * u.transpose();
    uq.noalias() += wu * q.transpose();
    ue.noalias() += wu * e.transpose();
    qq += wi * q.squaredNorm();
    qe += wi * q.dot(e);
    if (with_north) {
      const Eigen::Vector3d t = x.M * (r * dw_dnorth);
      ut.noalias() += wu * t.transpose();
      qt += wi * q.dot(t);
      tt += wi * t.squaredNorm();
      te += wi * t.dot(e);
    }
    const double e2 = e.squaredNorm();
    gn.cost += wi * e2;
    gn.plain_cost += e2;
    gn.weight_sum += wi;
  }
  const int params = kParamsFixedOffset + (with_north ? 1 : 0);
  gn.normal.setZero(params, params);
  gn.grad.setZero(params);
  // Column of parameter j (0..3: u_0..u_2, then the offset) of raw axis k.
  const auto col = [](int k, int j) { return j < 3 ? 3 * k + j : 9 + k; };
  for (int k = 0; k < 3; ++k) {
    for (int j = 0; j < 4; ++j) {
      for (int l = 0; l < 4; ++l) gn.normal(col(k, j), col(k, l)) = uu(j, l);
      gn.normal(col(k, j), 12) = gn.normal(12, col(k, j)) = uq(j, k);
      gn.grad(col(k, j)) = -ue(j, k);
      if (with_north) gn.normal(col(k, j), 13) = gn.normal(13, col(k, j)) = ut(j, k);
    }
  }
  gn.normal(12, 12) = qq;
  gn.grad(12) = -qe;
  if (with_north) {
    gn.normal(12, 13) = gn.normal(13, 12) = qt;
    gn.normal(13, 13) = tt;
    gn.grad(13) = -te;
  }
  return gn;
}

template <class Step>
void apply_step(Params& x, const Step& step, bool with_north) {
  for (int k = 0; k < 3; ++k) {
    for (int j = 0; j < 3; ++j) x.M(k, j) += step(3 * k + j);
  }
  x.b += step.template segment<3>(9);
  x.dip_rad += step(12);
  if (with_north) x.north_rad += step(13);
}

// Huber IRLS weights on the per-sample residual norm; scale from the median norm.
// `norms` and `sorted` are scratch (reused across the iterations: no allocation per call).
bool update_weights(const Problem& p, const Params& x, double k, double typical, std::vector<double>& w,
                    std::vector<double>& norms, std::vector<double>& sorted) {
  const Eigen::Vector3d n = rz_passive(x.north_rad) * field_ned(p.field, x.dip_rad);
  norms.resize(p.m.size());
  for (std::size_t i = 0; i < p.m.size(); ++i) norms[i] = (p.m[i] - x.M * (p.body_R_ned(i) * n) - x.b).norm();
  sorted.assign(norms.begin(), norms.end());
  std::nth_element(sorted.begin(), sorted.begin() + static_cast<std::ptrdiff_t>(sorted.size() / 2), sorted.end());
  const double scale = sorted[sorted.size() / 2] / kChi3Median;
  bool changed = false;
  for (std::size_t i = 0; i < w.size(); ++i) {
    double wi = 1.0;
    if (scale > 1e-12 * typical && norms[i] > k * scale) wi = k * scale / norms[i];
    changed = changed || std::abs(wi - w[i]) > 1e-9;
    w[i] = wi;
  }
  return changed;
}

// The smallest and largest eigenvalue of the column-scaled normal matrix. Its (M, b) part is
// three equal 4x4 blocks A (one per raw axis: the design [u 1] is shared), bordered by the dip
// column. In the eigenbasis of A every eigenvalue of A stays an eigenvalue for the two
// combinations of the three copies the border does not touch; the rest is the 5x5 arrow
// matrix [diag(eig A), gamma; gamma^T, d], gamma_j the length of the border over the copies of
// eigenvector j. With the north offset (two border columns) the full solver is used.
template <class Mat>
std::pair<double, double> extreme_eigenvalues(const Mat& s, bool with_north) {
  if (with_north) {
    const Eigen::SelfAdjointEigenSolver<Mat> eig(s, Eigen::EigenvaluesOnly);
    return {eig.eigenvalues().minCoeff(), eig.eigenvalues().maxCoeff()};
  }
  const auto col = [](int k, int j) { return j < 3 ? 3 * k + j : 9 + k; };
  Eigen::Matrix4d a;
  for (int j = 0; j < 4; ++j) {
    for (int l = 0; l < 4; ++l) a(j, l) = s(col(0, j), col(0, l));
  }
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> eig(a);
  Eigen::Matrix<double, 5, 5> arrow = Eigen::Matrix<double, 5, 5>::Zero();
  for (int j = 0; j < 4; ++j) {
    arrow(j, j) = eig.eigenvalues()(j);
    double gamma_sq = 0.0;
    for (int k = 0; k < 3; ++k) {
      double c = 0.0;
      for (int l = 0; l < 4; ++l) c += eig.eigenvectors()(l, j) * s(col(k, l), 12);
      gamma_sq += c * c;
    }
    arrow(4, j) = arrow(j, 4) = std::sqrt(gamma_sq);
  }
  arrow(4, 4) = s(12, 12);
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 5, 5>> arrow_eig(arrow, Eigen::EigenvaluesOnly);
  return {std::min(arrow_eig.eigenvalues()(0), eig.eigenvalues()(0)),
          std::max(arrow_eig.eigenvalues()(4), eig.eigenvalues()(3))};
}

ReferenceFitResult fit_core(const detail::Vec3View& m, std::span<const Attitude> truth,
                            const detail::RotationSource& rotation_source, const ReferenceFitOptions& opt) {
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

  const Rotations rotations(rotation_source, truth);
  Problem p;
  p.m = m;
  p.rotations = &rotations;
  const bool fixed_field = opt.field_magnitude_uT > 0.0;
  p.field = fixed_field ? opt.field_magnitude_uT : 1.0;
  const bool with_north = opt.estimate_north_offset;
  const int params = kParamsFixedOffset + (with_north ? 1 : 0);

  std::vector<double> w(m.size(), 1.0);
  std::vector<double> norms;
  std::vector<double> sorted;
  // Mean reading magnitude: the scale below which the residuals are rounding (Huber weights).
  double typical = 0.0;
  double signal = 0.0;
  for (std::size_t i = 0; i < m.size(); ++i) {
    typical += m[i].norm();
    signal += m[i].squaredNorm();
  }
  typical /= static_cast<double>(m.size());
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
      update_weights(p, x, opt.huber_k, typical, w, norms, sorted);
      if (std::all_of(w.begin(), w.end(), [](double v) { return v == 1.0; })) break;  // nothing to redo
    }
  }

  // 2. Gauss-Newton on all parameters (IRLS: weights follow the residuals).
  using VecP = Eigen::Matrix<double, Eigen::Dynamic, 1, 0, 14, 1>;
  using MatP = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 14, 14>;
  bool converged = false;
  int it = 0;
  for (it = 1; it <= opt.max_iterations; ++it) {
    if (opt.robust == RobustLoss::huber) update_weights(p, x, opt.huber_k, typical, w, norms, sorted);
    const GaussNewton gn = gauss_newton(p, w, x, with_north);
    const VecP col_norm = gn.normal.diagonal().cwiseSqrt();
    if (!(col_norm.minCoeff() > 0.0)) {
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
    const VecP scale = col_norm.cwiseInverse();
    const MatP normal = scale.asDiagonal() * gn.normal * scale.asDiagonal();
    const VecP grad = scale.asDiagonal() * gn.grad;
    const VecP z = normal.ldlt().solve(-grad);
    VecP step = scale.asDiagonal() * z;
    if (!step.allFinite()) {
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
    const double cost0 = gn.cost;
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
    // Decrease of the cost predicted by the linear model: |J step|^2 (weighted).
    const double predicted = step.dot(gn.normal * step);
    if (predicted <= opt.step_tolerance * std::max(cost1, 1e-20 * signal)) {
      converged = true;
      break;
    }
  }
  result.iterations = std::min(it, opt.max_iterations);
  if (opt.robust == RobustLoss::huber) update_weights(p, x, opt.huber_k, typical, w, norms, sorted);

  // 3. Covariance from the weighted Jacobian and the residual variance.
  const GaussNewton gn = gauss_newton(p, w, x, with_north);
  const VecP col_norm = gn.normal.diagonal().cwiseSqrt();
  if (!(col_norm.minCoeff() > 0.0) || !x.M.allFinite() || !x.b.allFinite() || !std::isfinite(x.dip_rad)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  const VecP scale = col_norm.cwiseInverse();
  const MatP normal = scale.asDiagonal() * gn.normal * scale.asDiagonal();
  const auto [ev_min, ev_max] = extreme_eigenvalues(normal, with_north);
  result.condition_number = ev_min > 0.0 ? std::sqrt(ev_max / ev_min) : std::numeric_limits<double>::max();
  if (!(ev_min > 1e-14 * ev_max) || std::abs(x.M.determinant()) < 1e-12 * std::pow(x.M.norm(), 3)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  const Eigen::LLT<MatP> llt(normal);
  if (llt.info() != Eigen::Success) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  const MatP normal_inv = llt.solve(MatP::Identity(params, params));
  const double weighted_ss = gn.cost;
  const double plain_ss = gn.plain_cost;
  const double dof = std::max(1.0, 3.0 * gn.weight_sum - params);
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
    // body_R_ned at level heading psi: a rotation of the frame about down.
    const double psi = 2.0 * std::numbers::pi * k / headings;
    const double c = std::cos(psi);
    const double s = std::sin(psi);
    const Eigen::Vector3d u(c * n.x() + s * n.y(), -s * n.x() + c * n.y(), n.z());
    const double h2 = u(0) * u(0) + u(1) * u(1);
    const Eigen::RowVector3d dtheta_dmcal(u(1) / h2, -u(0) / h2, 0.0);
    const Eigen::RowVector3d a = -dtheta_dmcal * result.Q;
    // Only M and b move the calibration (the dip and north offset columns of grad are zero).
    Eigen::Matrix<double, 12, 1> grad;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) grad(3 * r + c) = a(r) * u(c);
      grad(9 + r) = a(r);
    }
    const double var = grad.dot(cov.topLeftCorner<12, 12>() * grad);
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
  return fit_core(detail::Vec3View(mag_raw_uT), truth, {}, options);
}

namespace detail {

ReferenceFitResult fit_reference(const SampleSet& samples, const ReferenceFitOptions& options,
                                 std::span<const Eigen::Matrix3d> rotations) {
  std::vector<std::uint32_t> with_truth;
  std::vector<Attitude> truth;
  truth.reserve(samples.size());
  int without_truth = 0;
  for (std::size_t i = 0; i < samples.size(); ++i) {
    const Sample& s = samples[i];
    if (!s.truth) {
      ++without_truth;
      continue;
    }
    truth.push_back(*s.truth);
  }
  Vec3View mag = samples.mag();
  if (without_truth > 0) {
    // Only the samples with truth: their indices in the full sample array.
    with_truth.reserve(truth.size());
    for (std::size_t i = 0; i < samples.size(); ++i) {
      if (!samples[i].truth) continue;
      with_truth.push_back(samples.index().empty() ? static_cast<std::uint32_t>(i) : samples.index()[i]);
    }
    mag = with_truth.empty() ? Vec3View() : Vec3View(samples.all(), &Sample::mag_raw_uT, with_truth);
  }
  RotationSource source;
  if (without_truth == 0 && !rotations.empty()) source = {rotations.data(), samples.index()};
  ReferenceFitResult result = fit_core(mag, truth, source, options);
  result.samples_without_truth = without_truth;
  return result;
}

}  // namespace detail

ReferenceFitResult fit_reference(std::span<const Sample> samples, const ReferenceFitOptions& options) {
  return detail::fit_reference(detail::SampleSet(samples), options);
}

}  // namespace compass::calib
