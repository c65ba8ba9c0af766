// Cramer-Rao bound on the level heading error (heading_bound.hpp).
#include "compass/calib/heading_bound.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>

#include "compass/calib/heading.hpp"

namespace compass::calib {

namespace {

// One sensor's linear-Gaussian block: information J^T J / sigma^2 summed over the schedule.
Eigen::MatrixXd invert_information(const Eigen::MatrixXd& info, bool& ok) {
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(info);
  const Eigen::VectorXd ev = eig.eigenvalues();
  ok = eig.info() == Eigen::Success && ev.size() > 0 && ev(0) > 1e-12 * ev(ev.size() - 1);
  if (!ok) return Eigen::MatrixXd::Zero(info.rows(), info.cols());
  return eig.eigenvectors() * ev.cwiseInverse().asDiagonal() * eig.eigenvectors().transpose();
}

}  // namespace

HeadingBound level_heading_bound(const SensorErrorModel& model, const SiteField& site,
                                 std::span<const Attitude> schedule, const HeadingBoundOptions& options) {
  HeadingBound bound;
  if (schedule.empty() || options.samples_per_position < 1 || options.level_headings < 1 ||
      !(options.mag_noise_sigma_uT >= 0.0) || !(options.accel_noise_sigma_mps2 >= 0.0)) {
    return bound;
  }
  const double field = site.magnitude_uT;
  const double dip = site.dip_deg * std::numbers::pi / 180.0;
  const Eigen::Vector3d m_ned = site.ned_uT();
  const Eigen::Vector3d dm_ddip = field * Eigen::Vector3d(-std::sin(dip), 0.0, std::cos(dip));
  const Eigen::Vector3d f_ned = site.specific_force_ned_mps2();
  const Eigen::Matrix3d& M = model.mag_matrix;
  const Eigen::Matrix3d& C = model.accel_matrix;

  // Accelerometer columns the schedule excites (as fit_accel_against_truth decides).
  Eigen::Vector3d excitation = Eigen::Vector3d::Zero();
  for (const Attitude& a : schedule) {
    const Eigen::Vector3d t = (body_R_ned(a) * f_ned).normalized();
    excitation += t.cwiseAbs2();
  }
  excitation *= 3.0 / static_cast<double>(schedule.size());
  // Free entries (row, column) of C and free biases. With the attitudes unknown, their roll
  // too, and a column unexcited (two-axis rig), the silent axis's row is taken as known as
  // well: the unknown roll of each sample would otherwise absorb it. Taking parameters as known
  // can only lower the bound, so it stays a lower bound. With the roll known that row is
  // observed (the silent axis reads gravity's other components through it).
  std::vector<std::pair<int, int>> c_entries;
  std::vector<int> b_entries;
  int silent = -1;
  for (int j = 0; j < 3; ++j) {
    if (excitation(j) < 0.02) silent = j;
  }
  const bool roll_known = options.attitudes_unknown && options.roll_known;
  const bool drop_silent_row = options.attitudes_unknown && !roll_known && silent >= 0;
  for (int j = 0; j < 3; ++j) {
    if (j == silent) continue;
    for (int k = 0; k <= j; ++k) {
      if (!(drop_silent_row && k == silent)) c_entries.emplace_back(k, j);
    }
  }
  for (int k = 0; k < 3; ++k) {
    if (!(drop_silent_row && k == silent)) b_entries.push_back(k);
  }
  const int pm = 13;
  const int nb = static_cast<int>(b_entries.size());
  const int pa = static_cast<int>(c_entries.size()) + nb;
  bound.mag_parameters = pm;
  bound.accel_parameters = pa;

  const double spp = options.samples_per_position;
  const double wm = options.mag_noise_sigma_uT > 0.0 ? 1.0 / (options.mag_noise_sigma_uT * options.mag_noise_sigma_uT) : 0.0;
  const double wa =
      options.accel_noise_sigma_mps2 > 0.0 ? 1.0 / (options.accel_noise_sigma_mps2 * options.accel_noise_sigma_mps2) : 0.0;
  bound.covariance = Eigen::MatrixXd::Zero(pm + pa, pm + pa);
  if (options.attitudes_unknown) {
    // Joint information of (theta, phi_i), phi_i a small body-side rotation of attitude i:
    // u = Exp(phi) R m_ned, du/dphi = -[u]x (likewise for gravity). Schur complement over phi.
    // With the roll known phi spans only the heading and pitch axes: a heading change turns the
    // body about the image of NED down, R z, a pitch change about Rx(roll) y.
    if (!(wm > 0.0) || !(wa > 0.0)) return bound;  // both sensors must be noisy: invalid_input
    Eigen::MatrixXd info = Eigen::MatrixXd::Zero(pm + pa, pm + pa);
    for (const Attitude& a : schedule) {
      const Eigen::Matrix3d r = body_R_ned(a);
      const Eigen::Vector3d u = r * m_ned;
      const Eigen::Vector3d t = r * f_ned;
      Eigen::MatrixXd j_theta = Eigen::MatrixXd::Zero(6, pm + pa);
      for (int k = 0; k < 3; ++k) {
        j_theta.block<1, 3>(k, 3 * k) = u.transpose();
        j_theta(k, 9 + k) = 1.0;
      }
      j_theta.block<3, 1>(0, 12) = M * (r * dm_ddip);
      for (std::size_t e = 0; e < c_entries.size(); ++e) {
        j_theta(3 + c_entries[e].first, pm + static_cast<int>(e)) = t(c_entries[e].second);
      }
      for (int k = 0; k < nb; ++k) j_theta(3 + b_entries[static_cast<std::size_t>(k)], pm + pa - nb + k) = 1.0;
      Eigen::Matrix<double, 6, 3> j_rot;
      Eigen::Matrix3d ux;
      ux << 0.0, -u.z(), u.y(), u.z(), 0.0, -u.x(), -u.y(), u.x(), 0.0;
      Eigen::Matrix3d tx;
      tx << 0.0, -t.z(), t.y(), t.z(), 0.0, -t.x(), -t.y(), t.x(), 0.0;
      j_rot.topRows<3>() = -M * ux;
      j_rot.bottomRows<3>() = -C * tx;
      Eigen::MatrixXd j_phi = j_rot;
      if (roll_known) {
        Eigen::Matrix<double, 3, 2> axes;
        axes.col(0) = r * Eigen::Vector3d::UnitZ();
        axes.col(1) = body_R_ned(Attitude{0.0, 0.0, a.roll_deg}) * Eigen::Vector3d::UnitY();
        j_phi = j_rot * axes;
      }
      Eigen::Matrix<double, 6, 1> w;
      w << wm, wm, wm, wa, wa, wa;
      const Eigen::MatrixXd a_tt = j_theta.transpose() * w.asDiagonal() * j_theta;
      const Eigen::MatrixXd b_tp = j_theta.transpose() * w.asDiagonal() * j_phi;
      const Eigen::MatrixXd c_pp = j_phi.transpose() * w.asDiagonal() * j_phi;
      info += spp * (a_tt - b_tp * c_pp.ldlt().solve(b_tp.transpose()));
    }
    bool ok = true;
    bound.covariance = invert_information(0.5 * (info + info.transpose()), ok);
    if (!ok) {
      bound.status = FitStatus::degenerate_coverage;
      return bound;
    }
  } else {
    Eigen::MatrixXd info_m = Eigen::MatrixXd::Zero(pm, pm);
    Eigen::MatrixXd info_a = Eigen::MatrixXd::Zero(pa, pa);
    for (const Attitude& a : schedule) {
      const Eigen::Matrix3d r = body_R_ned(a);
      const Eigen::Vector3d u = r * m_ned;
      Eigen::Matrix<double, 3, Eigen::Dynamic> jm = Eigen::MatrixXd::Zero(3, pm);
      for (int k = 0; k < 3; ++k) {
        jm.block<1, 3>(k, 3 * k) = u.transpose();
        jm(k, 9 + k) = 1.0;
      }
      jm.col(12) = M * (r * dm_ddip);
      info_m.noalias() += jm.transpose() * jm;
      const Eigen::Vector3d t = r * f_ned;
      Eigen::Matrix<double, 3, Eigen::Dynamic> ja = Eigen::MatrixXd::Zero(3, pa);
      for (std::size_t e = 0; e < c_entries.size(); ++e) ja(c_entries[e].first, static_cast<int>(e)) = t(c_entries[e].second);
      for (int k = 0; k < nb; ++k) ja(b_entries[static_cast<std::size_t>(k)], pa - nb + k) = 1.0;
      info_a.noalias() += ja.transpose() * ja;
    }
    bool ok = true;
    if (wm > 0.0) {
      bound.covariance.topLeftCorner(pm, pm) = invert_information(info_m * (spp * wm), ok);
      if (!ok) {
        bound.status = FitStatus::degenerate_coverage;
        return bound;
      }
    }
    if (wa > 0.0) {
      bound.covariance.bottomRightCorner(pa, pa) = invert_information(info_a * (spp * wa), ok);
      if (!ok) {
        bound.status = FitStatus::degenerate_coverage;
        return bound;
      }
    }
  }

  // Heading of the calibration built from perturbed parameters, at the true noise-free readings.
  const int headings = options.level_headings;
  bound.heading_gradient = Eigen::MatrixXd::Zero(headings, pm + pa);
  bound.sigma_deg.assign(static_cast<std::size_t>(headings), 0.0);
  auto heading_with = [&](const Eigen::Vector3d& m_raw, const Eigen::Vector3d& a_raw, int param, double delta) {
    Eigen::Matrix3d m_hat = M;
    Eigen::Vector3d b_hat = model.mag_offset_uT;
    Eigen::Matrix3d c_hat = C;
    Eigen::Vector3d ba_hat = model.accel_bias_mps2;
    if (param < 9) {
      m_hat(param / 3, param % 3) += delta;
    } else if (param < 12) {
      b_hat(param - 9) += delta;
    } else if (param == 12) {
      // the calibration does not depend on the dip
    } else if (param < pm + pa - nb) {
      const auto& e = c_entries[static_cast<std::size_t>(param - pm)];
      c_hat(e.first, e.second) += delta;
    } else {
      ba_hat(b_entries[static_cast<std::size_t>(param - (pm + pa - nb))]) += delta;
    }
    return tilt_compensated_heading_deg(m_hat.inverse() * (m_raw - b_hat), c_hat.inverse() * (a_raw - ba_hat));
  };
  double sum_sq = 0.0;
  double sum_mag = 0.0;
  double sum_acc = 0.0;
  for (int k = 0; k < headings; ++k) {
    const Attitude level{360.0 * k / headings, 0.0, 0.0};
    const Eigen::Matrix3d r = body_R_ned(level);
    const Eigen::Vector3d m_raw = M * (r * m_ned) + model.mag_offset_uT;
    const Eigen::Vector3d a_raw = C * (r * f_ned) + model.accel_bias_mps2;
    for (int p = 0; p < pm + pa; ++p) {
      const double scale = (p >= 9 && p < 12) ? field : (p >= pm + pa - nb ? site.gravity_mps2 : 1.0);
      const double h = 1e-6 * scale;
      bound.heading_gradient(k, p) =
          wrap_deg_180(heading_with(m_raw, a_raw, p, h) - heading_with(m_raw, a_raw, p, -h)) / (2.0 * h);
    }
    const Eigen::RowVectorXd g = bound.heading_gradient.row(k);
    const double vm = g.head(pm) * bound.covariance.topLeftCorner(pm, pm) * g.head(pm).transpose();
    const double va = g.tail(pa) * bound.covariance.bottomRightCorner(pa, pa) * g.tail(pa).transpose();
    const double v = g * bound.covariance * g.transpose();
    bound.sigma_deg[static_cast<std::size_t>(k)] = std::sqrt(std::max(0.0, v));
    sum_sq += v;
    sum_mag += vm;
    sum_acc += va;
  }
  bound.rms_deg = std::sqrt(sum_sq / headings);
  bound.mag_rms_deg = std::sqrt(sum_mag / headings);
  bound.accel_rms_deg = std::sqrt(sum_acc / headings);
  bound.status = FitStatus::ok;
  return bound;
}

std::vector<double> peak_draws(const HeadingBound& bound, int draws, std::mt19937_64& rng) {
  std::vector<double> peaks;
  if (bound.status != FitStatus::ok || draws < 1) return peaks;
  // The symmetric square root of P (P may be singular: a noise-free sensor). Unlike V sqrt(L)
  // it does not depend on the choice of eigenvectors, which rounding turns freely when
  // eigenvalues are close: the same P gives the same draws.
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(bound.covariance);
  const Eigen::MatrixXd root = eig.eigenvectors() * eig.eigenvalues().cwiseMax(0.0).cwiseSqrt().asDiagonal() *
                               eig.eigenvectors().transpose();
  const Eigen::MatrixXd map = bound.heading_gradient * root;
  std::normal_distribution<double> normal(0.0, 1.0);
  Eigen::VectorXd z(map.cols());
  peaks.reserve(static_cast<std::size_t>(draws));
  for (int d = 0; d < draws; ++d) {
    for (Eigen::Index i = 0; i < z.size(); ++i) z(i) = normal(rng);
    peaks.push_back((map * z).cwiseAbs().maxCoeff());
  }
  return peaks;
}

}  // namespace compass::calib
