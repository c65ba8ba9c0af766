// Joint maximum-likelihood fit of magnetometer and accelerometer under both constraints
// (cia_joint.hpp).
#include "compass/calib/cia_joint.hpp"
#include "fit_internals.hpp"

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
// Floor of the accelerometer noise in the roll-known check (fraction of g): far below any real
// accelerometer's noise, above what a converged fit of noise-free data leaves.
constexpr double kSilentFloorRel = 1e-6;
// Parameters: Q row-major (0..8), b (9..11), then the free accelerometer parameters (entries of
// U's upper triangle in kUpper order, then biases, those the data excite), c = sin(dip) last.
constexpr int kMag = 12;
constexpr int kMaxFree = 22;
constexpr std::array<std::pair<int, int>, 6> kUpper{{{0, 0}, {0, 1}, {0, 2}, {1, 1}, {1, 2}, {2, 2}}};
// Samples per block of Jacobian rows: the normal equations are accumulated as products of
// these blocks (a few cache-friendly matrix products instead of a rank-1 update per residual).
constexpr int kBlock = 64;

using MatF = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, kMaxFree, kMaxFree>;
using VecF = Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxFree, 1>;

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
  // Roll known: the silent axis's residual, and per sample the weight of the angle residual
  // decorrelated from it, r3 - mix_i r4 (both fixed for a pass, from the state it starts at).
  double silent = 0.0;
  std::vector<double> dot_i;
  std::vector<double> mix_i;
};

// Which accelerometer parameters are free.
struct Layout {
  std::array<int, 6> upper{};  // indices into kUpper
  int upper_count = 0;
  std::array<int, 3> bias{};
  int bias_count = 0;
  int silent = -1;  // roll known: the unexcited accelerometer axis, whose reading must vanish
  int accel() const { return upper_count + bias_count; }
  int free() const { return kMag + accel() + 1; }
};

struct Problem {
  detail::Vec3View m;
  detail::Vec3View a;
  double field = 1.0;
  double gravity = 1.0;
  Layout layout;
};

State stepped(const State& s, const Layout& layout, const VecF& z) {
  State t = s;
  for (int k = 0; k < 3; ++k) {
    for (int l = 0; l < 3; ++l) t.Q(k, l) += z(3 * k + l);
  }
  t.b += z.segment<3>(9);
  for (int u = 0; u < layout.upper_count; ++u) {
    const auto& e = kUpper[static_cast<std::size_t>(layout.upper[static_cast<std::size_t>(u)])];
    t.U(e.first, e.second) += z(kMag + u);
  }
  for (int k = 0; k < layout.bias_count; ++k) {
    t.ba(layout.bias[static_cast<std::size_t>(k)]) += z(kMag + layout.upper_count + k);
  }
  t.c += z(layout.free() - 1);
  return t;
}

// Sums of squared residuals (unweighted, per kind) at a state; false if a vector vanished.
struct Sums {
  double mag = 0.0;
  double accel = 0.0;
  double dot = 0.0;
  double dot_sum = 0.0;
  double silent = 0.0;
  double dot_weighted = 0.0;  // roll known: sum of dot_i (r3 - mix_i r4)^2
  double weighted(const Weights& w) const {
    if (!w.dot_i.empty()) return w.mag * mag + w.accel * accel + dot_weighted + w.silent * silent;
    return w.mag * mag + w.accel * accel + w.dot * dot;
  }
};

// `w`: the weights whose per-sample terms (roll known) the weighted sum needs, if any yet.
bool residual_sums(const Problem& p, const State& s, Sums& out, const Weights* w = nullptr) {
  out = Sums{};
  const int u = p.layout.silent;
  const bool per_sample = w != nullptr && !w->dot_i.empty();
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
    if (u >= 0) {
      const double r4 = av(u) / p.gravity;
      out.silent += r4 * r4;
      if (per_sample) {
        const double d = r3 - w->mix_i[i] * r4;
        out.dot_weighted += w->dot_i[i] * d * d;
      }
    }
  }
  return std::isfinite(out.mag + out.accel + out.dot + out.silent + out.dot_weighted);
}

// Gauss-Newton normal equations H = J^T W J and gradient J^T W r over the free parameters.
// Rows of sqrt(W) J are gathered per block of samples and their products accumulated: the
// field residual touches the magnetometer parameters, the gravity residual the accelerometer
// ones, the angle residual all of them.
void normal_equations(const Problem& p, const State& s, const Weights& w, MatF& H, VecF& grad) {
  const Layout& layout = p.layout;
  const int nf = layout.free();
  const int na = layout.accel();
  H.setZero(nf, nf);
  grad.setZero(nf);
  Eigen::Matrix<double, kMag, kMag> h_mag = Eigen::Matrix<double, kMag, kMag>::Zero();
  Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 9, 9> h_acc = Eigen::MatrixXd::Zero(na, na);
  Eigen::Matrix<double, kBlock, kMag> rows1;
  Eigen::Matrix<double, kBlock, 9> rows2;
  Eigen::Matrix<double, kBlock, kMaxFree> rows3;
  Eigen::Matrix<double, kBlock, 1> res1;
  Eigen::Matrix<double, kBlock, 1> res2;
  Eigen::Matrix<double, kBlock, 1> res3;
  Eigen::Matrix<double, kBlock, 9> rows4;
  Eigen::Matrix<double, kBlock, 1> res4;
  const int silent = layout.silent;
  const double sw4 = std::sqrt(w.silent);
  const double sw1 = std::sqrt(w.mag);
  const double sw2 = std::sqrt(w.accel);
  const double sw3 = silent >= 0 ? 1.0 : std::sqrt(w.dot);
  const auto flush = [&](int count) {
    const auto r1 = rows1.topRows(count);
    h_mag.selfadjointView<Eigen::Lower>().rankUpdate(r1.transpose());
    grad.head<kMag>() += r1.transpose() * res1.head(count);
    if (na > 0) {
      const auto r2 = rows2.topLeftCorner(count, na);
      h_acc.selfadjointView<Eigen::Lower>().rankUpdate(r2.transpose());
      grad.segment(kMag, na) += r2.transpose() * res2.head(count);
    }
    if (silent >= 0) {
      const auto r4 = rows4.topLeftCorner(count, na);
      h_acc.selfadjointView<Eigen::Lower>().rankUpdate(r4.transpose());
      grad.segment(kMag, na) += r4.transpose() * res4.head(count);
    }
    const auto r3 = rows3.topLeftCorner(count, nf);
    H.selfadjointView<Eigen::Lower>().rankUpdate(r3.transpose());
    grad += r3.transpose() * res3.head(count);
  };
  int k = 0;
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    const Eigen::Vector3d dm = p.m[i] - s.b;
    const Eigen::Vector3d da = p.a[i] - s.ba;
    const Eigen::Vector3d h = s.Q * dm;
    const Eigen::Vector3d av = s.U * da;
    const double nh = h.norm();
    const double nav = av.norm();
    const Eigen::Vector3d hu = h / nh;
    const Eigen::Vector3d au = av / nav;
    const double hd = hu.dot(au);
    // d|h| = hu . dh, dh = dQ dm - Q db.
    for (int q = 0; q < 3; ++q) rows1.block<1, 3>(k, 3 * q) = (sw1 * hu(q) / p.field) * dm.transpose();
    rows1.block<1, 3>(k, 9) = -(sw1 / p.field) * (s.Q.transpose() * hu).transpose();
    res1(k) = sw1 * (nh / p.field - 1.0);
    const Eigen::Vector3d ua = s.U.transpose() * au;
    for (int u = 0; u < layout.upper_count; ++u) {
      const auto& e = kUpper[static_cast<std::size_t>(layout.upper[static_cast<std::size_t>(u)])];
      rows2(k, u) = sw2 * au(e.first) * da(e.second) / p.gravity;
    }
    for (int b = 0; b < layout.bias_count; ++b) {
      rows2(k, layout.upper_count + b) = -sw2 * ua(layout.bias[static_cast<std::size_t>(b)]) / p.gravity;
    }
    res2(k) = sw2 * (nav / p.gravity - 1.0);
    // d(hu . au) = ph . dh + pa . da_cal; the residual is -(hu . au) - c.
    const Eigen::Vector3d ph = (au - hd * hu) / nh;
    const Eigen::Vector3d pa = (hu - hd * au) / nav;
    for (int q = 0; q < 3; ++q) rows3.block<1, 3>(k, 3 * q) = (-sw3 * ph(q)) * dm.transpose();
    rows3.block<1, 3>(k, 9) = sw3 * (s.Q.transpose() * ph).transpose();
    const Eigen::Vector3d up = s.U.transpose() * pa;
    for (int u = 0; u < layout.upper_count; ++u) {
      const auto& e = kUpper[static_cast<std::size_t>(layout.upper[static_cast<std::size_t>(u)])];
      rows3(k, kMag + u) = -sw3 * pa(e.first) * da(e.second);
    }
    for (int b = 0; b < layout.bias_count; ++b) {
      rows3(k, kMag + layout.upper_count + b) = sw3 * up(layout.bias[static_cast<std::size_t>(b)]);
    }
    rows3(k, nf - 1) = -sw3;
    res3(k) = sw3 * (-hd - s.c);
    if (silent >= 0) {
      // r4 = (U da)_u / g: d r4 = (dU da - U db)_u / g. The angle row becomes
      // sqrt(dot_i) (J3 - mix_i J4) (rows3 above were scaled by sw3 = 1 here).
      const double r4 = av(silent) / p.gravity;
      const double mix = w.mix_i[i];
      const double swd = std::sqrt(w.dot_i[i]);
      for (int u = 0; u < na; ++u) rows4(k, u) = 0.0;
      for (int u = 0; u < layout.upper_count; ++u) {
        const auto& e = kUpper[static_cast<std::size_t>(layout.upper[static_cast<std::size_t>(u)])];
        if (e.first == silent) rows4(k, u) = da(e.second) / p.gravity;
      }
      for (int b = 0; b < layout.bias_count; ++b) {
        rows4(k, layout.upper_count + b) = -s.U(silent, layout.bias[static_cast<std::size_t>(b)]) / p.gravity;
      }
      rows3.row(k).head(nf) *= swd;
      rows3.block(k, kMag, 1, na) -= (swd * mix) * rows4.block(k, 0, 1, na);
      res3(k) = swd * (-hd - s.c - mix * r4);
      rows4.row(k).head(na) *= sw4;
      res4(k) = sw4 * r4;
    }
    if (++k == kBlock) {
      flush(k);
      k = 0;
    }
  }
  if (k > 0) flush(k);
  H.topLeftCorner<kMag, kMag>() += h_mag;
  H.block(kMag, kMag, na, na) += h_acc;
  H = MatF(H.selfadjointView<Eigen::Lower>());
}

// `s`: the state the per-sample terms (roll known) are taken at.
Weights weights_for(const Problem& p, const State& s, const Sums& sums, double floor_rel) {
  const auto n = static_cast<double>(p.m.size());
  const double sm = std::max(std::sqrt(sums.mag / n), floor_rel);
  const double sa = std::max(std::sqrt(sums.accel / n), floor_rel);
  const double cos2 = std::max(1.0 - s.c * s.c, 1e-6);
  Weights w;
  w.mag = 1.0 / (sm * sm);
  w.accel = 1.0 / (sa * sa);
  const double var3 = cos2 * (sm * sm + sa * sa);
  w.dot = 1.0 / var3;
  const int u = p.layout.silent;
  if (u < 0) return w;
  // Calibrated accelerometer noise ~ N(0, (sa g)^2 I): r4 = a_u / g has variance sa^2, and
  // r3 = -(hu . au) - c, d r3 = -pa . da with pa = (hu - hd au) / |a|, covariance -pa_u g sa^2
  // with r4. r3 - mix r4, mix = cov / var(r4) = -pa_u g, is uncorrelated with r4; its variance
  // is var(r3) - pa_u^2 g^2 sa^2 (the angle residual loses the noise along the silent axis).
  w.silent = 1.0 / (sa * sa);
  w.dot_i.resize(p.m.size());
  w.mix_i.resize(p.m.size());
  for (std::size_t i = 0; i < p.m.size(); ++i) {
    const Eigen::Vector3d h = s.Q * (p.m[i] - s.b);
    const Eigen::Vector3d av = s.U * (p.a[i] - s.ba);
    const Eigen::Vector3d hu = h / h.norm();
    const Eigen::Vector3d au = av / av.norm();
    const double pa_u = (hu(u) - hu.dot(au) * au(u)) / av.norm();
    const double mix = -pa_u * p.gravity;
    w.mix_i[i] = mix;
    w.dot_i[i] = 1.0 / std::max(var3 - mix * mix * sa * sa, 1e-3 * var3);
  }
  return w;
}

CiaJointResult solve(const detail::Vec3View& mag_raw_uT, const detail::Vec3View& accel_raw_mps2,
                     const CiaJointStart& start, double field_uT, double gravity_mps2, const CiaJointOptions& options,
                     int silent);

}  // namespace

namespace detail {

CiaJointResult fit_cia_joint(const Vec3View& mag_raw_uT, const Vec3View& accel_raw_mps2, const CiaJointStart& start,
                             double field_uT, double gravity_mps2, const CiaJointOptions& options) {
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
  if (!options.roll_known) return solve(mag_raw_uT, accel_raw_mps2, start, field_uT, gravity_mps2, options, -1);
  // Roll known: only with exactly one unexcited accelerometer column (its axis is the silent
  // one), and only if the data agree (the silent axis reads noise only).
  const auto& obs = start.accel_columns_observed;
  const auto unexcited = std::count(obs.begin(), obs.end(), false);
  if (unexcited == 1) {
    const int silent = static_cast<int>(std::find(obs.begin(), obs.end(), false) - obs.begin());
    CiaJointResult known = solve(mag_raw_uT, accel_raw_mps2, start, field_uT, gravity_mps2, options, silent);
    if (known.status == FitStatus::ok &&
        known.silent_residual_rms <= options.max_silent_ratio * std::max(known.accel_sigma_rel, kSilentFloorRel)) {
      return known;
    }
  }
  CiaJointResult unknown = solve(mag_raw_uT, accel_raw_mps2, start, field_uT, gravity_mps2, options, -1);
  unknown.roll_known_rejected = true;
  return unknown;
}

}  // namespace detail

namespace {

// The fit proper (inputs checked); silent >= 0: roll known, that accelerometer axis silent.
CiaJointResult solve(const detail::Vec3View& mag_raw_uT, const detail::Vec3View& accel_raw_mps2,
                     const CiaJointStart& start, double field_uT, double gravity_mps2, const CiaJointOptions& options,
                     int silent) {
  CiaJointResult result;
  result.mag_matrix = start.mag_matrix;
  result.mag_offset_uT = start.mag_offset_uT;
  result.accel_matrix = start.accel_matrix;
  result.accel_offset_mps2 = start.accel_offset_mps2;
  Problem p{mag_raw_uT, accel_raw_mps2, field_uT, gravity_mps2, {}};
  const auto n = static_cast<double>(mag_raw_uT.size());

  // Free parameters: all of the magnetometer and c; of the accelerometer only what the data
  // excite (an unexcited column of C leaves the matching entries of U and b_a undetermined).
  // Roll known: the silent axis's row right of the diagonal (its couplings to the excited
  // axes) and its bias are observed through its reading, which must vanish; its scale is not.
  const auto& obs = start.accel_columns_observed;
  Layout& layout = p.layout;
  layout.silent = silent;
  for (std::size_t j = 0; j < kUpper.size(); ++j) {
    const auto [row, col] = kUpper[j];
    const bool excited = obs[static_cast<std::size_t>(row)] && obs[static_cast<std::size_t>(col)];
    const bool silent_row = row == silent && col != silent && obs[static_cast<std::size_t>(col)];
    if (excited || silent_row) layout.upper[static_cast<std::size_t>(layout.upper_count++)] = static_cast<int>(j);
  }
  for (int k = 0; k < 3; ++k) {
    if (obs[static_cast<std::size_t>(k)] || k == silent) {
      layout.bias[static_cast<std::size_t>(layout.bias_count++)] = k;
    }
  }
  result.parameters = layout.free();

  State s{start.mag_matrix, start.mag_offset_uT, Eigen::Matrix3d(start.accel_matrix.triangularView<Eigen::Upper>()),
          start.accel_offset_mps2, 0.0};
  Sums sums;
  if (!residual_sums(p, s, sums)) {
    result.status = FitStatus::degenerate_coverage;
    return result;
  }
  s.c = sums.dot_sum / n;
  residual_sums(p, s, sums);
  Weights w = weights_for(p, s, sums, options.min_sigma_rel);
  // Roll known: the weighted sum needs the per-sample weights just made.
  if (silent >= 0) residual_sums(p, s, sums, &w);
  const double residuals = (silent >= 0 ? 4.0 : 3.0) * n;
  result.start_cost = sums.weighted(w) / residuals;

  MatF H;
  VecF grad;
  MatF damped;
  double cost = sums.weighted(w);
  double mu = 1e-4;
  int it = 0;
  // Levenberg-Marquardt under fixed weights, until the relative decrease of the cost is below
  // cost_tolerance. A Gauss-Newton step whose decrease is below the square root of that and
  // matches the linear model's prediction ends it as well: near the minimum each step gains
  // about the square of the previous one's relative decrease (the residuals are noise), so the
  // step that would follow is below the tolerance and its normal equations are not needed.
  const double early = std::sqrt(options.cost_tolerance);
  enum class Stop { converged, one_step, limit };
  // one_step: return after the first accepted step that the linear model predicted (its
  // decrease within 10 % of the prediction: from there the rest of the way gains about the
  // square of that relative decrease).
  const auto minimise = [&](int limit, bool one_step) {
    for (; it < limit; ++it) {
      normal_equations(p, s, w, H, grad);
      bool accepted = false;
      while (!accepted && mu < 1e12) {
        damped = H;
        damped.diagonal() += mu * H.diagonal().cwiseMax(1e-300);
        const Eigen::LLT<MatF> llt(damped);  // H + mu diag(H) is positive definite unless H degenerates
        const VecF z = llt.solve(-grad);
        if (llt.info() != Eigen::Success || !z.allFinite()) {
          mu *= 10.0;
          continue;
        }
        const State trial = stepped(s, layout, z);
        Sums trial_sums;
        const bool ok = residual_sums(p, trial, trial_sums, &w);
        const double trial_cost = ok ? trial_sums.weighted(w) : std::numeric_limits<double>::max();
        if (trial_cost <= cost) {
          const double decrease = cost - trial_cost;
          // cost(z) = cost + 2 grad . z + z^T H z for the linearised residuals.
          const double predicted = -2.0 * grad.dot(z) - z.dot(H * z);
          s = trial;
          sums = trial_sums;
          cost = trial_cost;
          mu = std::max(mu / 10.0, 1e-12);
          accepted = true;
          const double scale = std::max(cost, 1e-300);
          const bool as_predicted = std::abs(decrease - predicted) <= 0.1 * predicted;
          if (decrease <= options.cost_tolerance * scale || (decrease <= early * scale && as_predicted)) {
            ++it;
            return Stop::converged;
          }
          if (one_step && as_predicted) {
            ++it;
            return Stop::one_step;
          }
        } else {
          mu *= 10.0;
        }
      }
      if (!accepted) return Stop::converged;  // no descent left: at the minimum to rounding
    }
    return Stop::limit;
  };
  // Two passes: the noise estimates behind the weights are refreshed once from the fitted
  // residuals (the start's residuals carry the start's errors). Those of the first Gauss-Newton
  // step from the start are as good for that as those of the converged fit (they differ by the
  // square of that step's relative decrease).
  Stop stop = minimise(options.max_iterations, true);
  Weights refreshed = weights_for(p, s, sums, options.min_sigma_rel);
  const double change = std::abs(std::log(refreshed.mag / w.mag)) + std::abs(std::log(refreshed.accel / w.accel));
  // Roll known: the per-sample terms of the weighted sum change with the weights.
  const auto rescore = [&] {
    if (silent >= 0) residual_sums(p, s, sums, &w);
    cost = sums.weighted(w);
  };
  if (change >= 0.02 || silent >= 0) {
    w = std::move(refreshed);
    rescore();
    stop = minimise(2 * options.max_iterations, false);
  } else {
    // The weights stay: the first pass's fit is the result.
    if (stop == Stop::one_step) stop = minimise(options.max_iterations, false);
    w = weights_for(p, s, sums, options.min_sigma_rel);
    rescore();
  }
  const bool converged = stop == Stop::converged;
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
  result.cost = cost / residuals;
  result.roll_known = silent >= 0;
  result.silent_residual_rms = std::sqrt(sums.silent / n);
  result.status = FitStatus::ok;
  return result;
}

}  // namespace

CiaJointResult fit_cia_joint(std::span<const Eigen::Vector3d> mag_raw_uT, std::span<const Eigen::Vector3d> accel_raw_mps2,
                             const CiaJointStart& start, double field_uT, double gravity_mps2,
                             const CiaJointOptions& options) {
  return detail::fit_cia_joint(detail::Vec3View(mag_raw_uT), detail::Vec3View(accel_raw_mps2), start, field_uT,
                               gravity_mps2, options);
}

}  // namespace compass::calib
