// Li & Griffiths (2004) ellipsoid-specific least squares (ellipsoid.hpp).
#include "compass/calib/ellipsoid.hpp"
#include "fit_internals.hpp"

#include <algorithm>
#include <cmath>

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>

namespace compass::calib {

namespace {

using Vector10d = Eigen::Matrix<double, 10, 1>;
using Matrix10d = Eigen::Matrix<double, 10, 10>;
using Matrix6d = Eigen::Matrix<double, 6, 6>;

bool finite(const Eigen::Vector3d& v) { return v.allFinite(); }

// The 10x10 scatter D^T D of the design rows [x^2 y^2 z^2 2yz 2xz 2xy 2x 2y 2z 1]: its 55
// entries are multiples of 35 sums of monomials of degree <= 4, gathered per point as the outer
// products of q = (x^2, y^2, z^2, yz, xz, xy) with itself and with (x, y, z) (a third of the
// arithmetic of the 10x10 rank-1 update; at 1e5 points the scatter was the fit's largest cost).
class DesignScatter {
 public:
  void add(const Eigen::Vector3d& y) {
    Vector6 q;
    q << y.x() * y.x(), y.y() * y.y(), y.z() * y.z(), y.y() * y.z(), y.x() * y.z(), y.x() * y.y();
    qq_.noalias() += q * q.transpose();
    qy_.noalias() += q * y.transpose();
    q1_ += q;
    y1_ += y;
    count_ += 1.0;
  }
  Matrix10d sum() const {
    const Vector6 c = (Vector6() << 1.0, 1.0, 1.0, 2.0, 2.0, 2.0).finished();  // design column = c q
    Matrix10d s;
    s.topLeftCorner<6, 6>() = c.asDiagonal() * qq_ * c.asDiagonal();
    s.block<6, 3>(0, 6) = 2.0 * (c.asDiagonal() * qy_);
    s.block<6, 1>(0, 9) = c.asDiagonal() * q1_;
    // sum (2 y_k)(2 y_l) = 4 sum y_k y_l, entries of q1.
    constexpr int kPair[3][3] = {{0, 5, 4}, {5, 1, 3}, {4, 3, 2}};
    for (int k = 0; k < 3; ++k) {
      for (int l = 0; l < 3; ++l) s(6 + k, 6 + l) = 4.0 * q1_(kPair[k][l]);
    }
    s.block<3, 1>(6, 9) = 2.0 * y1_;
    s(9, 9) = count_;
    s.bottomLeftCorner<4, 6>() = s.topRightCorner<6, 4>().transpose();
    s.block<1, 3>(9, 6) = s.block<3, 1>(6, 9).transpose();
    return s;
  }

 private:
  using Vector6 = Eigen::Matrix<double, 6, 1>;
  Eigen::Matrix<double, 6, 6> qq_ = Eigen::Matrix<double, 6, 6>::Zero();
  Eigen::Matrix<double, 6, 3> qy_ = Eigen::Matrix<double, 6, 3>::Zero();
  Vector6 q1_ = Vector6::Zero();
  Eigen::Vector3d y1_ = Eigen::Vector3d::Zero();
  double count_ = 0.0;
};

Eigen::Matrix3d quadric_matrix(const Vector10d& v) {
  Eigen::Matrix3d a;
  a << v(0), v(5), v(4), v(5), v(1), v(3), v(4), v(3), v(2);
  return a;
}

// Constraint 4J - I^2 = v1^T C1 v1 (k = 4), and its inverse.
Matrix6d constraint_inverse() {
  Matrix6d inv = Matrix6d::Zero();
  inv.topLeftCorner<3, 3>() << 0.0, 0.5, 0.5, 0.5, 0.0, 0.5, 0.5, 0.5, 0.0;
  inv.bottomRightCorner<3, 3>() = -0.25 * Eigen::Matrix3d::Identity();
  return inv;
}

Matrix6d constraint() {
  Matrix6d c = Matrix6d::Zero();
  c.topLeftCorner<3, 3>() << -1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0;
  c.bottomRightCorner<3, 3>() = -4.0 * Eigen::Matrix3d::Identity();
  return c;
}

// The eigenvector of C1^-1 M with the positive eigenvalue (M = S11 - S12 S22^-1 S21, positive
// definite with noisy data), by inverse iteration v <- M^-1 C1 v from the sphere's quadric.
// C1 has one positive eigenvalue, so C1^-1 M has exactly one (Sylvester's law of inertia), and
// for data on an ellipsoid it is the smallest in magnitude (about the noise): the iteration
// converges to it within a few steps, at a fraction of the general eigensolver's cost. False
// when M is not positive definite, the iteration does not settle or lands on a negative
// eigenvalue: the caller then uses the general eigensolver.
bool positive_eigenvector(const Matrix6d& m, const Matrix6d& c1, Eigen::Matrix<double, 6, 1>& out) {
  const Eigen::LLT<Matrix6d> llt(m);
  if (llt.info() != Eigen::Success) return false;
  Eigen::Matrix<double, 6, 1> v;
  v << 1.0, 1.0, 1.0, 0.0, 0.0, 0.0;
  v.normalize();
  for (int it = 0; it < 40; ++it) {
    Eigen::Matrix<double, 6, 1> w = llt.solve(c1 * v);
    const double norm = w.norm();
    if (!(norm > 0.0) || !std::isfinite(norm)) return false;
    w /= norm;
    if (w.dot(v) < 0.0) w = -w;
    const double change = (w - v).norm();
    v = w;
    if (change <= 1e-14) break;
    if (it == 39) return false;
  }
  const double constraint = v.dot(c1 * v);
  if (!(constraint > 0.0)) return false;
  // Residual of M v = lambda C1 v at the Rayleigh quotient.
  const Eigen::Matrix<double, 6, 1> mv = m * v;
  const double lambda = v.dot(mv) / constraint;
  if (!(lambda >= 0.0) || (mv - lambda * (c1 * v)).norm() > 1e-10 * mv.norm() + 1e-300) return false;
  out = v;
  return true;
}

}  // namespace

namespace detail {

EllipsoidFit fit_ellipsoid(const Vec3View& points, const EllipsoidFitOptions& options) {
  EllipsoidFit fit;
  fit.count = points.size();
  if (points.size() < 10) {
    fit.status = FitStatus::too_few_samples;
    return fit;
  }
  // Pass 1: finiteness and mean.
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Eigen::Vector3d& p = points[i];
    if (!finite(p)) {
      fit.status = FitStatus::invalid_input;
      return fit;
    }
    mean += p;
  }
  const double n = static_cast<double>(points.size());
  mean /= n;
  // Pass 2: the scatter matrix of the centred points (10x10), which holds their covariance.
  DesignScatter design_scatter;
  for (std::size_t i = 0; i < points.size(); ++i) design_scatter.add(points[i] - mean);
  Matrix10d scatter = design_scatter.sum();
  // The covariance of the centred points is in the scatter: D's columns 6..8 are 2y, its last 1.
  const Eigen::Matrix3d covariance = (0.25 / n) * scatter.block<3, 3>(6, 6);
  if (!covariance.allFinite() || !scatter.allFinite()) {
    fit.status = FitStatus::invalid_input;
    return fit;
  }
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> cov_eig;
  cov_eig.computeDirect(covariance, Eigen::EigenvaluesOnly);
  const Eigen::Vector3d spread = cov_eig.eigenvalues();
  if (!(spread(2) > 0.0) || spread(0) < options.min_thickness_ratio * spread(2)) {
    fit.status = FitStatus::degenerate_coverage;
    return fit;
  }
  // Scale to unit RMS distance: y = (p - mean) / s, D columns scale by s^-2 / s^-1 / 1.
  const double s = std::sqrt(covariance.trace());
  Vector10d t;
  t << Eigen::Matrix<double, 6, 1>::Constant(1.0 / (s * s)), Eigen::Vector3d::Constant(1.0 / s), 1.0;
  scatter = t.asDiagonal() * scatter * t.asDiagonal();

  const Matrix6d s11 = scatter.topLeftCorner<6, 6>();
  const Eigen::Matrix<double, 6, 4> s12 = scatter.topRightCorner<6, 4>();
  const Eigen::Matrix4d s22 = scatter.bottomRightCorner<4, 4>();
  const Eigen::FullPivLU<Eigen::Matrix4d> s22_lu(s22);
  if (!s22_lu.isInvertible() || s22_lu.rcond() < 1e-14) {
    fit.status = FitStatus::degenerate_coverage;
    return fit;
  }
  const Eigen::Matrix<double, 4, 6> s22_inv_s21 = s22_lu.solve(s12.transpose());
  const Matrix6d reduced = s11 - s12 * s22_inv_s21;
  const Matrix6d c1 = constraint();
  Eigen::Matrix<double, 6, 1> solution;
  if (!positive_eigenvector(reduced, c1, solution)) {
    const Matrix6d m = constraint_inverse() * reduced;
    const Eigen::EigenSolver<Matrix6d> eig(m);
    if (eig.info() != Eigen::Success) {
      fit.status = FitStatus::not_positive_definite;
      return fit;
    }
    // The solution is the eigenvector on which the constraint is positive (Li & Griffiths: the
    // single positive eigenvalue; with exact data that eigenvalue is zero up to rounding).
    int best = -1;
    double best_constraint = 0.0;
    for (int i = 0; i < 6; ++i) {
      if (std::abs(eig.eigenvalues()(i).imag()) > 1e-9 * (1.0 + std::abs(eig.eigenvalues()(i).real()))) continue;
      Eigen::Matrix<double, 6, 1> v = eig.eigenvectors().col(i).real();
      const double norm = v.norm();
      if (!(norm > 0.0)) continue;
      v /= norm;
      const double value = v.dot(c1 * v);
      if (value > best_constraint) {
        best_constraint = value;
        best = i;
      }
    }
    if (best < 0) {
      fit.status = FitStatus::not_positive_definite;
      return fit;
    }
    solution = eig.eigenvectors().col(best).real();
  }
  Vector10d v;
  v.head<6>() = solution;
  v.tail<4>() = -s22_inv_s21 * v.head<6>();

  // Centre and normalised shape in the scaled frame, then back to input units.
  const Eigen::Matrix3d a6 = quadric_matrix(v);
  const Eigen::Vector3d u = v.segment<3>(6);
  const Eigen::FullPivLU<Eigen::Matrix3d> a6_lu(a6);
  if (!a6_lu.isInvertible()) {
    fit.status = FitStatus::not_positive_definite;
    return fit;
  }
  const Eigen::Vector3d center_y = -a6_lu.solve(u);
  const double k0 = center_y.dot(a6 * center_y) - v(9);
  if (!std::isfinite(k0) || k0 == 0.0) {
    fit.status = FitStatus::not_positive_definite;
    return fit;
  }
  Eigen::Matrix3d a = a6 / (k0 * s * s);
  a = 0.5 * (a + a.transpose());
  const Eigen::Vector3d center = mean + s * center_y;
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> a_eig(a);
  const Eigen::Vector3d lambda = a_eig.eigenvalues();
  if (!a.allFinite() || !center.allFinite() || !(lambda(0) > 0.0)) {
    fit.status = FitStatus::not_positive_definite;
    return fit;
  }
  fit.center = center;
  fit.A = a;
  fit.eigenvalues = lambda;
  // Ascending eigenvalues = descending radii; store radii ascending.
  for (int i = 0; i < 3; ++i) {
    fit.radii(i) = 1.0 / std::sqrt(lambda(2 - i));
    fit.axes.col(i) = a_eig.eigenvectors().col(2 - i);
  }
  if (fit.axes.determinant() < 0.0) fit.axes.col(2) = -fit.axes.col(2);
  fit.condition_number = lambda(2) / lambda(0);
  fit.mean_radius = std::pow(lambda.prod(), -1.0 / 6.0);
  Vector10d q;
  const Eigen::Vector3d ac = -a * center;
  q << a(0, 0), a(1, 1), a(2, 2), a(1, 2), a(0, 2), a(0, 1), ac.x(), ac.y(), ac.z(), center.dot(a * center) - 1.0;
  fit.quadric = q / q.norm();

  // Pass 3: geometric residuals.
  double sum_sq = 0.0;
  double peak = 0.0;
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Eigen::Vector3d d = points[i] - center;
    const double r = std::sqrt(std::max(0.0, d.dot(a * d))) - 1.0;
    sum_sq += r * r;
    peak = std::max(peak, std::abs(r));
  }
  fit.residual_rms = std::sqrt(sum_sq / n);
  fit.residual_max = peak;
  fit.status = fit.residual_rms > options.max_residual_rms ? FitStatus::not_positive_definite : FitStatus::ok;
  return fit;
}

}  // namespace detail

EllipsoidFit fit_ellipsoid(std::span<const Eigen::Vector3d> points, const EllipsoidFitOptions& options) {
  return detail::fit_ellipsoid(detail::Vec3View(points), options);
}

Eigen::Matrix3d calibration_matrix_symmetric(const Eigen::Matrix3d& A) {
  if (!A.allFinite()) return Eigen::Matrix3d::Zero();
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(0.5 * (A + A.transpose()));
  if (eig.info() != Eigen::Success || !(eig.eigenvalues()(0) > 0.0)) return Eigen::Matrix3d::Zero();
  return eig.eigenvectors() * eig.eigenvalues().cwiseSqrt().asDiagonal() * eig.eigenvectors().transpose();
}

Eigen::Matrix3d calibration_matrix_cholesky(const Eigen::Matrix3d& A) {
  if (!A.allFinite()) return Eigen::Matrix3d::Zero();
  const Eigen::LLT<Eigen::Matrix3d> llt(0.5 * (A + A.transpose()));
  if (llt.info() != Eigen::Success) return Eigen::Matrix3d::Zero();
  Eigen::Matrix3d u = llt.matrixU();
  return u;
}

void ellipsoid_residuals(const EllipsoidFit& fit, std::span<const Eigen::Vector3d> points, std::span<double> out) {
  const std::size_t n = std::min(points.size(), out.size());
  for (std::size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d d = points[i] - fit.center;
    out[i] = std::sqrt(std::max(0.0, d.dot(fit.A * d))) - 1.0;
  }
}

}  // namespace compass::calib
