// Constant intersection angle solvers (see cia.hpp for the method and conventions).
#include "compass/calib/cia.hpp"
#include "fit_internals.hpp"
#include "scalar_search.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <numbers>
#include <utility>
#include <vector>

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <Eigen/SVD>

namespace compass::calib {

namespace detail {

void CiaMoments::finish() {
  constexpr int kPair[3][3] = {{0, 1, 2}, {1, 3, 4}, {2, 4, 5}};
  for (int j = 0; j < 3; ++j) {
    for (int k = 0; k < 3; ++k) {
      for (int l = 0; l < 3; ++l) {
        for (int m = 0; m < 3; ++m) S(3 * j + k, 3 * l + m) = gghh_(kPair[j][l], kPair[k][m]);
      }
      s(3 * j + k) = gh_(j, k);
      g_scatter(j, k) = gg_(kPair[j][k]);
      h_scatter(j, k) = hd_(kPair[j][k]);
    }
  }
  n = count_;
}

}  // namespace detail

namespace {

using detail::CiaMoments;
using detail::Matrix9d;
using detail::Vector9d;

constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr double kLCurveSign = -1.0;
/// Singular values of Phi above this fraction of the largest count as informative.
constexpr double kMinInformativeSingular = 1e-4;

// Validates the two input arrays and sums them into the solvers' moments (h normalised when
// asked), or returns a status explaining why they cannot be used.
FitStatus moments_of(std::span<const Eigen::Vector3d> h, std::span<const Eigen::Vector3d> g, std::size_t min_samples,
                     bool normalize_h, CiaMoments& moments) {
  if (h.size() != g.size()) return FitStatus::invalid_input;
  for (std::size_t i = 0; i < h.size(); ++i) {
    if (!h[i].allFinite() || !g[i].allFinite()) return FitStatus::invalid_input;
  }
  if (h.size() < min_samples) return FitStatus::too_few_samples;
  for (std::size_t i = 0; i < g.size(); ++i) {
    const double gn = g[i].norm();
    const double hn = h[i].norm();
    if (!(gn > 1e-12) || !(hn > 1e-12)) return FitStatus::invalid_input;
    const Eigen::Vector3d direction = h[i] / hn;
    moments.add(normalize_h ? direction : h[i], g[i] / gn, direction);
  }
  moments.finish();
  return FitStatus::ok;
}

// Coverage: the gravity directions (and the field directions) must not all be parallel,
// otherwise the rotation about that common direction is unobservable.
bool spread_enough(const CiaMoments& m) {
  auto second_smallest = [&](const Eigen::Matrix3d& scatter) {
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig;
    eig.computeDirect(scatter / m.n, Eigen::EigenvaluesOnly);
    return eig.eigenvalues()(1);  // ~0 when all directions are parallel
  };
  return second_smallest(m.g_scatter) > 1e-8 && second_smallest(m.h_scatter) > 1e-8;
}

Eigen::Matrix3d exp_so3(const Eigen::Vector3d& w) {
  const double angle = w.norm();
  if (angle < 1e-300) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(angle, w / angle).toRotationMatrix();
}

// One step of the polar iteration: a product of rotations is orthonormal to rounding; this
// keeps it so over many iterations (to second order in the rounding, as the SVD projection).
Eigen::Matrix3d orthonormalised(const Eigen::Matrix3d& r) {
  const Eigen::Matrix3d e = Eigen::Matrix3d::Identity() - r.transpose() * r;
  return r + 0.5 * r * e;
}

double rotation_angle_deg(const Eigen::Matrix3d& r) {
  const double cos_angle = std::clamp((r.trace() - 1.0) / 2.0, -1.0, 1.0);
  return std::acos(cos_angle) * kDegPerRad;
}

double condition_of(const Eigen::VectorXd& s) {
  if (s.size() == 0) return 0.0;
  const double smax = s.maxCoeff();
  const double smin = s.minCoeff();
  if (!(smin > 0.0)) return std::numeric_limits<double>::max();
  return smax / smin;
}

Vector9d row_major(const Eigen::Matrix3d& r) {
  Vector9d x;
  for (int j = 0; j < 3; ++j) {
    for (int k = 0; k < 3; ++k) x(3 * j + k) = r(j, k);
  }
  return x;
}

// Sum of (g^T R h - c)^2 from the moments. It is a difference of terms ~N c^2 and loses about
// five digits to cancellation: good for reporting, not for comparing two nearby costs
// (cost_change does that).
double moment_cost(const CiaMoments& m, const Eigen::Matrix3d& r, double c) {
  const Vector9d x = row_major(r);
  return std::max(0.0, x.dot(m.S * x) - 2.0 * c * m.s.dot(x) + m.n * c * c);
}

// cost(x2, c2) - cost(x, c) written in the residuals at (x, c): S x - c s = sum phi r_i and
// s . x - N c = sum r_i carry no cancellation, so the change is exact to rounding of its own size.
double cost_change(const CiaMoments& m, const Vector9d& x, double c, const Vector9d& x2, double c2) {
  const Vector9d d = x2 - x;
  const double dc = c2 - c;
  const Vector9d r9 = m.S * x - c * m.s;
  const double r1 = m.s.dot(x) - m.n * c;
  return 2.0 * d.dot(r9) - 2.0 * dc * r1 + d.dot(m.S * d) - 2.0 * dc * m.s.dot(d) + m.n * dc * dc;
}

// (mean of g^T R h, rms about it) from the moments.
std::pair<double, double> moment_dot_stats(const CiaMoments& m, const Eigen::Matrix3d& r) {
  const double mean = m.s.dot(row_major(r)) / m.n;
  return {mean, std::sqrt(moment_cost(m, r, mean) / m.n)};
}

std::pair<double, double> dot_stats(const CiaMoments& m, const Eigen::Matrix3d& r, const detail::CiaDotStats& exact) {
  return exact ? exact(r) : moment_dot_stats(m, r);
}

// Residual statistics of g^T R h - c for a given R over arrays: (mean of g^T R h, rms about it).
std::pair<double, double> array_dot_stats(std::span<const Eigen::Vector3d> h, std::span<const Eigen::Vector3d> g,
                                          bool normalize_h, const Eigen::Matrix3d& r) {
  const auto n = static_cast<double>(h.size());
  auto dot = [&](std::size_t i) {
    const Eigen::Vector3d hv = normalize_h ? Eigen::Vector3d(h[i].normalized()) : h[i];
    return g[i].normalized().dot(r * hv);
  };
  double sum = 0.0;
  for (std::size_t i = 0; i < h.size(); ++i) sum += dot(i);
  const double mean = sum / n;
  double ss = 0.0;
  for (std::size_t i = 0; i < h.size(); ++i) {
    const double e = dot(i) - mean;
    ss += e * e;
  }
  return {mean, std::sqrt(ss / n)};
}

// Tikhonov filter quantities for one lambda, from the singular values s of Phi and
// z = V^T Phi^T y (= s * beta with beta = U^T y): the SVD of Phi itself is never formed (the
// normal matrix Phi^T Phi = V diag(s^2) V^T gives s and V in O(N) time and memory).
// |Phi x - y|^2 = |y|^2 - sum (2 f - f^2) beta^2 with the filter factors f = s^2 / (s^2 + l^2).
struct TikhonovEval {
  double residual_sq;  // |Phi x - y|^2
  double solution_sq;  // |x|^2
  double dof;          // N - trace(A_lambda)
};

// What every lambda shares: beta = z / s over the nonzero singular values and |y_perp|^2.
struct TikhonovSpectrum {
  std::array<double, 9> s{};
  std::array<double, 9> s2{};
  std::array<double, 9> beta{};
  int count = 0;
  double y_perp_sq = 0.0;
  double n = 0.0;
};

TikhonovSpectrum tikhonov_spectrum(const Eigen::VectorXd& s, const Eigen::VectorXd& z, double y_sq, double n) {
  // In the form of the SVD solution: residual = |y_perp|^2 + sum (1 - f)^2 beta^2, with
  // |y_perp|^2 = |y|^2 - sum beta^2 over the nonzero singular values.
  TikhonovSpectrum t;
  double beta_sq = 0.0;
  for (Eigen::Index i = 0; i < s.size(); ++i) {
    if (!(s(i) > 0.0)) continue;
    const double beta = z(i) / s(i);
    beta_sq += beta * beta;
    t.s[static_cast<std::size_t>(t.count)] = s(i);
    t.s2[static_cast<std::size_t>(t.count)] = s(i) * s(i);
    t.beta[static_cast<std::size_t>(t.count)] = beta;
    ++t.count;
  }
  t.y_perp_sq = std::max(0.0, y_sq - beta_sq);
  t.n = n;
  return t;
}

TikhonovEval tikhonov_eval(const TikhonovSpectrum& t, double lambda) {
  const double l2 = lambda * lambda;
  TikhonovEval e{t.y_perp_sq, 0.0, t.n};
  for (std::size_t i = 0; i < static_cast<std::size_t>(t.count); ++i) {
    const double f = t.s2[i] / (t.s2[i] + l2);
    const double r = (1.0 - f) * t.beta[i];
    e.residual_sq += r * r;
    const double xi = f * t.beta[i] / t.s[i];
    e.solution_sq += xi * xi;
    e.dof -= f;
  }
  return e;
}

double gcv_value(const TikhonovSpectrum& t, double lambda) {
  const TikhonovEval e = tikhonov_eval(t, lambda);
  if (!(e.dof > 0.0)) return std::numeric_limits<double>::max();
  return e.residual_sq / (e.dof * e.dof);
}

// 10^t.
double exp10(double t) { return std::exp(t * std::numbers::ln10); }

// Signed curvature of the L-curve (x, y) = (log |Phi x - y|, log |x|) at log10(lambda) = t,
// by central differences in t. The L-curve corner (Hansen, "Rank-deficient and discrete
// ill-posed problems", 1998, ch. 7) is where it turns from the flat branch (residual falling,
// solution norm steady) to the steep one (solution norm growing on noise): the point of
// largest curvature with the corner's orientation.
double l_curve_curvature(const TikhonovSpectrum& t_spec, double t) {
  constexpr double kH = 0.02;
  auto point = [&](double tt) {
    const TikhonovEval e = tikhonov_eval(t_spec, exp10(tt));
    return Eigen::Vector2d(0.5 * std::log(std::max(e.residual_sq, 1e-300)), 0.5 * std::log(std::max(e.solution_sq, 1e-300)));
  };
  const Eigen::Vector2d p0 = point(t - kH);
  const Eigen::Vector2d p1 = point(t);
  const Eigen::Vector2d p2 = point(t + kH);
  const Eigen::Vector2d d1 = (p2 - p0) / (2.0 * kH);
  const Eigen::Vector2d d2 = (p2 - 2.0 * p1 + p0) / (kH * kH);
  const double speed_sq = d1.squaredNorm();
  if (!(speed_sq > 1e-12)) return 0.0;
  return (d1.x() * d2.y() - d2.x() * d1.y()) / std::pow(speed_sq, 1.5);
}

// Minimises (or maximises) f over log10(lambda) in [lo, hi]: grid, then golden section.
template <class F>
double search_log_lambda(F&& objective, double lo, double hi) {
  return detail::minimize_on_grid_then_golden(objective, lo, hi, 120, 40);
}

// Eigendecomposition of the normal equations Phi^T Phi of the rows kron(g_i, h_i)
// (x[3j + k] = R(j, k)) with right-hand side 1 (s = sqrt of the eigenvalues, descending).
struct LinearSystem {
  Eigen::VectorXd s;  // singular values of Phi, descending
  Eigen::MatrixXd v;  // right singular vectors (columns)
  Eigen::VectorXd z;  // V^T Phi^T y
  double y_sq = 0.0;  // |y|^2 = N
};

LinearSystem linear_system(const CiaMoments& m) {
  const Eigen::SelfAdjointEigenSolver<Matrix9d> eig(m.S);
  LinearSystem sys;
  sys.s.resize(9);
  sys.v.resize(9, 9);
  for (int i = 0; i < 9; ++i) {
    sys.s(i) = std::sqrt(std::max(0.0, eig.eigenvalues()(8 - i)));
    sys.v.col(i) = eig.eigenvectors().col(8 - i);
  }
  sys.z = sys.v.transpose() * m.s;
  sys.y_sq = m.n;
  return sys;
}

Eigen::Matrix3d reshape_row_major(const Eigen::VectorXd& x) {
  Eigen::Matrix3d m;
  for (int j = 0; j < 3; ++j) {
    for (int k = 0; k < 3; ++k) m(j, k) = x(3 * j + k);
  }
  return m;
}

// Rank-truncated linear solution (no regulariser): keep the singular values above the largest
// relative gap. Used only as an alternative starting point for the SO(3) solver.
Eigen::Matrix3d truncated_linear_start(const CiaMoments& m) {
  const LinearSystem sys = linear_system(m);
  const Eigen::VectorXd& s = sys.s;
  Eigen::Index keep = s.size();
  double best_gap = 1.0;
  for (Eigen::Index i = 0; i + 1 < s.size(); ++i) {
    const double gap = s(i + 1) > 0.0 ? s(i) / s(i + 1) : std::numeric_limits<double>::max();
    if (gap > best_gap && gap > 30.0) {
      best_gap = gap;
      keep = i + 1;
    }
  }
  Eigen::VectorXd x = Eigen::VectorXd::Zero(9);
  for (Eigen::Index i = 0; i < keep; ++i) {
    if (s(i) > 0.0) x += (sys.z(i) / (s(i) * s(i))) * sys.v.col(i);
  }
  return nearest_rotation(reshape_row_major(x));
}

struct So3Run {
  bool converged = false;
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  double c = 0.0;
  double cost = std::numeric_limits<double>::max();
  int iterations = 0;
};

// Gauss-Newton normal equations J^T J and J^T r of the residuals g^T R h - c from the moments.
// The Jacobian row of a sample is (Rh x g, -1): d/d delta of g^T Exp(delta) R h at delta = 0 is
// delta . (Rh x g). Rh x g = L phi with L (3 x 9) built from R (entry (a, 3c + k) is
// eps_abc R(b, k)), so J^T J = [L S L^T, -L s; ., N] and J^T r = [L (S x - c s); N c - s . x].
void normal_equations(const CiaMoments& m, const Eigen::Matrix3d& r, double c, Eigen::Matrix4d& hess,
                      Eigen::Vector4d& grad) {
  Eigen::Matrix<double, 3, 9> lever = Eigen::Matrix<double, 3, 9>::Zero();
  for (int k = 0; k < 3; ++k) {
    lever(0, 6 + k) = r(1, k);
    lever(0, 3 + k) = -r(2, k);
    lever(1, 0 + k) = r(2, k);
    lever(1, 6 + k) = -r(0, k);
    lever(2, 3 + k) = r(0, k);
    lever(2, 0 + k) = -r(1, k);
  }
  const Vector9d x = row_major(r);
  // Coefficient-wise products: these sizes are below what the blocked product pays off for.
  const Eigen::Matrix<double, 3, 9> ls = lever.lazyProduct(m.S);
  hess.topLeftCorner<3, 3>() = ls.lazyProduct(lever.transpose());
  const Eigen::Vector3d cross = -(lever * m.s);
  hess.topRightCorner<3, 1>() = cross;
  hess.bottomLeftCorner<1, 3>() = cross.transpose();
  hess(3, 3) = m.n;
  grad.head<3>() = ls * x - c * (lever * m.s);
  grad(3) = m.n * c - m.s.dot(x);
}

// Singular values (descending) and right singular vectors of the Jacobian from J^T J.
struct JacobianSpectrum {
  Eigen::Vector4d s;
  Eigen::Matrix4d v;
};

JacobianSpectrum spectrum_of(const Eigen::Matrix4d& hess) {
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> eig(hess);
  JacobianSpectrum out;
  for (int i = 0; i < 4; ++i) {
    out.s(i) = std::sqrt(std::max(0.0, eig.eigenvalues()(3 - i)));
    out.v.col(i) = eig.eigenvectors().col(3 - i);
  }
  return out;
}

So3Run run_levenberg_marquardt(const CiaMoments& m, const Eigen::Matrix3d& start, const CiaSo3Options& options) {
  So3Run run;
  run.R = start;
  run.c = moment_dot_stats(m, start).first;
  run.cost = moment_cost(m, run.R, run.c);
  double mu = 1e-6;
  Eigen::Matrix4d hess;
  Eigen::Vector4d grad;
  for (int it = 1; it <= options.max_iterations; ++it) {
    run.iterations = it;
    normal_equations(m, run.R, run.c, hess, grad);
    const Vector9d x = row_major(run.R);
    bool accepted = false;
    while (!accepted && mu < 1e16) {
      Eigen::Matrix4d damped = hess;
      damped.diagonal() += mu * hess.diagonal().cwiseMax(1e-12);
      const Eigen::Vector4d step = damped.ldlt().solve(-grad);
      if (!step.allFinite()) {
        mu *= 10.0;
        continue;
      }
      const Eigen::Matrix3d r_new = exp_so3(step.head<3>()) * run.R;
      const double c_new = run.c + step(3);
      const double change = cost_change(m, x, run.c, row_major(r_new), c_new);
      const double step_norm = step.norm();
      if (change <= 0.0) {
        const double decrease = -change;
        run.R = orthonormalised(r_new);
        run.c = c_new;
        run.cost = std::max(0.0, run.cost + change);
        mu = std::max(mu / 3.0, 1e-12);
        accepted = true;
        if (step_norm < options.step_tolerance || decrease <= options.cost_tolerance * std::max(run.cost, 1e-300)) {
          run.converged = true;
          return run;
        }
      } else {
        // No decrease for a step this small means we are at the minimum to rounding.
        if (step_norm < options.step_tolerance * 1e3) {
          run.converged = true;
          return run;
        }
        mu *= 4.0;
      }
    }
    if (!accepted) {
      // Damping exhausted: the gradient is zero to rounding.
      run.converged = grad.norm() <= 1e-12 * std::max(1.0, std::sqrt(run.cost));
      return run;
    }
  }
  return run;
}

}  // namespace

Eigen::Matrix3d nearest_rotation(const Eigen::Matrix3d& m) {
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(m, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Matrix3d u = svd.matrixU();
  const Eigen::Matrix3d v = svd.matrixV();
  Eigen::Matrix3d d = Eigen::Matrix3d::Identity();
  d(2, 2) = (u * v.transpose()).determinant() < 0.0 ? -1.0 : 1.0;
  return u * d * v.transpose();
}

namespace detail {

CiaResult solve_cia_linear(const CiaMoments& moments, const CiaLinearOptions& options, const CiaDotStats& exact_stats) {
  CiaResult result;
  if (moments.n < 9.0) {
    result.status = FitStatus::too_few_samples;
    return result;
  }
  if (!spread_enough(moments)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  if (options.lambda_rule == LambdaRule::fixed && !(std::isfinite(options.fixed_lambda) && options.fixed_lambda >= 0.0)) {
    result.status = FitStatus::invalid_input;
    return result;
  }

  const LinearSystem sys = linear_system(moments);
  const Eigen::VectorXd& s = sys.s;
  result.singular_values = s;
  result.condition_number = condition_of(s);
  const double smax = s(0);
  result.rank = static_cast<int>((s.array() > options.rank_tolerance * smax).count());
  // R needs at least two observed rows (6 components); fewer means the attitudes do not
  // separate the rotation (e.g. field and gravity both confined to one body plane).
  const auto informative = (s.array() > kMinInformativeSingular * smax).count();
  if (!(smax > 0.0) || informative < 6) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }

  const Eigen::VectorXd& z = sys.z;
  const TikhonovSpectrum spectrum = tikhonov_spectrum(s, z, sys.y_sq, sys.y_sq);

  // lambda search range: from well below the smallest useful singular value to the largest.
  const double lo = std::log10(smax) - 9.0;
  const double hi = std::log10(smax);
  double lambda = 0.0;
  switch (options.lambda_rule) {
    case LambdaRule::fixed:
      lambda = options.fixed_lambda;
      break;
    case LambdaRule::gcv:
      lambda = exp10(search_log_lambda([&](double t) { return gcv_value(spectrum, exp10(t)); }, lo, hi));
      break;
    case LambdaRule::l_curve:
      lambda = exp10(search_log_lambda([&](double t) { return kLCurveSign * l_curve_curvature(spectrum, t); }, lo, hi));
      break;
  }
  result.lambda = lambda;

  Eigen::VectorXd x = Eigen::VectorXd::Zero(9);
  const double l2 = lambda * lambda;
  for (Eigen::Index i = 0; i < s.size(); ++i) {
    const double denom = s(i) * s(i) + l2;
    if (denom > 0.0) x += (z(i) / denom) * sys.v.col(i);
  }
  result.unprojected = reshape_row_major(x);
  if (!result.unprojected.allFinite() || !(result.unprojected.norm() > 1e-12)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  // Planar gravity (two-axis rig): the row of R along the unobserved gravity direction w is
  // absent from the equations; what Tikhonov left of it is fitted noise. Remove it so that the
  // projection rebuilds that row from the two observed ones (R^T w = cross product).
  Eigen::Matrix3d x_observed = result.unprojected;
  {
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(moments.g_scatter);
    if (options.rebuild_unobserved_row && eig.eigenvalues()(0) < options.planar_gravity_ratio * eig.eigenvalues()(2)) {
      result.unobserved_direction = eig.eigenvectors().col(0);
      if (result.unobserved_direction.maxCoeff() < -result.unobserved_direction.minCoeff()) {
        result.unobserved_direction = -result.unobserved_direction;
      }
      x_observed = (Eigen::Matrix3d::Identity() - result.unobserved_direction * result.unobserved_direction.transpose()) *
                   result.unprojected;
    }
  }
  if (!(x_observed.norm() > 1e-12)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  const Eigen::Matrix3d r = nearest_rotation(x_observed);
  const auto [mean, rms] = dot_stats(moments, r, exact_stats);
  result.R = r;
  result.dot_c = mean;
  result.residual_rms = rms;
  result.rotation_angle_deg = rotation_angle_deg(r);
  result.status = FitStatus::ok;
  return result;
}

CiaResult solve_cia_so3(const CiaMoments& moments, const CiaSo3Options& options, const CiaDotStats& exact_stats) {
  CiaResult result;
  if (moments.n < 6.0) {
    result.status = FitStatus::too_few_samples;
    return result;
  }
  if (!spread_enough(moments)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  if (!options.initial_R.allFinite() || options.max_iterations < 1) {
    result.status = FitStatus::invalid_input;
    return result;
  }
  const Eigen::Matrix3d start = nearest_rotation(options.initial_R);

  // Structural observability: the Jacobian at the start must have full rank 4.
  {
    Eigen::Matrix4d hess;
    Eigen::Vector4d grad;
    normal_equations(moments, start, moment_dot_stats(moments, start).first, hess, grad);
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> eig(hess, Eigen::EigenvaluesOnly);
    Eigen::Vector4d s;
    for (int i = 0; i < 4; ++i) s(i) = std::sqrt(std::max(0.0, eig.eigenvalues()(3 - i)));
    if (!(s(3) > options.degeneracy_tolerance * s(0))) {
      result.singular_values = s;
      result.condition_number = condition_of(s);
      result.rank = static_cast<int>((s.array() > options.degeneracy_tolerance * s(0)).count());
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
  }

  So3Run best = run_levenberg_marquardt(moments, start, options);
  if (options.retry_from_linear && !best.converged) {
    const So3Run alt = run_levenberg_marquardt(moments, truncated_linear_start(moments), options);
    if (alt.converged || alt.cost < best.cost) {
      const int total = best.iterations + alt.iterations;
      best = alt;
      best.iterations = total;
    }
  }

  Eigen::Matrix4d hess;
  Eigen::Vector4d grad;
  normal_equations(moments, best.R, best.c, hess, grad);
  const JacobianSpectrum spectrum = spectrum_of(hess);
  const Eigen::VectorXd s = spectrum.s;
  result.singular_values = s;
  result.condition_number = condition_of(s);
  result.rank = static_cast<int>((s.array() > options.degeneracy_tolerance * s(0)).count());
  result.iterations = best.iterations;
  if (result.rank < 4 || !best.R.allFinite() || !std::isfinite(best.c)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }

  const auto [mean, rms] = dot_stats(moments, best.R, exact_stats);
  // Sum of (e_i - c)^2 = N (rms^2 + (mean - c)^2).
  const double cost = exact_stats ? moments.n * (rms * rms + (mean - best.c) * (mean - best.c)) : best.cost;
  const double sigma2 = cost / std::max(1.0, moments.n - 4.0);
  Eigen::Matrix4d inv_hess = Eigen::Matrix4d::Zero();
  for (Eigen::Index i = 0; i < 4; ++i) {
    inv_hess += spectrum.v.col(i) * spectrum.v.col(i).transpose() / (s(i) * s(i));
  }
  result.covariance = sigma2 * inv_hess;
  result.rotation_sigma_deg = result.covariance.diagonal().head<3>().cwiseMax(0.0).cwiseSqrt() * kDegPerRad;

  result.R = best.R;
  result.dot_c = mean;
  result.residual_rms = rms;
  result.rotation_angle_deg = rotation_angle_deg(best.R);
  result.status = best.converged ? FitStatus::ok : FitStatus::did_not_converge;
  if (!best.converged) result.R = Eigen::Matrix3d::Identity();
  return result;
}

}  // namespace detail

CiaResult solve_cia_linear(std::span<const Eigen::Vector3d> h_input, std::span<const Eigen::Vector3d> g_body,
                           const CiaLinearOptions& options) {
  CiaMoments moments;
  CiaResult result;
  result.status = moments_of(h_input, g_body, 9, options.normalize_h, moments);
  if (result.status != FitStatus::ok) return result;
  return detail::solve_cia_linear(moments, options, [&](const Eigen::Matrix3d& r) {
    return array_dot_stats(h_input, g_body, options.normalize_h, r);
  });
}

CiaResult solve_cia_so3(std::span<const Eigen::Vector3d> h_input, std::span<const Eigen::Vector3d> g_body,
                        const CiaSo3Options& options) {
  CiaMoments moments;
  CiaResult result;
  result.status = moments_of(h_input, g_body, 6, options.normalize_h, moments);
  if (result.status != FitStatus::ok) return result;
  return detail::solve_cia_so3(moments, options, [&](const Eigen::Matrix3d& r) {
    return array_dot_stats(h_input, g_body, options.normalize_h, r);
  });
}

}  // namespace compass::calib
