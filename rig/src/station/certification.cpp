// The certification decision (certification.hpp).
#include "compass/rig/station/certification.hpp"

#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "compass/calib/heading.hpp"
#include "compass/rig/station/run_summary.hpp"
#include "records.hpp"

namespace compass::rig {

UnitHeadingStats unit_heading_stats(const std::vector<db::Position>& positions, double north_offset_deg) {
  UnitHeadingStats st;
  double sum_sq = 0.0;
  for (const db::Position& p : positions) {
    if (std::abs(p.truth_pitch_deg) > calib::kMaxHeadingPitchDeg) continue;
    const auto with_heading = static_cast<std::size_t>(
        std::count_if(p.samples.begin(), p.samples.end(), [](const db::Sample& s) { return s.unit_heading_deg.has_value(); }));
    st.missing += p.samples.size() - with_heading;
    const std::optional<double> mean = unit_heading_error_deg(p, north_offset_deg);
    if (!mean) continue;
    st.peak_abs_deg = std::max(st.peak_abs_deg, std::abs(*mean));
    sum_sq += *mean * *mean;
    st.samples += with_heading;
    ++st.positions;
  }
  if (st.positions > 0) st.rms_deg = std::sqrt(sum_sq / static_cast<double>(st.positions));
  return st;
}

CertificationResult certify_positions(const calib::Calibration& calibration, const std::vector<db::Position>& verification,
                                      double north_offset_deg, double limit_deg,
                                      std::optional<double> guard_band_deg) {
  std::vector<db::Position> positions;
  for (const db::Position& p : verification) {
    if (p.phase == db::Phase::verification) positions.push_back(p);
  }
  CertificationResult r;
  r.north_offset_deg = north_offset_deg;
  const auto samples = to_calib_samples(positions, north_offset_deg);
  // Truth headings already carry the north offset.
  r.certificate = calib::certify(calibration, samples, 0.0, limit_deg);
  r.unit = unit_heading_stats(positions, north_offset_deg);
  r.pass = r.certificate.pass;
  r.reason = r.certificate.reason;
  if (r.pass && r.unit.positions > 0 && r.unit.peak_abs_deg > limit_deg) {
    r.pass = false;
    r.reason = fmt::format("the unit's own heading is off by {:.3f} deg (limit {:.3f})", r.unit.peak_abs_deg, limit_deg);
  }
  if (r.pass && r.unit.positions == 0) {
    r.pass = false;
    r.reason = "the unit reported no heading after the calibration was written";
  }
  r.guard_band_deg = guard_band_deg;
  if (r.pass && guard_band_deg) {
    const double peak_deg = std::max(r.certificate.errors.peak_abs_deg, r.unit.peak_abs_deg);
    r.marginal = peak_deg > limit_deg - *guard_band_deg;
    if (r.marginal)
      r.reason = fmt::format("peak {:.3f} deg within the guard band of {:.3f} deg below the limit {:.3f} deg", peak_deg,
                             *guard_band_deg, limit_deg);
  }
  return r;
}

namespace {

std::optional<double> quality_figure(const db::Calibration& calibration, const char* key) {
  const nlohmann::json q = nlohmann::json::parse(calibration.quality_json, nullptr, false);
  if (q.is_object() && q.contains(key) && q[key].is_number() && std::isfinite(q[key].get<double>()))
    return q[key].get<double>();
  return std::nullopt;
}

std::optional<double> if_finite(double v) { return std::isfinite(v) ? std::optional<double>(v) : std::nullopt; }

}  // namespace

void apply_extra_limits(CertificationResult& r, const ExtraLimitsConfig& limits, const db::Calibration& calibration) {
  std::string over;
  const auto check = [&](const char* key, const char* name, const char* unit, const std::optional<double>& limit,
                         std::optional<double> value) {
    if (!limit) return;
    db::LimitOutcome c{key, name, unit, *limit, value, value && *value <= *limit};
    if (!c.pass) {
      over += over.empty() ? "" : "; ";
      over += value ? fmt::format("{} {:.4g} {} over the limit {:.4g} {}", name, *value, unit, *limit, unit)
                    : fmt::format("{} not reported by the fit (limit {:.4g} {})", name, *limit, unit);
    }
    r.limits.push_back(std::move(c));
  };
  const calib::HeadingErrorStats& e = r.certificate.errors;
  const bool measured = !e.per_position.empty();  // no statistics without a verification position
  const auto& b = calibration.mag_offset_uT;
  check("max_rms_error_deg", "RMS heading error (per-position means)", "deg", limits.max_rms_error_deg,
        measured ? if_finite(e.rms_deg) : std::nullopt);
  check("max_sample_error_deg", "largest single-sample heading error", "deg", limits.max_sample_error_deg,
        measured ? if_finite(e.sample_peak_abs_deg) : std::nullopt);
  check("max_field_residual_uT", "calibrated field magnitude spread (sd)", "uT", limits.max_field_residual_uT,
        quality_figure(calibration, "field_magnitude_std_uT"));
  check("max_dip_spread_deg", "dip angle spread (sd)", "deg", limits.max_dip_spread_deg,
        quality_figure(calibration, "dip_std_deg"));
  check("max_hard_iron_uT", "hard-iron offset magnitude", "uT", limits.max_hard_iron_uT,
        if_finite(std::sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])));
  if (over.empty()) return;
  r.reason = r.pass ? over : r.reason + "; " + over;
  r.pass = false;
  r.marginal = false;
}

std::optional<double> guard_band_deg(const GuardBandConfig& config, const db::Calibration& calibration, double limit_deg) {
  switch (config.kind) {
    case GuardBandConfig::Kind::none:
      return std::nullopt;
    case GuardBandConfig::Kind::fixed:
      return std::min(config.fixed_deg, limit_deg);
    case GuardBandConfig::Kind::predicted: {
      double sigma_deg = 0.0;
      const nlohmann::json q = nlohmann::json::parse(calibration.quality_json, nullptr, false);
      if (q.is_object() && q.contains("predicted_heading_sigma_deg") && q["predicted_heading_sigma_deg"].is_number())
        sigma_deg = q["predicted_heading_sigma_deg"].get<double>();
      if (!std::isfinite(sigma_deg) || sigma_deg < 0.0) sigma_deg = 0.0;
      return std::min(config.sigmas * sigma_deg, limit_deg);
    }
  }
  return std::nullopt;
}

nlohmann::json CertificationResult::detail() const {
  const calib::HeadingErrorStats& e = certificate.errors;
  nlohmann::json j{{"reason", reason},
          {"positions", e.per_position.size()},
          {"samples", e.count},
          {"excluded_samples", e.excluded},
          {"sample_peak_abs_deg", e.sample_peak_abs_deg},
          {"sample_rms_deg", e.sample_rms_deg},
          {"north_offset_deg", north_offset_deg},
          {"unit_heading",
           {{"positions", unit.positions},
            {"samples", unit.samples},
            {"missing", unit.missing},
            {"peak_abs_deg", unit.peak_abs_deg},
            {"rms_deg", unit.rms_deg}}}};
  if (guard_band_deg) {
    j["guard_band_deg"] = *guard_band_deg;
    j["grade"] = grade();
  }
  // Only when some are configured, so that the detail (and the signed payload) of a certificate
  // without them is what it always was.
  if (!limits.empty()) j["limits"] = limits_json(limits);
  return j;
}

db::Certificate to_db(const CertificationResult& result, db::RunId run, db::CalibrationId calibration,
                      const std::string& samples_sha256, db::Source source) {
  db::Certificate d;
  d.run_id = run;
  d.calibration_id = calibration;
  d.verdict = result.verdict();
  d.limit_deg = result.certificate.limit_deg;
  d.peak_error_deg = result.certificate.errors.peak_abs_deg;
  d.rms_error_deg = result.certificate.errors.rms_deg;
  d.mean_error_deg = result.certificate.errors.mean_deg;
  d.samples_sha256 = samples_sha256;
  d.detail_json = result.detail().dump();
  d.source = source;
  d.guard_band_deg = result.guard_band_deg;
  d.marginal = result.marginal;
  return d;
}

}  // namespace compass::rig
