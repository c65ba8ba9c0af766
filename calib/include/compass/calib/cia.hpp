// Constant intersection angle (CIA): the rotation R that completes an ellipsoid calibration.
//
// In: h_sphere_i = G (m_i - b), the magnetometer samples mapped onto the unit sphere by the
// ellipsoid fit (any G with G^T G = A), and g_body_i = -a_cal_i / |a_cal_i|, the calibrated
// gravity direction in the body frame (FRD), sample by sample. At one site the angle between
// the earth field and gravity is fixed, so g_i^T R h_i = c for every sample (Sensors 2014, 14,
// 8485, section 4). Out: the rotation R (body <- sphere frame) and c (= sin(dip) for unit h);
// the full magnetometer calibration is then Q = R * G.
//
// Two solvers:
//  - solve_cia_linear: the paper. Rows kron(g_i, h_i) (so x = R in row-major order,
//    x[3j + k] = R(j, k)), right-hand side c = 1, Tikhonov least squares
//    x = argmin |Phi x - 1|^2 + lambda^2 |x|^2 solved through the SVD of Phi, lambda chosen
//    from the data (generalised cross-validation by default), x reshaped and projected to the
//    nearest rotation (SVD with determinant fix). On a two-axis rig (roll 0) g_y = 0, Phi has
//    rank 6 and the middle row of R is unobserved: regularisation damps it, and what is left
//    of it (fitted noise: with accelerometer noise g_y is small but not zero, and GCV leaves a
//    few percent of it) is discarded, so that the projection rebuilds it exactly as the cross
//    product of the two observed rows. Without that step, the residue of the unobserved row
//    tilts the projected rotation by tenths of a degree to degrees.
//  - solve_cia_so3: Levenberg-Marquardt on SO(3) with left perturbation R = Exp(delta) * R_k
//    (delta a rotation vector in the body frame, rad) and c as a free parameter, started from
//    identity. It needs no lambda and uses the rank deficiency of a two-axis rig naturally:
//    two observed rows of an orthonormal matrix determine the third.
//
// Both use the unit vectors h_i / |h_i| by default: the constraint is on the angle between
// field and gravity, and the radial part of h (magnitude noise, residual ellipsoid error)
// carries no information about it but adds to g^T R h. With isotropic noise sigma on h the
// residual variance drops from sigma^2 to sigma^2 (1 - c^2) (a quarter at dip 60 deg); measured
// through the whole pipeline it lowers the median peak heading error by 10-15 %
// (docs/benchmarks.md).
//
// Both are pure functions (thread-safe), never throw on bad data and never return NaN: a fit
// that cannot succeed says why in `status` and leaves R = identity.
#pragma once

#include <span>

#include <Eigen/Core>

#include "compass/calib/fit_status.hpp"

namespace compass::calib {

/// Result of either CIA solver.
struct CiaResult {
  FitStatus status = FitStatus::invalid_input;
  /// Rotation body <- sphere frame (orthonormal, det +1). Identity unless status == ok.
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  /// Mean of g_i^T R h_i over the samples: sin(dip) for unit-radius h (dimensionless).
  double dot_c = 0.0;
  /// Tikhonov parameter actually used (solve_cia_linear only; 0 for solve_cia_so3).
  double lambda = 0.0;
  /// Singular values, descending: of Phi (9) for the linear solver, of the Gauss-Newton
  /// Jacobian (4: rotation vector, c) at the solution for the SO(3) solver.
  Eigen::VectorXd singular_values;
  /// Largest / smallest singular value above (infinity-free: a zero singular value gives
  /// std::numeric_limits<double>::max()).
  double condition_number = 0.0;
  /// Iterations taken (SO(3) solver; 0 for the linear one).
  int iterations = 0;
  /// RMS of g_i^T R h_i - dot_c over the samples (dimensionless; ~ noise / field magnitude).
  double residual_rms = 0.0;

  // ---- extensions ----
  /// Numerical rank of Phi (linear solver; 6 on a two-axis rig, 9 with roll) or of the
  /// SO(3) Jacobian (4 when R and c are all observable).
  int rank = 0;
  /// Covariance of (delta_x, delta_y, delta_z [rad], c) from sigma^2 (J^T J)^-1, sigma^2 the
  /// residual variance with N - 4 degrees of freedom (SO(3) solver; zero for the linear one).
  Eigen::Matrix4d covariance = Eigen::Matrix4d::Zero();
  /// 1-sigma of the rotation about body x, y, z in degrees (sqrt of the covariance diagonal).
  Eigen::Vector3d rotation_sigma_deg = Eigen::Vector3d::Zero();
  /// Angle of R (degrees): the size of the correction applied on top of G.
  double rotation_angle_deg = 0.0;
  /// The linear solver's raw reshaped Tikhonov solution before projection (scaled by 1/c).
  Eigen::Matrix3d unprojected = Eigen::Matrix3d::Zero();
  /// Linear solver: the body direction gravity never excites (unit, largest component
  /// positive; +y on a two-axis rig), zero when gravity covers all three axes. Its row of
  /// `unprojected` was discarded and rebuilt by the projection.
  Eigen::Vector3d unobserved_direction = Eigen::Vector3d::Zero();
};

/// How solve_cia_linear chooses the Tikhonov parameter.
enum class LambdaRule {
  gcv,      ///< minimise generalised cross-validation |Phi x - y|^2 / (N - trace(A_lambda))^2
  l_curve,  ///< point of maximum curvature of (log |Phi x - y|, log |x|)
  fixed,    ///< use CiaLinearOptions::fixed_lambda
};

constexpr const char* to_string(LambdaRule rule) noexcept {
  switch (rule) {
    case LambdaRule::gcv: return "gcv";
    case LambdaRule::l_curve: return "l_curve";
    case LambdaRule::fixed: return "fixed";
  }
  return "unknown";
}

struct CiaLinearOptions {
  LambdaRule lambda_rule = LambdaRule::gcv;
  /// Used only with LambdaRule::fixed (same units as the singular values of Phi).
  double fixed_lambda = 0.0;
  /// Singular values below rank_tolerance * s_max count as zero when reporting `rank`.
  double rank_tolerance = 1e-6;
  /// Gravity counts as planar (two-axis rig) when the smallest eigenvalue of sum g g^T is
  /// below this fraction of the largest; its row of the solution is then rebuilt (see top).
  double planar_gravity_ratio = 0.01;
  /// Discard the unobserved row before the projection (default). false reproduces the paper
  /// literally (the row is left as Tikhonov returns it), for comparison.
  bool rebuild_unobserved_row = true;
  /// Use h_i / |h_i| (see top). false: h as given, as in the paper.
  bool normalize_h = true;
};

struct CiaSo3Options {
  int max_iterations = 50;
  /// Converged when the rotation step is below this (rad) and c moves less than it.
  double step_tolerance = 1e-12;
  /// Converged when the relative decrease of the cost is below this.
  double cost_tolerance = 1e-14;
  /// Starting rotation (body <- sphere). Identity by default: G from an ellipsoid fit is
  /// already within a few degrees of the truth.
  Eigen::Matrix3d initial_R = Eigen::Matrix3d::Identity();
  /// If the start does not converge, or converges to a worse cost, also try the projected
  /// rank-truncated linear solution (no lambda involved) and keep the better one.
  bool retry_from_linear = true;
  /// Smallest / largest singular value of the Jacobian below which the problem is reported as
  /// degenerate_coverage (e.g. all g parallel: rotation about g unobservable).
  double degeneracy_tolerance = 1e-7;
  /// Use h_i / |h_i| (see top). false: h as given.
  bool normalize_h = true;
};

/// The paper's method: Tikhonov-regularised linear least squares, projected to SO(3).
/// Needs >= 9 samples (too_few_samples), finite input of equal lengths (invalid_input), and
/// gravity directions that are not all parallel (degenerate_coverage).
CiaResult solve_cia_linear(std::span<const Eigen::Vector3d> h_sphere, std::span<const Eigen::Vector3d> g_body,
                           const CiaLinearOptions& options = {});

/// CIA solved on SO(3) (Levenberg-Marquardt, left perturbation), unknowns R and c.
/// Needs >= 6 samples; status did_not_converge if max_iterations is reached.
CiaResult solve_cia_so3(std::span<const Eigen::Vector3d> h_sphere, std::span<const Eigen::Vector3d> g_body,
                        const CiaSo3Options& options = {});

/// Nearest rotation (Frobenius) to a 3x3 matrix: U diag(1, 1, det(U V^T)) V^T.
Eigen::Matrix3d nearest_rotation(const Eigen::Matrix3d& m);

}  // namespace compass::calib
