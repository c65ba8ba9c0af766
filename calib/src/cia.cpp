// Constant intersection angle solvers (see cia.hpp for the method and conventions).
#include "compass/calib/cia.hpp"
#include "scalar_search.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <vector>

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <Eigen/SVD>

namespace compass::calib {

namespace {

constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr double kLCurveSign = -1.0;
/// Singular values of Phi above this fraction of the largest count as informative.
constexpr double kMinInformativeSingular = 1e-4;

// Validates the two input arrays and returns the unit gravity directions (normalised), or a
// status explaining why they cannot be used.
FitStatus check_inputs(std::span<const Eigen::Vector3d> h, std::span<const Eigen::Vector3d> g, std::size_t min_samples,
                       std::vector<Eigen::Vector3d>& g_unit) {
  if (h.size() != g.size()) return FitStatus::invalid_input;
  for (std::size_t i = 0; i < h.size(); ++i) {
    if (!h[i].allFinite() || !g[i].allFinite()) return FitStatus::invalid_input;
  }
  if (h.size() < min_samples) return FitStatus::too_few_samples;
  g_unit.resize(g.size());
  for (std::size_t i = 0; i < g.size(); ++i) {
    const double gn = g[i].norm();
    const double hn = h[i].norm();
    if (!(gn > 1e-12) || !(hn > 1e-12)) return FitStatus::invalid_input;
    g_unit[i] = g[i] / gn;
  }
  // Coverage: the gravity directions (and the field directions) must not all be parallel,
  // otherwise the rotation about that common direction is unobservable.
  auto spread = [](auto&& vec_of, std::size_t n) {
    Eigen::Matrix3d scatter = Eigen::Matrix3d::Zero();
    for (std::size_t i = 0; i < n; ++i) {
      const Eigen::Vector3d u = vec_of(i);
      scatter += u * u.transpose();
    }
    scatter /= static_cast<double>(n);
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(scatter, Eigen::EigenvaluesOnly);
    return eig.eigenvalues()(1);  // second smallest: ~0 when all directions are parallel
  };
  const double g_spread = spread([&](std::size_t i) { return g_unit[i]; }, g.size());
  const double h_spread = spread([&](std::size_t i) { return Eigen::Vector3d(h[i].normalized()); }, h.size());
  if (!(g_spread > 1e-8) || !(h_spread > 1e-8)) return FitStatus::degenerate_coverage;
  return FitStatus::ok;
}

// The field vectors the solvers use: unit length (default) or as given. check_inputs has
// already rejected zero and non-finite vectors.
std::vector<Eigen::Vector3d> prepare_h(std::span<const Eigen::Vector3d> h, bool normalize) {
  std::vector<Eigen::Vector3d> out(h.begin(), h.end());
  if (normalize) {
    for (auto& v : out) v.normalize();
  }
  return out;
}

Eigen::Matrix3d exp_so3(const Eigen::Vector3d& w) {
  const double angle = w.norm();
  if (angle < 1e-300) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(angle, w / angle).toRotationMatrix();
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

// Residual statistics of g^T R h - c for a given R: returns (mean of g^T R h, rms about it).
std::pair<double, double> dot_stats(std::span<const Eigen::Vector3d> h, const std::vector<Eigen::Vector3d>& g,
                                    const Eigen::Matrix3d& r) {
  const auto n = static_cast<double>(h.size());
  double sum = 0.0;
  for (std::size_t i = 0; i < h.size(); ++i) sum += g[i].dot(r * h[i]);
  const double mean = sum / n;
  double ss = 0.0;
  for (std::size_t i = 0; i < h.size(); ++i) {
    const double e = g[i].dot(r * h[i]) - mean;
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

TikhonovEval tikhonov_eval(const Eigen::VectorXd& s, const Eigen::VectorXd& z, double y_sq, double n, double lambda) {
  // In the form of the SVD solution: residual = |y_perp|^2 + sum (1 - f)^2 beta^2, with
  // |y_perp|^2 = |y|^2 - sum beta^2 over the nonzero singular values.
  const double l2 = lambda * lambda;
  double beta_sq = 0.0;
  for (Eigen::Index i = 0; i < s.size(); ++i) {
    if (s(i) > 0.0) beta_sq += (z(i) / s(i)) * (z(i) / s(i));
  }
  TikhonovEval e{std::max(0.0, y_sq - beta_sq), 0.0, n};
  for (Eigen::Index i = 0; i < s.size(); ++i) {
    if (!(s(i) > 0.0)) continue;
    const double s2 = s(i) * s(i);
    const double f = s2 / (s2 + l2);
    const double beta = z(i) / s(i);
    const double r = (1.0 - f) * beta;
    e.residual_sq += r * r;
    const double xi = f * beta / s(i);
    e.solution_sq += xi * xi;
    e.dof -= f;
  }
  return e;
}

double gcv_value(const Eigen::VectorXd& s, const Eigen::VectorXd& z, double y_sq, double n, double lambda) {
  const TikhonovEval e = tikhonov_eval(s, z, y_sq, n, lambda);
  if (!(e.dof > 0.0)) return std::numeric_limits<double>::max();
  return e.residual_sq / (e.dof * e.dof);
}

// Signed curvature of the L-curve (x, y) = (log |Phi x - y|, log |x|) at log10(lambda) = t,
// by central differences in t. The L-curve corner (Hansen, "Rank-deficient and discrete
// ill-posed problems", 1998, ch. 7) is where it turns from the flat branch (residual falling,
// solution norm steady) to the steep one (solution norm growing on noise): the point of
// largest curvature with the corner's orientation.
double l_curve_curvature(const Eigen::VectorXd& s, const Eigen::VectorXd& z, double y_sq, double n, double t) {
  constexpr double kH = 0.02;
  auto point = [&](double tt) {
    const TikhonovEval e = tikhonov_eval(s, z, y_sq, n, std::pow(10.0, tt));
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

// Normal equations of the rows kron(g_i, h_i) (x[3j + k] = R(j, k)) with right-hand side 1:
// Phi^T Phi, Phi^T y and their eigendecomposition (s = sqrt of the eigenvalues, descending).
struct LinearSystem {
  Eigen::VectorXd s;  // singular values of Phi, descending
  Eigen::MatrixXd v;  // right singular vectors (columns)
  Eigen::VectorXd z;  // V^T Phi^T y
  double y_sq = 0.0;  // |y|^2 = N
};

LinearSystem linear_system(std::span<const Eigen::Vector3d> h, const std::vector<Eigen::Vector3d>& g) {
  using Matrix9d = Eigen::Matrix<double, 9, 9>;
  using Vector9d = Eigen::Matrix<double, 9, 1>;
  Matrix9d normal = Matrix9d::Zero();
  Vector9d rhs = Vector9d::Zero();
  Vector9d row;
  for (std::size_t i = 0; i < h.size(); ++i) {
    for (int j = 0; j < 3; ++j) row.segment<3>(3 * j) = g[i](j) * h[i];
    normal.selfadjointView<Eigen::Lower>().rankUpdate(row);
    rhs += row;
  }
  normal = Matrix9d(normal.selfadjointView<Eigen::Lower>());
  const Eigen::SelfAdjointEigenSolver<Matrix9d> eig(normal);
  LinearSystem sys;
  sys.s.resize(9);
  sys.v.resize(9, 9);
  for (int i = 0; i < 9; ++i) {
    sys.s(i) = std::sqrt(std::max(0.0, eig.eigenvalues()(8 - i)));
    sys.v.col(i) = eig.eigenvectors().col(8 - i);
  }
  sys.z = sys.v.transpose() * rhs;
  sys.y_sq = static_cast<double>(h.size());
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
Eigen::Matrix3d truncated_linear_start(std::span<const Eigen::Vector3d> h, const std::vector<Eigen::Vector3d>& g) {
  const LinearSystem sys = linear_system(h, g);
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

// Gauss-Newton normal equations J^T J and J^T r of the residuals g^T R h - c, accumulated
// without forming the N x 4 Jacobian.
void normal_equations(std::span<const Eigen::Vector3d> h, const std::vector<Eigen::Vector3d>& g,
                      const Eigen::Matrix3d& r, double c, Eigen::Matrix4d& hess, Eigen::Vector4d& grad) {
  hess.setZero();
  grad.setZero();
  Eigen::Vector4d row;
  for (std::size_t i = 0; i < h.size(); ++i) {
    const Eigen::Vector3d rh = r * h[i];
    const Eigen::Vector3d& gi = g[i];
    // d/d delta of g^T Exp(delta) R h at delta = 0: g^T (delta x Rh) = delta . (Rh x g).
    row.head<3>() = rh.cross(gi);
    row(3) = -1.0;
    hess.selfadjointView<Eigen::Lower>().rankUpdate(row);
    grad += (gi.dot(rh) - c) * row;
  }
  hess = Eigen::Matrix4d(hess.selfadjointView<Eigen::Lower>());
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

double cost_of(std::span<const Eigen::Vector3d> h, const std::vector<Eigen::Vector3d>& g, const Eigen::Matrix3d& r,
               double c) {
  double sum = 0.0;
  for (std::size_t i = 0; i < h.size(); ++i) {
    const double e = g[i].dot(r * h[i]) - c;
    sum += e * e;
  }
  return sum;
}

So3Run run_levenberg_marquardt(std::span<const Eigen::Vector3d> h, const std::vector<Eigen::Vector3d>& g,
                               const Eigen::Matrix3d& start, const CiaSo3Options& options) {
  So3Run run;
  run.R = start;
  run.c = dot_stats(h, g, start).first;
  run.cost = cost_of(h, g, run.R, run.c);
  double mu = 1e-6;
  Eigen::Matrix4d hess;
  Eigen::Vector4d grad;
  for (int it = 1; it <= options.max_iterations; ++it) {
    run.iterations = it;
    normal_equations(h, g, run.R, run.c, hess, grad);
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
      const double cost_new = cost_of(h, g, r_new, c_new);
      const double step_norm = step.norm();
      if (cost_new <= run.cost) {
        const double decrease = run.cost - cost_new;
        run.R = nearest_rotation(r_new);  // keep exactly orthonormal
        run.c = c_new;
        run.cost = cost_new;
        mu = std::max(mu / 3.0, 1e-12);
        accepted = true;
        if (step_norm < options.step_tolerance || decrease <= options.cost_tolerance * std::max(cost_new, 1e-300)) {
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

CiaResult solve_cia_linear(std::span<const Eigen::Vector3d> h_input, std::span<const Eigen::Vector3d> g_body,
                           const CiaLinearOptions& options) {
  CiaResult result;
  std::vector<Eigen::Vector3d> g;
  result.status = check_inputs(h_input, g_body, 9, g);
  if (result.status != FitStatus::ok) return result;
  const std::vector<Eigen::Vector3d> h_used = prepare_h(h_input, options.normalize_h);
  const std::span<const Eigen::Vector3d> h_sphere(h_used);
  if (options.lambda_rule == LambdaRule::fixed && !(std::isfinite(options.fixed_lambda) && options.fixed_lambda >= 0.0)) {
    result.status = FitStatus::invalid_input;
    return result;
  }

  const LinearSystem sys = linear_system(h_sphere, g);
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

  const auto n = sys.y_sq;
  const Eigen::VectorXd& z = sys.z;
  const double y_sq = sys.y_sq;

  // lambda search range: from well below the smallest useful singular value to the largest.
  const double lo = std::log10(smax) - 9.0;
  const double hi = std::log10(smax);
  double lambda = 0.0;
  switch (options.lambda_rule) {
    case LambdaRule::fixed:
      lambda = options.fixed_lambda;
      break;
    case LambdaRule::gcv:
      lambda = std::pow(10.0, search_log_lambda(
                                  [&](double t) { return gcv_value(s, z, y_sq, n, std::pow(10.0, t)); }, lo, hi));
      break;
    case LambdaRule::l_curve:
      lambda = std::pow(10.0, search_log_lambda(
                                  [&](double t) { return kLCurveSign * l_curve_curvature(s, z, y_sq, n, t); },
                                  lo, hi));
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
    Eigen::Matrix3d scatter = Eigen::Matrix3d::Zero();
    for (const auto& gi : g) scatter += gi * gi.transpose();
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(scatter);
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
  const auto [mean, rms] = dot_stats(h_sphere, g, r);
  result.R = r;
  result.dot_c = mean;
  result.residual_rms = rms;
  result.rotation_angle_deg = rotation_angle_deg(r);
  result.status = FitStatus::ok;
  return result;
}

CiaResult solve_cia_so3(std::span<const Eigen::Vector3d> h_input, std::span<const Eigen::Vector3d> g_body,
                        const CiaSo3Options& options) {
  CiaResult result;
  std::vector<Eigen::Vector3d> g;
  result.status = check_inputs(h_input, g_body, 6, g);
  if (result.status != FitStatus::ok) return result;
  const std::vector<Eigen::Vector3d> h_used = prepare_h(h_input, options.normalize_h);
  const std::span<const Eigen::Vector3d> h_sphere(h_used);
  if (!options.initial_R.allFinite() || options.max_iterations < 1) {
    result.status = FitStatus::invalid_input;
    return result;
  }
  const Eigen::Matrix3d start = nearest_rotation(options.initial_R);

  // Structural observability: the Jacobian at the start must have full rank 4.
  {
    Eigen::Matrix4d hess;
    Eigen::Vector4d grad;
    normal_equations(h_sphere, g, start, dot_stats(h_sphere, g, start).first, hess, grad);
    const Eigen::VectorXd s = spectrum_of(hess).s;
    if (!(s(3) > options.degeneracy_tolerance * s(0))) {
      result.singular_values = s;
      result.condition_number = condition_of(s);
      result.rank = static_cast<int>((s.array() > options.degeneracy_tolerance * s(0)).count());
      result.status = FitStatus::degenerate_coverage;
      return result;
    }
  }

  So3Run best = run_levenberg_marquardt(h_sphere, g, start, options);
  if (options.retry_from_linear && !best.converged) {
    const So3Run alt = run_levenberg_marquardt(h_sphere, g, truncated_linear_start(h_sphere, g), options);
    if (alt.converged || alt.cost < best.cost) {
      const int total = best.iterations + alt.iterations;
      best = alt;
      best.iterations = total;
    }
  }

  Eigen::Matrix4d hess;
  Eigen::Vector4d grad;
  normal_equations(h_sphere, g, best.R, best.c, hess, grad);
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

  const auto n = static_cast<double>(h_sphere.size());
  const double sigma2 = best.cost / std::max(1.0, n - 4.0);
  Eigen::Matrix4d inv_hess = Eigen::Matrix4d::Zero();
  for (Eigen::Index i = 0; i < 4; ++i) {
    inv_hess += spectrum.v.col(i) * spectrum.v.col(i).transpose() / (s(i) * s(i));
  }
  result.covariance = sigma2 * inv_hess;
  result.rotation_sigma_deg = result.covariance.diagonal().head<3>().cwiseMax(0.0).cwiseSqrt() * kDegPerRad;

  result.R = best.R;
  const auto [mean, rms] = dot_stats(h_sphere, g, best.R);
  result.dot_c = mean;
  result.residual_rms = rms;
  result.rotation_angle_deg = rotation_angle_deg(best.R);
  result.status = best.converged ? FitStatus::ok : FitStatus::did_not_converge;
  if (!best.converged) result.R = Eigen::Matrix3d::Identity();
  return result;
}

}  // namespace compass::calib
