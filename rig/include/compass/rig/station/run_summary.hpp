// The summary of a run that ended with a verdict: what the operator reads at the end of `run`
// (summary_text), the "summary" record of `run --json` and the JSON file of [store] report_dir
// (summary_json). A run whose calibration could not be fitted has a short summary (verdict
// fail, the reason, where the data is); a certified run has the whole of it.
#pragma once

#include <cstddef>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "compass/db/run_store.hpp"

namespace compass::rig {

struct RunSummary {
  bool certified = true;  ///< false: the fit failed; only unit, run_id, verdict, reason, db are set
  std::string unit;
  std::string model;
  std::string firmware;
  std::string station;
  db::RunId run_id = 0;
  db::Verdict verdict = db::Verdict::fail;
  std::string reason;  ///< why it failed (empty for a pass)
  double peak_error_deg = 0.0;
  double rms_error_deg = 0.0;
  double mean_error_deg = 0.0;
  double limit_deg = 0.0;
  std::optional<double> guard_band_deg;  ///< none: no guard band configured
  bool marginal = false;                 ///< passed within the guard band
  std::vector<db::LimitOutcome> limits;  ///< the limits beyond the peak configured (certificate's)
  double unit_heading_peak_error_deg = 0.0;
  std::size_t verification_positions = 0;
  std::size_t verification_samples = 0;
  std::size_t calibration_positions = 0;  ///< configured
  std::string samples_sha256;
  std::optional<std::string> key_fingerprint;  ///< the key that signed the certificate; none: unsigned
  db::Calibration calibration;
  int warnings = 0;
  int errors = 0;
  std::string db;  ///< the store, as an absolute path
  double elapsed_s = 0.0;
};

/// The summary block (starts with an empty line, ends with a newline). With `colour`, the
/// verdict and each limit's outcome carry ANSI colours (PASS green, MARGINAL yellow, FAIL red).
std::string summary_text(const RunSummary& summary, bool colour = false);
/// {"type": "summary", "unit", "run_id", "verdict", ...}.
nlohmann::json summary_json(const RunSummary& summary);
/// The limits beyond the peak as JSON: [{"key", "name", "unit", "limit", "value", "pass"}], the
/// one writer of them (the certificate's detail, the summary, the line service); db::limit_outcomes
/// reads them back.
nlohmann::json limits_json(const std::vector<db::LimitOutcome>& limits);

}  // namespace compass::rig
