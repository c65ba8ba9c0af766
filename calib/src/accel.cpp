// Accelerometer calibration routes and direction coverage (accel.hpp).
#include "compass/calib/accel.hpp"

#include <algorithm>
#include <cmath>
#include <vector>

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>

#include "compass/calib/attitude.hpp"
#include "compass/calib/ellipsoid.hpp"
#include "fit_internals.hpp"

namespace compass::calib {

namespace {

constexpr std::size_t kMinAccelSamples = 10;

bool all_finite(const detail::Vec3View& v) {
  for (std::size_t i = 0; i < v.size(); ++i) {
    if (!v[i].allFinite()) return false;
  }
  return true;
}

// Fills the unobserved columns of an upper triangular C: the diagonal with the mean observed
// diagonal scale (the columns carry the units of the data), the rest of the column with zero.
void fill_unobserved(Eigen::Matrix3d& c, const std::array<bool, 3>& observed) {
  double sum = 0.0;
  int count = 0;
  for (int j = 0; j < 3; ++j) {
    if (observed[j]) {
      sum += c(j, j);
      ++count;
    }
  }
  const double fill = count > 0 ? sum / count : 1.0;
  for (int j = 0; j < 3; ++j) {
    if (observed[j]) continue;
    c.col(j).setZero();
    c(j, j) = fill;
  }
}

Eigen::Matrix3d upper_inverse(const Eigen::Matrix3d& c) {
  Eigen::Matrix3d u = c.triangularView<Eigen::Upper>().solve(Eigen::Matrix3d::Identity());
  u.triangularView<Eigen::StrictlyLower>().setZero();
  return u;
}

// Direct ellipse-specific conic fit (Fitzgibbon et al. 1999, in the block form of Halir &
// Flusser 1998) of 2-D points: a x^2 + b y^2 + 2h xy + 2p x + 2q y + d = 0 with ab - h^2 = 1.
// Out: centre and the 2x2 matrix E with (x - c)^T E (x - c) = 1.
struct Ellipse2 {
  bool ok = false;
  Eigen::Vector2d center = Eigen::Vector2d::Zero();
  Eigen::Matrix2d E = Eigen::Matrix2d::Zero();
  double condition_number = 0.0;
};

// The 2-D points (v_i(e0), v_i(e1)) of 3-vectors v_i.
struct PlaneView {
  const detail::Vec3View& v;
  std::array<int, 2> e;
  std::size_t size() const { return v.size(); }
  Eigen::Vector2d operator[](std::size_t i) const { return {v[i](e[0]), v[i](e[1])}; }
};

Ellipse2 fit_ellipse_2d(const PlaneView& points) {
  Ellipse2 out;
  if (points.size() < 6) return out;
  Eigen::Vector2d mean = Eigen::Vector2d::Zero();
  for (std::size_t i = 0; i < points.size(); ++i) mean += points[i];
  mean /= static_cast<double>(points.size());
  // Scatter of the centred points and their spread in one pass; then scaled to unit RMS
  // distance (the design's columns scale by s^-2 / s^-1 / 1).
  using Vector6d = Eigen::Matrix<double, 6, 1>;
  // The design rows [x^2 y^2 2xy 2x 2y 1] are c q, 2 y and 1 with q = (x^2, y^2, xy), c = weight = (1, 1, 2):
  // the scatter's entries are multiples of the sums of q q^T, q y^T, q and y (monomials of
  // degree <= 4), a fraction of the arithmetic of the 6x6 rank-1 update.
  Eigen::Matrix3d qq = Eigen::Matrix3d::Zero();
  Eigen::Matrix<double, 3, 2> qy = Eigen::Matrix<double, 3, 2>::Zero();
  Eigen::Vector3d q1 = Eigen::Vector3d::Zero();
  Eigen::Vector2d y1 = Eigen::Vector2d::Zero();
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Eigen::Vector2d y = points[i] - mean;
    const Eigen::Vector3d q(y.x() * y.x(), y.y() * y.y(), y.x() * y.y());
    qq.noalias() += q * q.transpose();
    qy.noalias() += q * y.transpose();
    q1 += q;
    y1 += y;
  }
  const double spread = q1(0) + q1(1);
  const Eigen::Vector3d weight(1.0, 1.0, 2.0);
  Eigen::Matrix<double, 6, 6> scatter;
  scatter.topLeftCorner<3, 3>() = weight.asDiagonal() * qq * weight.asDiagonal();
  scatter.block<3, 2>(0, 3) = 2.0 * (weight.asDiagonal() * qy);
  scatter.block<3, 1>(0, 5) = weight.asDiagonal() * q1;
  scatter.block<2, 2>(3, 3) << 4.0 * q1(0), 4.0 * q1(2), 4.0 * q1(2), 4.0 * q1(1);
  scatter.block<2, 1>(3, 5) = 2.0 * y1;
  scatter(5, 5) = static_cast<double>(points.size());
  scatter.bottomLeftCorner<3, 3>() = scatter.topRightCorner<3, 3>().transpose();
  scatter.block<1, 2>(5, 3) = scatter.block<2, 1>(3, 5).transpose();
  const double s = std::sqrt(spread / static_cast<double>(points.size()));
  if (!(s > 0.0)) return out;
  Vector6d scaling;
  scaling << 1.0 / (s * s), 1.0 / (s * s), 1.0 / (s * s), 1.0 / s, 1.0 / s, 1.0;
  scatter = scaling.asDiagonal() * scatter * scaling.asDiagonal();
  const Eigen::Matrix3d s11 = scatter.topLeftCorner<3, 3>();
  const Eigen::Matrix3d s12 = scatter.topRightCorner<3, 3>();
  const Eigen::Matrix3d s22 = scatter.bottomRightCorner<3, 3>();
  const Eigen::FullPivLU<Eigen::Matrix3d> s22_lu(s22);
  if (!s22_lu.isInvertible() || s22_lu.rcond() < 1e-14) return out;
  const Eigen::Matrix3d t = s22_lu.solve(s12.transpose());
  Eigen::Matrix3d c_inv;
  c_inv << 0.0, 2.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, -1.0;
  Eigen::Matrix3d c;
  c << 0.0, 0.5, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, -1.0;
  const Eigen::EigenSolver<Eigen::Matrix3d> eig(c_inv * (s11 - s12 * t));
  if (eig.info() != Eigen::Success) return out;
  int best = -1;
  double best_value = 0.0;
  for (int i = 0; i < 3; ++i) {
    if (std::abs(eig.eigenvalues()(i).imag()) > 1e-9 * (1.0 + std::abs(eig.eigenvalues()(i).real()))) continue;
    Eigen::Vector3d v = eig.eigenvectors().col(i).real();
    if (!(v.norm() > 0.0)) continue;
    v.normalize();
    const double value = v.dot(c * v);
    if (value > best_value) {
      best_value = value;
      best = i;
    }
  }
  if (best < 0) return out;
  const Eigen::Vector3d v1 = eig.eigenvectors().col(best).real();
  const Eigen::Vector3d v2 = -t * v1;
  Eigen::Matrix2d a2;
  a2 << v1(0), v1(2), v1(2), v1(1);
  const Eigen::Vector2d u(v2(0), v2(1));
  if (std::abs(a2.determinant()) < 1e-300) return out;
  const Eigen::Vector2d center_y = -a2.inverse() * u;
  const double k0 = center_y.dot(a2 * center_y) - v2(2);
  if (!std::isfinite(k0) || k0 == 0.0) return out;
  Eigen::Matrix2d e = a2 / (k0 * s * s);
  e = 0.5 * (e + e.transpose());
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> e_eig(e);
  if (!(e_eig.eigenvalues()(0) > 0.0) || !e.allFinite()) return out;
  out.ok = true;
  out.center = mean + s * center_y;
  out.E = e;
  out.condition_number = e_eig.eigenvalues()(1) / e_eig.eigenvalues()(0);
  return out;
}

// Index of the bin nearest in angle to unit u among the 26 directions (i, j, k) / |.|,
// i, j, k in {-1, 0, 1} not all 0, numbered with x outermost and z innermost. The dot product
// with a bin of n nonzero components is (sum of |u| over them) / sqrt(n), largest when those are
// the n largest |u_j| with their signs: the best of three candidates, no search over 26.
std::size_t nearest_bin(const Eigen::Vector3d& u) {
  const Eigen::Vector3d a = u.cwiseAbs();
  std::array<int, 3> order{0, 1, 2};
  if (a(order[0]) < a(order[1])) std::swap(order[0], order[1]);
  if (a(order[1]) < a(order[2])) std::swap(order[1], order[2]);
  if (a(order[0]) < a(order[1])) std::swap(order[0], order[1]);
  const double d1 = a(order[0]);
  const double d2 = (a(order[0]) + a(order[1])) / std::sqrt(2.0);
  const double d3 = (a(0) + a(1) + a(2)) / std::sqrt(3.0);
  const int used = d3 > d2 && d3 > d1 ? 3 : (d2 > d1 ? 2 : 1);
  std::array<int, 3> c{0, 0, 0};
  for (int k = 0; k < used; ++k) c[static_cast<std::size_t>(order[static_cast<std::size_t>(k)])] = u(order[static_cast<std::size_t>(k)]) < 0.0 ? -1 : 1;
  const int index = (c[0] + 1) * 9 + (c[1] + 1) * 3 + (c[2] + 1);
  return static_cast<std::size_t>(index > 13 ? index - 1 : index);
}

}  // namespace

namespace detail {

void CoverageAccumulator::add(const Eigen::Vector3d& v) {
  const double norm = v.norm();
  if (!(norm > 0.0) || !std::isfinite(norm)) return;
  const Eigen::Vector3d u = v / norm;
  t_.noalias() += u * u.transpose();
  ++count_;
  hit_[nearest_bin(u)] = true;
}

DirectionCoverage CoverageAccumulator::result() const {
  DirectionCoverage coverage;
  if (count_ == 0) return coverage;
  const Eigen::Matrix3d t = t_ / static_cast<double>(count_);
  // Closed form (a trace-normalised 3x3 with eigenvalues in [0, 1]: absolute accuracy ~1e-15).
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig;
  eig.computeDirect(t);
  coverage.isotropy = std::clamp(3.0 * eig.eigenvalues()(0), 0.0, 1.0);
  coverage.weakest_direction = eig.eigenvectors().col(0);
  coverage.axis_excitation = 3.0 * t.diagonal();
  coverage.bin_fraction = static_cast<double>(std::count(hit_.begin(), hit_.end(), true)) / 26.0;
  return coverage;
}

}  // namespace detail

DirectionCoverage direction_coverage(std::span<const Eigen::Vector3d> vectors) {
  detail::CoverageAccumulator coverage;
  for (const auto& v : vectors) coverage.add(v);
  return coverage.result();
}

namespace detail {

AccelFit fit_accel_ellipsoid(const Vec3View& accel_raw_mps2, double gravity_mps2) {
  AccelFit out;
  if (!(gravity_mps2 > 0.0) || !std::isfinite(gravity_mps2)) return out;
  const EllipsoidFit fit = fit_ellipsoid(accel_raw_mps2);
  out.status = fit.status;
  if (fit.status != FitStatus::ok) return out;
  out.matrix = gravity_mps2 * calibration_matrix_cholesky(fit.A);
  out.offset_mps2 = fit.center;
  out.columns_observed = {true, true, true};
  out.residual_rms = fit.residual_rms;
  out.condition_number = fit.condition_number;
  return out;
}

AccelFit fit_accel_against_truth(const SampleSet& samples, double gravity_mps2, SampleRotations rotations) {
  AccelFit out;
  if (!(gravity_mps2 > 0.0) || !std::isfinite(gravity_mps2)) return out;
  if (samples.size() < kMinAccelSamples) {
    out.status = FitStatus::too_few_samples;
    return out;
  }
  const std::size_t n = samples.size();
  const Eigen::Vector3d force_ned(0.0, 0.0, -gravity_mps2);
  const auto true_force = [&](std::size_t i) -> Eigen::Vector3d {
    if (!rotations.empty()) return rotations[samples.source(i)] * force_ned;
    return body_R_ned(*samples[i].truth) * force_ned;
  };
  // One pass: coverage of the true specific force t and the sums every row's normal equations
  // are made of (each row's design [t(cols) 1] is a sub-block of [t 1]).
  CoverageAccumulator coverage_sum;
  Eigen::Matrix4d moments = Eigen::Matrix4d::Zero();          // sum [t 1] [t 1]^T (lower)
  Eigen::Matrix<double, 4, 3> cross = Eigen::Matrix<double, 4, 3>::Zero();  // sum [t 1] a_raw^T
  for (std::size_t i = 0; i < n; ++i) {
    const Sample& s = samples[i];
    if (!s.truth || !s.accel_raw_mps2.allFinite() || !std::isfinite(s.truth->heading_deg) ||
        !std::isfinite(s.truth->pitch_deg) || !std::isfinite(s.truth->roll_deg)) {
      return out;  // invalid_input
    }
    const Eigen::Vector3d t = true_force(i);
    coverage_sum.add(t);
    const Eigen::Vector4d row(t.x(), t.y(), t.z(), 1.0);
    for (int c = 0; c < 4; ++c) {
      for (int r = c; r < 4; ++r) moments(r, c) += row(c) * row(r);
    }
    for (int k = 0; k < 3; ++k) cross.col(k) += s.accel_raw_mps2(k) * row;
  }
  const DirectionCoverage coverage = coverage_sum.result();
  for (int j = 0; j < 3; ++j) out.columns_observed[j] = coverage.axis_excitation(j) >= kMinAxisExcitation;
  if (std::count(out.columns_observed.begin(), out.columns_observed.end(), true) < 2) {
    out.status = FitStatus::degenerate_coverage;
    return out;
  }
  // Row k: a_raw_k = sum_{j >= k, j observed} C_kj a_true_j + b_k.
  using Matrix4Max = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 4, 4>;
  using Vector4Max = Eigen::Matrix<double, Eigen::Dynamic, 1, 0, 4, 1>;
  Eigen::Matrix3d c = Eigen::Matrix3d::Zero();
  double worst_condition = 0.0;
  for (int k = 0; k < 3; ++k) {
    std::array<int, 4> cols{};
    int p = 0;
    for (int j = k; j < 3; ++j) {
      if (out.columns_observed[static_cast<std::size_t>(j)]) cols[static_cast<std::size_t>(p++)] = j;
    }
    cols[static_cast<std::size_t>(p++)] = 3;  // the bias
    Matrix4Max nm(p, p);
    Vector4Max rhs(p);
    for (int a = 0; a < p; ++a) {
      const int ca = cols[static_cast<std::size_t>(a)];
      rhs(a) = cross(ca, k);
      for (int b = 0; b < p; ++b) {
        const int cb = cols[static_cast<std::size_t>(b)];
        nm(a, b) = ca >= cb ? moments(ca, cb) : moments(cb, ca);
      }
    }
    const Eigen::SelfAdjointEigenSolver<Matrix4Max> eig(nm);
    const Vector4Max ev = eig.eigenvalues();
    // Singular values of the design are the square roots of these.
    if (!(ev(0) > 1e-14 * ev(p - 1))) {
      out.status = FitStatus::degenerate_coverage;
      return out;
    }
    worst_condition = std::max(worst_condition, std::sqrt(ev(p - 1) / ev(0)));
    const Vector4Max x = eig.eigenvectors() * (ev.cwiseInverse().asDiagonal() * (eig.eigenvectors().transpose() * rhs));
    for (int c_i = 0; c_i < p - 1; ++c_i) c(k, cols[static_cast<std::size_t>(c_i)]) = x(c_i);
    out.offset_mps2(k) = x(p - 1);
  }
  fill_unobserved(c, out.columns_observed);
  if (!(c.diagonal().minCoeff() > 0.0)) {
    out.status = FitStatus::not_positive_definite;
    return out;
  }
  out.matrix = upper_inverse(c);
  double sum_sq = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    const Sample& s = samples[i];
    sum_sq += (out.matrix * (s.accel_raw_mps2 - out.offset_mps2) - true_force(i)).squaredNorm();
  }
  out.residual_rms = std::sqrt(sum_sq / static_cast<double>(n)) / gravity_mps2;
  out.condition_number = worst_condition;
  out.status = FitStatus::ok;
  return out;
}

AccelFit fit_accel_planar(const Vec3View& accel_raw_mps2, double gravity_mps2, const DirectionCoverage& coverage,
                          bool check_finite) {
  AccelFit out;
  if (!(gravity_mps2 > 0.0) || !std::isfinite(gravity_mps2)) return out;
  if (accel_raw_mps2.size() < kMinAccelSamples) {
    out.status = FitStatus::too_few_samples;
    return out;
  }
  if (check_finite && !all_finite(accel_raw_mps2)) return out;
  int unexcited = 0;
  coverage.axis_excitation.minCoeff(&unexcited);
  std::array<int, 2> e{};
  int m = 0;
  for (int j = 0; j < 3; ++j) {
    if (j != unexcited) e[static_cast<std::size_t>(m++)] = j;
  }
  // The two excited axes must both be swept and the third nearly silent.
  if (coverage.axis_excitation(unexcited) > 0.1 || coverage.axis_excitation(e[0]) < 0.2 ||
      coverage.axis_excitation(e[1]) < 0.2 || coverage.bin_fraction < 3.0 / 26.0) {
    out.status = FitStatus::degenerate_coverage;
    return out;
  }
  const PlaneView plane{accel_raw_mps2, e};
  const Ellipse2 ellipse = fit_ellipse_2d(plane);
  if (!ellipse.ok) {
    out.status = FitStatus::not_positive_definite;
    return out;
  }
  const Eigen::LLT<Eigen::Matrix2d> llt(ellipse.E);
  if (llt.info() != Eigen::Success) {
    out.status = FitStatus::not_positive_definite;
    return out;
  }
  const Eigen::Matrix2d u2 = gravity_mps2 * Eigen::Matrix2d(llt.matrixU());
  const Eigen::Matrix2d c2 = u2.inverse();
  Eigen::Matrix3d c = Eigen::Matrix3d::Zero();
  for (int r = 0; r < 2; ++r) {
    for (int q = 0; q < 2; ++q) c(e[static_cast<std::size_t>(r)], e[static_cast<std::size_t>(q)]) = c2(r, q);
    out.offset_mps2(e[static_cast<std::size_t>(r)]) = ellipse.center(r);
  }
  // Third raw axis: a_raw_u = sum_{j in E, j > u} C_uj a_j + b_u, a_E from the ellipse.
  std::vector<int> cols;
  for (int r = 0; r < 2; ++r) {
    if (e[static_cast<std::size_t>(r)] > unexcited) cols.push_back(r);
  }
  const std::size_t n = accel_raw_mps2.size();
  const int p = static_cast<int>(cols.size()) + 1;
  // Normal equations of the design [a_E(cols) 1] (at most 3 columns), accumulated in one pass.
  Eigen::Matrix3d normal = Eigen::Matrix3d::Zero();
  Eigen::Vector3d rhs = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < n; ++i) {
    const Eigen::Vector2d a_e = u2 * (plane[i] - ellipse.center);
    Eigen::Vector3d row = Eigen::Vector3d::Zero();
    for (int c_i = 0; c_i < p - 1; ++c_i) row(c_i) = a_e(cols[static_cast<std::size_t>(c_i)]);
    row(p - 1) = 1.0;
    normal.selfadjointView<Eigen::Lower>().rankUpdate(row);
    rhs += accel_raw_mps2[i](unexcited) * row;
  }
  normal = Eigen::Matrix3d(normal.selfadjointView<Eigen::Lower>());
  const Eigen::VectorXd x = normal.topLeftCorner(p, p).ldlt().solve(rhs.head(p));
  for (int c_i = 0; c_i < p - 1; ++c_i) {
    c(unexcited, e[static_cast<std::size_t>(cols[static_cast<std::size_t>(c_i)])]) = x(c_i);
  }
  out.offset_mps2(unexcited) = x(p - 1);
  out.columns_observed = {true, true, true};
  out.columns_observed[static_cast<std::size_t>(unexcited)] = false;
  fill_unobserved(c, out.columns_observed);
  if (!c.allFinite() || !(c.diagonal().minCoeff() > 0.0)) {
    out.status = FitStatus::not_positive_definite;
    return out;
  }
  out.matrix = upper_inverse(c);
  double sum_sq = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    const double r = (out.matrix * (accel_raw_mps2[i] - out.offset_mps2)).norm() / gravity_mps2 - 1.0;
    sum_sq += r * r;
  }
  out.residual_rms = std::sqrt(sum_sq / static_cast<double>(n));
  out.condition_number = ellipse.condition_number;
  out.status = FitStatus::ok;
  return out;
}

}  // namespace detail

AccelFit fit_accel_ellipsoid(std::span<const Eigen::Vector3d> accel_raw_mps2, double gravity_mps2) {
  return detail::fit_accel_ellipsoid(detail::Vec3View(accel_raw_mps2), gravity_mps2);
}

AccelFit fit_accel_planar(std::span<const Eigen::Vector3d> accel_raw_mps2, double gravity_mps2) {
  return detail::fit_accel_planar(detail::Vec3View(accel_raw_mps2), gravity_mps2, direction_coverage(accel_raw_mps2));
}

AccelFit fit_accel_against_truth(std::span<const Sample> samples, double gravity_mps2) {
  return detail::fit_accel_against_truth(detail::SampleSet(samples), gravity_mps2);
}

}  // namespace compass::calib
