// Joint maximum-likelihood fit of magnetometer and accelerometer under both constraints
// (cia_joint.hpp).
#include "compass/calib/cia_joint.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <numbers>
#include <utility>
#include <vector>

#include <Eigen/Cholesky>

namespace compass::calib {

namespace {

constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr std::size_t kMinSamples = 12;
// Parameter layout: Q row-major (0..8), b (9..11), U upper triangle (12..17, in kUpper order),
// b_a (18..20), c = sin(dip) (21).
constexpr int kP = 22;
constexpr int kU = 12;
constexpr int kBa = 18;
constexpr int kC = 21;
constexpr std::array<std::pair<int, int>, 6> kUpper{{{0, 0}, {0, 1}, {0, 2}, {1, 1}, {1, 2}, {2, 2}}};

using VecP = Eigen::Matrix<double, kP, 1>;
using MatP = Eigen::Matrix<double, kP, kP>;

struct State {
  Eigen::Matrix3d Q;
  Eigen::Vector3d b;
  Eigen::Matrix3d U;
  Eigen::Vector3d ba;
  double c = 0.0;
};

struct Weights {
  double mag = 1.0;
  double accel = 1.0;
  double dot = 1.0;
};

struct Problem {
  std::span<const Eigen::Vector3d> m;
  std::span<const Eigen::Vector3d> a;
  double field = 1.0;
  double gravity = 1.0;
};

State stepped(const State& s, const VecP& step) {
  State t = s;
  for (int k = 0; k < 3; ++k) {
    for (int l = 0; l < 3; ++l) t.Q(k, l) += step(3 * k + l);
  }
  t.b += step.segment<3>(9);
  for (std::size_t j = 0; j < kUpper.size(); ++j) t.U(kUpper[j].first, kUpper[j].second) += step(kU + static_cast<int>(j));
  t.ba += step.segment<3>(kBa);
  t.c += step(kC);
  return t;
}

// Sums of squared residuals (unweighted, per kind) at a state; false if a vector vanished.
struct Sums {
  double mag = 0.0;
  double accel = 0.0;
  double dot = 0.0;
  double dot_sum = 0.0;
  double weighted(const Weights& w) const { return w.mag * mag + w.accel * accel + w.dot * dot; }
};

bool residual_sums(const Problem& p, const State& s, Sums& out) {
  out = Sums{};
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    const Eigen::Vector3d h = s.Q * (p.m[i] - s.b);
    const Eigen::Vector3d av = s.U * (p.a[i] - s.ba);
    const double nh = h.norm();
    const double na = av.norm();
    if (!(nh > 0.0) || !(na > 0.0)) return false;
    const double r1 = nh / p.field - 1.0;
    const double r2 = na / p.gravity - 1.0;
    const double dot = -h.dot(av) / (nh * na);
    const double r3 = dot - s.c;
    out.mag += r1 * r1;
    out.accel += r2 * r2;
    out.dot += r3 * r3;
    out.dot_sum += dot;
  }
  return std::isfinite(out.mag + out.accel + out.dot);
}

// Gauss-Newton normal equations (lower triangle of H filled) and gradient J^T W r.
void normal_equations(const Problem& p, const State& s, const Weights& w, MatP& H, VecP& grad) {
  H.setZero();
  grad.setZero();
  Eigen::Matrix<double, 12, 12> h_mag = Eigen::Matrix<double, 12, 12>::Zero();
  Eigen::Matrix<double, 9, 9> h_acc = Eigen::Matrix<double, 9, 9>::Zero();
  Eigen::Matrix<double, 12, 1> j1;
  Eigen::Matrix<double, 9, 1> j2;
  VecP j3;
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    const Eigen::Vector3d dm = p.m[i] - s.b;
    const Eigen::Vector3d da = p.a[i] - s.ba;
    const Eigen::Vector3d h = s.Q * dm;
    const Eigen::Vector3d av = s.U * da;
    const double nh = h.norm();
    const double na = av.norm();
    const Eigen::Vector3d hu = h / nh;
    const Eigen::Vector3d au = av / na;
    const double r1 = nh / p.field - 1.0;
    const double r2 = na / p.gravity - 1.0;
    const double hd = hu.dot(au);
    const double r3 = -hd - s.c;
    // d|h| = hu . dh, dh = dQ dm - Q db.
    for (int k = 0; k < 3; ++k) j1.segment<3>(3 * k) = (hu(k) / p.field) * dm;
    j1.segment<3>(9) = -(s.Q.transpose() * hu) / p.field;
    for (std::size_t j = 0; j < kUpper.size(); ++j) {
      j2(static_cast<int>(j)) = au(kUpper[j].first) * da(kUpper[j].second) / p.gravity;
    }
    j2.segment<3>(6) = -(s.U.transpose() * au) / p.gravity;
    // d(hu . au) = ph . dh + pa . da_cal.
    const Eigen::Vector3d ph = (au - hd * hu) / nh;
    const Eigen::Vector3d pa = (hu - hd * au) / na;
    for (int k = 0; k < 3; ++k) j3.segment<3>(3 * k) = -ph(k) * dm;
    j3.segment<3>(9) = s.Q.transpose() * ph;
    for (std::size_t j = 0; j < kUpper.size(); ++j) {
      j3(kU + static_cast<int>(j)) = -pa(kUpper[j].first) * da(kUpper[j].second);
    }
    j3.segment<3>(kBa) = s.U.transpose() * pa;
    j3(kC) = -1.0;
    h_mag.selfadjointView<Eigen::Lower>().rankUpdate(j1, w.mag);
    h_acc.selfadjointView<Eigen::Lower>().rankUpdate(j2, w.accel);
    H.selfadjointView<Eigen::Lower>().rankUpdate(j3, w.dot);
    grad.head<12>() += (w.mag * r1) * j1;
    grad.segment<9>(kU) += (w.accel * r2) * j2;
    grad += (w.dot * r3) * j3;
  }
  H.topLeftCorner<12, 12>() += Eigen::Matrix<double, 12, 12>(h_mag.selfadjointView<Eigen::Lower>());
  H.block<9, 9>(kU, kU) += Eigen::Matrix<double, 9, 9>(h_acc.selfadjointView<Eigen::Lower>());
  H = MatP(H.selfadjointView<Eigen::Lower>());
}

Weights weights_for(const Problem& p, const Sums& sums, double c, double floor_rel) {
  const auto n = static_cast<double>(p.m.size());
  const double sm = std::max(std::sqrt(sums.mag / n), floor_rel);
  const double sa = std::max(std::sqrt(sums.accel / n), floor_rel);
  const double cos2 = std::max(1.0 - c * c, 1e-6);
  Weights w;
  w.mag = 1.0 / (sm * sm);
  w.accel = 1.0 / (sa * sa);
  w.dot = 1.0 / (cos2 * (sm * sm + sa * sa));
  return w;
}

}  // namespace

CiaJointResult fit_cia_joint(std::span<const Eigen::Vector3d> mag_raw_uT, std::span<const Eigen::Vector3d> accel_raw_mps2,
                             const CiaJointStart& start, double field_uT, double gravity_mps2,
                             const CiaJointOptions& options) {
  CiaJointResult result;
  result.mag_matrix = start.mag_matrix;
  result.mag_offset_uT = start.mag_offset_uT;
  result.accel_matrix = start.accel_matrix;
  result.accel_offset_mps2 = start.accel_offset_mps2;
  if (mag_raw_uT.size() != accel_raw_mps2.size() || !(field_uT > 0.0) || !(gravity_mps2 > 0.0) ||
      !std::isfinite(field_uT) || !std::isfinite(gravity_mps2) || options.max_iterations < 1 ||
      !start.mag_matrix.allFinite() || !start.mag_offset_uT.allFinite() || !start.accel_matrix.allFinite() ||
      !start.accel_offset_mps2.allFinite()) {
    return result;
  }
  for (std::size_t i = 0; i < mag_raw_uT.size(); ++i) {
    if (!mag_raw_uT[i].allFinite() || !accel_raw_mps2[i].allFinite()) return result;
  }
  if (mag_raw_uT.size() < kMinSamples) {
    result.status = FitStatus::too_few_samples;
    return result;
  }
  const Problem p{mag_raw_uT, accel_raw_mps2, field_uT, gravity_mps2};
  const auto n = static_cast<double>(mag_raw_uT.size());

  // Free parameters: all of the magnetometer and c; of the accelerometer only what the data
  // excite (an unexcited column of C leaves the matching entries of U and b_a undetermined).
  std::vector<int> free;
  for (int k = 0; k < 12; ++k) free.push_back(k);
  const auto& obs = start.accel_columns_observed;
  for (std::size_t j = 0; j < kUpper.size(); ++j) {
    if (obs[static_cast<std::size_t>(kUpper[j].first)] && obs[static_cast<std::size_t>(kUpper[j].second)]) {
      free.push_back(kU + static_cast<int>(j));
    }
  }
  for (int k = 0; k < 3; ++k) {
    if (obs[static_cast<std::size_t>(k)]) free.push_back(kBa + k);
  }
  free.push_back(kC);
  const auto nf = static_cast<Eigen::Index>(free.size());
  result.parameters = static_cast<int>(nf);

  State s{start.mag_matrix, start.mag_offset_uT, Eigen::Matrix3d(start.accel_matrix.triangularView<Eigen::Upper>()),
          start.accel_offset_mps2, 0.0};
  Sums sums;
  if (!residual_sums(p, s, sums)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  s.c = sums.dot_sum / n;
  residual_sums(p, s, sums);
  Weights w = weights_for(p, sums, s.c, options.min_sigma_rel);
  result.start_cost = sums.weighted(w) / (3.0 * n);

  MatP H;
  VecP grad;
  Eigen::MatrixXd hf(nf, nf);
  Eigen::VectorXd gf(nf);
  double cost = sums.weighted(w);
  double mu = 1e-4;
  bool converged = false;
  int it = 0;
  // Two passes: the noise estimates behind the weights are refreshed once from the fitted
  // residuals (the start's residuals carry the start's errors).
  for (int pass = 0; pass < 2; ++pass) {
    converged = false;
    for (; it < options.max_iterations * (pass + 1); ++it) {
      normal_equations(p, s, w, H, grad);
      for (Eigen::Index r = 0; r < nf; ++r) {
        gf(r) = grad(free[static_cast<std::size_t>(r)]);
        for (Eigen::Index c = 0; c < nf; ++c) hf(r, c) = H(free[static_cast<std::size_t>(r)], free[static_cast<std::size_t>(c)]);
      }
      bool accepted = false;
      while (!accepted && mu < 1e12) {
        Eigen::MatrixXd damped = hf;
        damped.diagonal() += mu * hf.diagonal().cwiseMax(1e-300);
        const Eigen::VectorXd z = damped.ldlt().solve(-gf);
        if (!z.allFinite()) {
          mu *= 10.0;
          continue;
        }
        VecP step = VecP::Zero();
        for (Eigen::Index r = 0; r < nf; ++r) step(free[static_cast<std::size_t>(r)]) = z(r);
        const State trial = stepped(s, step);
        Sums trial_sums;
        const bool ok = residual_sums(p, trial, trial_sums);
        const double trial_cost = ok ? trial_sums.weighted(w) : std::numeric_limits<double>::max();
        if (trial_cost <= cost) {
          const double decrease = cost - trial_cost;
          s = trial;
          sums = trial_sums;
          cost = trial_cost;
          mu = std::max(mu / 10.0, 1e-12);
          accepted = true;
          if (decrease <= options.cost_tolerance * std::max(cost, 1e-300)) converged = true;
        } else {
          mu *= 10.0;
        }
      }
      if (!accepted) converged = true;  // no descent left: at the minimum to rounding
      if (converged) break;
    }
    if (pass == 0) {
      const Weights refreshed = weights_for(p, sums, s.c, options.min_sigma_rel);
      const double change = std::abs(std::log(refreshed.mag / w.mag)) + std::abs(std::log(refreshed.accel / w.accel));
      w = refreshed;
      cost = sums.weighted(w);
      if (change < 0.02) break;
    }
  }
  result.iterations = it;
  if (!converged || !s.Q.allFinite() || !s.b.allFinite() || !s.U.allFinite() || !s.ba.allFinite() || !std::isfinite(s.c)) {
    result.status = FitStatus::did_not_converge;
    return result;
  }
  result.mag_matrix = s.Q;
  result.mag_offset_uT = s.b;
  result.accel_matrix = s.U;
  result.accel_offset_mps2 = s.ba;
  result.dip_deg = std::asin(std::clamp(s.c, -1.0, 1.0)) * kDegPerRad;
  result.mag_sigma_rel = std::sqrt(sums.mag / n);
  result.accel_sigma_rel = std::sqrt(sums.accel / n);
  result.dot_residual_rms = std::sqrt(sums.dot / n);
  result.cost = cost / (3.0 * n);
  result.status = FitStatus::ok;
  return result;
}

}  // namespace compass::calib
