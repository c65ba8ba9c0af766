// The certification decision, pure: a calibration, the verification positions it is judged on,
// the north offset and the limit in; the verdict, its reason and the statistics out. Used by
// the station at the end of a run and meant for `replay`, so that both apply the same rule.
//
// The rule: calib::certify on the raw verification samples (per-position mean heading errors
// against encoder truth + north offset; peak within the limit), AND the heading the unit
// computes itself with the coefficients written into it (Sample::unit_heading_deg) within the
// limit at every position where it reported one; a unit that reported no heading at all fails
// (it does not apply what was written). Positions steeper than calib::kMaxHeadingPitchDeg have no
// defined heading and are left out of both.
//
// The guard band (configuration.md, [limits]): a unit that passes with its peak error (the
// calibration's or its own heading's, whichever is larger) above limit - guard band is
// MARGINAL. It still passes and is shipped; the certificate records the band and the mark.
//
// The limits beyond the peak (apply_extra_limits: RMS and single-sample heading error, field
// residual, dip spread, hard-iron magnitude), each only when configured: a unit over any fails,
// whatever the guard band said; the band is not applied to them (it is a heading uncertainty of
// the peak, and they are hard limits). Each check is recorded in the certificate's detail.
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// Errors of the unit's own heading, per position mean as in calib::heading_error_stats.
struct UnitHeadingStats {
  std::size_t positions = 0;
  std::size_t samples = 0;
  std::size_t missing = 0;  ///< samples without a unit heading
  double peak_abs_deg = 0.0;
  double rms_deg = 0.0;
};

UnitHeadingStats unit_heading_stats(const std::vector<db::Position>& positions, double north_offset_deg);

struct CertificationResult {
  bool pass = false;
  std::string reason;          ///< one line
  calib::Certificate certificate;  ///< the calibration's own verdict and its statistics
  UnitHeadingStats unit;
  double north_offset_deg = 0.0;
  std::optional<double> guard_band_deg;  ///< none: no guard band configured
  bool marginal = false;                 ///< passed, with its peak within the guard band
  std::vector<db::LimitOutcome> limits;  ///< the limits beyond the peak that were configured

  db::Verdict verdict() const { return pass ? db::Verdict::pass : db::Verdict::fail; }
  /// "pass", "marginal" or "fail".
  const char* grade() const noexcept { return !pass ? "fail" : marginal ? "marginal" : "pass"; }
  /// The certificate's detail document (db::Certificate::detail_json).
  nlohmann::json detail() const;
};

/// `verification` holds the verification positions (positions of other phases are ignored).
CertificationResult certify_positions(const calib::Calibration& calibration, const std::vector<db::Position>& verification,
                                      double north_offset_deg, double limit_deg,
                                      std::optional<double> guard_band_deg = std::nullopt);

/// Judges `result` on the configured limits beyond the peak: the heading figures from its own
/// statistics (RMS of the per-position means, largest single sample), the fit figures from the
/// calibration's quality document (field_magnitude_std_uT, dip_std_deg) and the hard iron from
/// its offset. Records every check; a unit over any fails (no longer marginal), the reason naming
/// each limit it is over.
void apply_extra_limits(CertificationResult& result, const ExtraLimitsConfig& limits, const db::Calibration& calibration);

/// The guard band for a calibration (deg, at most the limit; none: Kind::none). `predicted`
/// takes the fit's predicted 1-sigma level heading error from its quality document
/// (db::Calibration::quality_json, "predicted_heading_sigma_deg"; 0 for a method that predicts none).
std::optional<double> guard_band_deg(const GuardBandConfig& config, const db::Calibration& calibration, double limit_deg);

/// The certificate row for `result` (verdict, limit, errors, detail, the samples' SHA-256).
db::Certificate to_db(const CertificationResult& result, db::RunId run, db::CalibrationId calibration,
                      const std::string& samples_sha256, db::Source source);

}  // namespace compass::rig
