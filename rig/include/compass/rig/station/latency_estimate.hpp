// The unit's sample latency, estimated from a sweep's own data.
//
// In: the sweep's rings as recorded (each sample's host receive time, raw readings; each ring's
// raw encoder readings), the site's north offset, a starting latency (the [compass] latency_ms
// prior, or 0) and the fit's options. Out: the latency, and the samples re-timed with it (their
// truths interpolated at receive time minus the latency, EncoderTrack).
//
// Why it can be estimated: a sample that describes the table `L` before it arrived, given the
// truth of `L'` before, is off in heading by -w (L - L') (w: the signed heading rate of its
// ring). A static calibration cannot follow a bias that changes sign with the direction of
// turn, so the reference fit with the truths at L' leaves heading errors that grow with
// |L - L'|, and at the true latency only the noise. The estimate is the latency at which the
// fit's RMS heading error is least: a golden-section search within 150 ms either side of the
// start, to a bracket of 0.05 ms, one reference fit per step (about 25). Its standard error is
// that of the heading errors' slope against w at the estimate. It needs rings turned in both
// directions (status degenerate_coverage otherwise).
//
// Pure functions; thread-safe.
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include "compass/calib/calibration.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig {

/// The samples of `rings` with their truths interpolated at receive time minus `latency_ms`
/// (samples outside their ring's encoder readings are left out); `rate_deg_s`, when given,
/// gets each sample's signed heading rate (deg/s) from the encoder readings.
std::vector<calib::Sample> retimed_samples(const std::vector<db::Position>& rings, double north_offset_deg,
                                           double latency_ms, std::vector<double>* rate_deg_s = nullptr);

/// `rings` with every sample's truth re-interpolated at `latency_ms` (samples without truth at
/// that latency dropped), for the fit.
std::vector<db::Position> retimed_rings(const std::vector<db::Position>& rings, double latency_ms);

struct LatencyEstimate {
  calib::FitStatus status = calib::FitStatus::invalid_input;
  double latency_ms = 0.0;
  /// Standard error (ms): of the heading errors' slope against the rate, at the estimate.
  double standard_error_ms = 0.0;
  int rounds = 0;  ///< reference fits of the search
  std::size_t samples = 0;
  std::string message;  ///< why, when status is not ok
};

LatencyEstimate estimate_latency(const std::vector<db::Position>& rings, double north_offset_deg, double start_ms,
                                 const calib::CalibrationOptions& options = {});

}  // namespace compass::rig
