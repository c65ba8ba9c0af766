// The unit's sample latency from a sweep's own data (latency_estimate.hpp).
#include "compass/rig/station/latency_estimate.hpp"

#include <chrono>
#include <algorithm>
#include <cmath>
#include <limits>

#include <Eigen/Dense>
#include <fmt/format.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/heading.hpp"
#include "compass/rig/station/encoder_track.hpp"

namespace compass::rig {

namespace {

using SteadyTime = std::chrono::steady_clock::time_point;

constexpr double kStepToleranceMs = 0.05;  // the search bracket's final width
constexpr double kSearchSpanMs = 150.0;    // searched either side of the start
constexpr double kRateSpanS = 0.05;  // the rate is the encoder's heading change over +- this

SteadyTime at_ns(std::int64_t ns) {
  return SteadyTime(std::chrono::duration_cast<SteadyTime::duration>(std::chrono::nanoseconds(ns)));
}

EncoderTrack track_of(const db::Position& ring) {
  EncoderTrack track;
  for (const db::EncoderSample& e : ring.encoder_readings) {
    track.add(TimedAngles{at_ns(e.host_monotonic_ns), {e.heading_deg, e.pitch_deg, e.roll_deg}});
  }
  return track;
}

/// The signed heading rate at `t` (deg/s), 0 when the readings do not reach around it.
double rate_at(const EncoderTrack& track, SteadyTime t) {
  const auto span = std::chrono::duration_cast<SteadyTime::duration>(std::chrono::duration<double>(kRateSpanS));
  const auto before = track.at(t - span);
  const auto after = track.at(t + span);
  if (!before || !after) return 0.0;
  return calib::wrap_deg_180(after->heading_deg - before->heading_deg) / (2.0 * kRateSpanS);
}

SteadyTime validity(std::int64_t receive_ns, double latency_ms) {
  return time_of_validity(at_ns(receive_ns), std::chrono::duration<double>(latency_ms / 1000.0));
}

}  // namespace

std::vector<calib::Sample> retimed_samples(const std::vector<db::Position>& rings, double north_offset_deg,
                                           double latency_ms, std::vector<double>* rate_deg_s) {
  std::vector<calib::Sample> out;
  if (rate_deg_s) rate_deg_s->clear();
  for (const db::Position& ring : rings) {
    const EncoderTrack track = track_of(ring);
    for (const db::Sample& s : ring.samples) {
      const SteadyTime t = validity(s.host_monotonic_ns, latency_ms);
      const auto truth = track.at(t);
      if (!truth) continue;
      calib::Sample c;
      c.mag_raw_uT = {s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2]};
      c.accel_raw_mps2 = {s.accel_raw_mps2[0], s.accel_raw_mps2[1], s.accel_raw_mps2[2]};
      c.truth = calib::Attitude{calib::wrap_deg_360(truth->heading_deg + north_offset_deg), truth->pitch_deg,
                                truth->roll_deg};
      out.push_back(c);
      if (rate_deg_s) rate_deg_s->push_back(rate_at(track, t));
    }
  }
  return out;
}

std::vector<db::Position> retimed_rings(const std::vector<db::Position>& rings, double latency_ms) {
  std::vector<db::Position> out = rings;
  for (db::Position& ring : out) {
    const EncoderTrack track = track_of(ring);
    std::vector<db::Sample> kept;
    for (db::Sample s : ring.samples) {
      const auto truth = track.at(validity(s.host_monotonic_ns, latency_ms));
      if (!truth) continue;
      s.truth_deg = std::array<double, 3>{truth->heading_deg, truth->pitch_deg, truth->roll_deg};
      kept.push_back(s);
    }
    ring.samples = std::move(kept);
  }
  return out;
}

namespace {

/// The reference fit with the truths at `latency_ms`, and its heading errors (deg; the kept
/// samples) with each sample's signed heading rate.
struct Trial {
  calib::FitStatus status = calib::FitStatus::invalid_input;
  std::string message;
  std::vector<double> error_deg;
  std::vector<double> rate_deg_s;
  double rms_deg = 0.0;
};

Trial trial(const std::vector<db::Position>& rings, double north_offset_deg, double latency_ms,
            const calib::CalibrationOptions& options) {
  Trial t;
  std::vector<double> rate;
  const std::vector<calib::Sample> samples = retimed_samples(rings, north_offset_deg, latency_ms, &rate);
  const calib::CalibrationOutcome fit = calib::calibrate(samples, calib::Method::reference, options);
  // An implausible fit (the truths at a wrong latency do not describe the data) still gives
  // the heading errors the search compares.
  t.status = fit.status == calib::FitStatus::implausible ? calib::FitStatus::ok : fit.status;
  t.message = fit.message;
  if (t.status != calib::FitStatus::ok) return t;
  double sum = 0.0;
  for (std::size_t i = 0; i < samples.size(); ++i) {
    if (!fit.rejected.empty() && fit.rejected[i]) continue;
    const calib::Sample& s = samples[i];
    const Eigen::Vector3d m = calib::apply(fit.calibration.mag, s.mag_raw_uT);
    const Eigen::Vector3d g = calib::apply(fit.calibration.accel, s.accel_raw_mps2);
    const double e = calib::wrap_deg_180(calib::tilt_compensated_heading_deg(m, g) - s.truth->heading_deg);
    t.error_deg.push_back(e);
    t.rate_deg_s.push_back(rate[i]);
    sum += e * e;
  }
  t.rms_deg = t.error_deg.empty() ? 0.0 : std::sqrt(sum / static_cast<double>(t.error_deg.size()));
  return t;
}

}  // namespace

LatencyEstimate estimate_latency(const std::vector<db::Position>& rings, double north_offset_deg, double start_ms,
                                 const calib::CalibrationOptions& options) {
  LatencyEstimate est;
  est.latency_ms = start_ms;
  const Trial first = trial(rings, north_offset_deg, start_ms, options);
  if (first.status != calib::FitStatus::ok) {
    est.status = first.status;
    est.message = fmt::format("the reference fit at latency {:.2f} ms failed: {}", start_ms, first.message);
    return est;
  }
  const bool clockwise = std::any_of(first.rate_deg_s.begin(), first.rate_deg_s.end(), [](double w) { return w > 1.0; });
  const bool counter = std::any_of(first.rate_deg_s.begin(), first.rate_deg_s.end(), [](double w) { return w < -1.0; });
  if (!clockwise || !counter) {
    est.status = calib::FitStatus::degenerate_coverage;
    est.message = "the latency needs rings turned in both directions";
    return est;
  }
  // Golden-section search of the fit's RMS heading error over the latency: at the true latency
  // the model is exact, elsewhere the fit absorbs part of the error at most.
  const auto cost = [&](double latency_ms) {
    const Trial t = trial(rings, north_offset_deg, latency_ms, options);
    ++est.rounds;
    return t.status == calib::FitStatus::ok ? t.rms_deg : std::numeric_limits<double>::infinity();
  };
  constexpr double kPhi = 0.6180339887498949;
  double lo = start_ms - kSearchSpanMs;
  double hi = start_ms + kSearchSpanMs;
  double x1 = hi - kPhi * (hi - lo);
  double x2 = lo + kPhi * (hi - lo);
  double f1 = cost(x1);
  double f2 = cost(x2);
  while (hi - lo > kStepToleranceMs) {
    if (f1 <= f2) {
      hi = x2;
      x2 = x1;
      f2 = f1;
      x1 = hi - kPhi * (hi - lo);
      f1 = cost(x1);
    } else {
      lo = x1;
      x1 = x2;
      f1 = f2;
      x2 = lo + kPhi * (hi - lo);
      f2 = cost(x2);
    }
  }
  est.latency_ms = 0.5 * (lo + hi);
  if (std::abs(est.latency_ms - start_ms) > kSearchSpanMs - 1.0) {
    est.status = calib::FitStatus::did_not_converge;
    est.message = fmt::format("the latency lies beyond {:g} ms of the start ({:g} ms)", kSearchSpanMs, start_ms);
    return est;
  }
  // Its standard error: the heading errors' slope against the rate at the estimate (one
  // common offset), from their scatter.
  const Trial at = trial(rings, north_offset_deg, est.latency_ms, options);
  if (at.status != calib::FitStatus::ok) {
    est.status = at.status;
    est.message = at.message;
    return est;
  }
  const Eigen::Index n = static_cast<Eigen::Index>(at.error_deg.size());
  Eigen::MatrixXd a(n, 2);
  Eigen::VectorXd b(n);
  for (Eigen::Index k = 0; k < n; ++k) {
    a(k, 0) = -at.rate_deg_s[static_cast<std::size_t>(k)];
    a(k, 1) = 1.0;
    b(k) = at.error_deg[static_cast<std::size_t>(k)];
  }
  const Eigen::Matrix2d normal = a.transpose() * a;
  const Eigen::Vector2d x = normal.ldlt().solve(a.transpose() * b);
  const double sigma2 = (b - a * x).squaredNorm() / std::max<double>(1.0, static_cast<double>(n - 2));
  est.standard_error_ms = std::sqrt(std::max(0.0, (sigma2 * normal.inverse())(0, 0))) * 1000.0;
  est.samples = static_cast<std::size_t>(n);
  est.status = calib::FitStatus::ok;
  return est;
}

}  // namespace compass::rig
