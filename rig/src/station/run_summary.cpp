// The end-of-run summary as text and as JSON (run_summary.hpp).
#include "compass/rig/station/run_summary.hpp"

#include <fmt/format.h>

#include "records.hpp"

namespace compass::rig {

namespace {

/// `word` ("PASS", "MARGINAL", "FAIL") in its colour, or as it is.
std::string verdict_word(std::string_view word, bool colour) {
  if (!colour) return std::string(word);
  const char* code = word == "PASS" ? "\033[1;32m" : word == "MARGINAL" ? "\033[1;33m" : "\033[1;31m";
  return fmt::format("{}{}\033[0m", code, word);
}

}  // namespace

std::string summary_text(const RunSummary& s, bool colour) {
  const bool passed = s.verdict == db::Verdict::pass;
  if (!s.certified) {
    return fmt::format("\n  unit {}  {}   (run {})\n  reason          {}\n  data            {}\n", s.unit,
                       verdict_word("FAIL", colour), s.run_id, s.reason, s.db);
  }
  const db::Calibration& c = s.calibration;
  const auto& m = c.mag_matrix;
  const auto& a = c.accel_matrix;
  std::string text;
  text += fmt::format("\n  unit {}  {}   (model {}, firmware {}; station {}, run {})\n", s.unit,
                      verdict_word(s.marginal ? "MARGINAL" : passed ? "PASS" : "FAIL", colour), s.model, s.firmware,
                      s.station, s.run_id);
  text += fmt::format("  heading error   peak {:.3f} deg   rms {:.3f} deg   mean {:+.3f} deg   limit {:.3f} deg{}\n",
                      s.peak_error_deg, s.rms_error_deg, s.mean_error_deg, s.limit_deg,
                      s.guard_band_deg ? fmt::format("   guard band {:.3f} deg", *s.guard_band_deg) : std::string());
  if (s.marginal) text += fmt::format("  marginal        {} (it passes and is shipped)\n", s.reason);
  text += fmt::format("                  {} verification positions, {} samples; unit's own heading peak {:.3f} deg\n",
                      s.verification_positions, s.verification_samples, s.unit_heading_peak_error_deg);
  for (const db::LimitOutcome& l : s.limits)
    text += fmt::format("  limit           {} {} {} (limit {:.4g} {})  {}\n", l.name,
                        l.value ? fmt::format("{:.4g}", *l.value) : std::string("not reported"), l.unit, l.limit, l.unit,
                        verdict_word(l.pass ? "PASS" : "FAIL", colour));
  if (!passed) text += fmt::format("  reason          {}\n", s.reason);
  text += fmt::format("  calibration     method {}, {} calibration positions\n", c.method, s.calibration_positions);
  text += fmt::format("  mag  Q          [{:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}]\n", m[0],
                      m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
  text += fmt::format("  mag  b (uT)     [{:.4f} {:.4f} {:.4f}]\n", c.mag_offset_uT[0], c.mag_offset_uT[1], c.mag_offset_uT[2]);
  text += fmt::format("  accel U         [{:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}; {:9.5f} {:9.5f} {:9.5f}]\n", a[0],
                      a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8]);
  text += fmt::format("  accel b (m/s2)  [{:.4f} {:.4f} {:.4f}]\n", c.accel_offset_mps2[0], c.accel_offset_mps2[1],
                      c.accel_offset_mps2[2]);
  text += fmt::format("  events          {} warnings, {} errors\n", s.warnings, s.errors);
  text += fmt::format("  data            {} (run {}, samples sha256 {}...)\n", s.db, s.run_id, s.samples_sha256.substr(0, 16));
  text += s.key_fingerprint ? fmt::format("  signature       Ed25519, station key {}\n", *s.key_fingerprint)
                            : std::string("  signature       UNSIGNED (no [station] signing_key)\n");
  text += fmt::format("  time            {:.1f} s\n", s.elapsed_s);
  return text;
}

nlohmann::json limits_json(const std::vector<db::LimitOutcome>& limits) {
  nlohmann::json list = nlohmann::json::array();
  for (const db::LimitOutcome& l : limits)
    list.push_back({{"key", l.key},
                    {"name", l.name},
                    {"unit", l.unit},
                    {"limit", l.limit},
                    {"value", l.value ? nlohmann::json(*l.value) : nlohmann::json(nullptr)},
                    {"pass", l.pass}});
  return list;
}

nlohmann::json summary_json(const RunSummary& s) {
  if (!s.certified) {
    return {{"type", "summary"}, {"unit", s.unit},         {"run_id", s.run_id},
            {"verdict", "fail"}, {"reason", s.reason},     {"db", s.db}};
  }
  nlohmann::json j{{"type", "summary"},
                   {"unit", s.unit},
                   {"station", s.station},
                   {"run_id", s.run_id},
                   {"verdict", db::to_string(s.verdict)},
                   {"peak_error_deg", s.peak_error_deg},
                   {"rms_error_deg", s.rms_error_deg},
                   {"mean_error_deg", s.mean_error_deg},
                   {"limit_deg", s.limit_deg},
                   {"unit_heading_peak_error_deg", s.unit_heading_peak_error_deg},
                   {"samples_sha256", s.samples_sha256},
                   {"signed", s.key_fingerprint.has_value()},
                   {"key_fingerprint", s.key_fingerprint ? nlohmann::json(*s.key_fingerprint) : nlohmann::json(nullptr)},
                   {"db", s.db},
                   {"warnings", s.warnings},
                   {"errors", s.errors},
                   {"elapsed_s", s.elapsed_s}};
  // Only with a guard band, so that the summary of a station without one is what it always was.
  if (s.guard_band_deg) {
    j["guard_band_deg"] = *s.guard_band_deg;
    j["grade"] = s.marginal ? "marginal" : db::to_string(s.verdict);
  }
  if (!s.limits.empty()) j["limits"] = limits_json(s.limits);  // likewise only when configured
  j.update(coefficients_json(s.calibration));
  if (s.verdict != db::Verdict::pass) j["reason"] = s.reason;
  return j;
}

}  // namespace compass::rig
