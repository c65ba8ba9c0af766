// The certificate report and the line view as HTML: see report.hpp.
#include "report.hpp"

#include <algorithm>
#include <cctype>
#include <chrono>
#include <cmath>
#include <ctime>
#include <map>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "compass/calib/attitude.hpp"
#include "compass/calib/heading.hpp"
#include "compass/db/signing.hpp"
#include "line_figures.hpp"
#include "records.hpp"
#include "report_charts.hpp"
#include "report_sections.hpp"

namespace compass::rig {

namespace {

constexpr const char* kStyle = R"css(
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; max-width: 70em; }
h1 { margin-bottom: 0.2em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
.verdict { display: inline-block; font-size: 2em; font-weight: bold; padding: 0.1em 0.6em; color: #fff; }
.pass { background: #1a7f37; } .fail { background: #cf222e; } .none { background: #6e7781; } .marginal { background: #9a6700; }
td.pass, td.fail, td.none, td.marginal { color: #fff; font-weight: bold; }
.bad { color: #cf222e; font-weight: bold; } .ok { color: #1a7f37; font-weight: bold; }
code { font-size: 0.9em; word-break: break-all; }
.meta { color: #555; }
)css";

/// The whole page. Nothing in it depends on when it is rendered: the same store gives the same
/// bytes (the page says what it was made from, not when).
std::string page(const std::string& title, const std::string& body, const std::string& printed_header) {
  return fmt::format(
      "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n<style>{}{}{}</style>\n"
      "</head>\n<body>\n{}<p class=\"meta\">compass-rig report, from the records in the run store</p>\n</body>\n</html>\n",
      html_escape(title), kStyle, kPrintStyle, page_rule(printed_header), body);
}

std::string row(const std::string& key, const std::string& value_html) {
  return fmt::format("<tr><th>{}</th><td>{}</td></tr>\n", html_escape(key), value_html);
}

std::string matrix_html(const std::array<double, 9>& m) {
  std::string out = "<table>";
  for (int r = 0; r < 3; ++r) {
    out += "<tr>";
    for (int k = 0; k < 3; ++k) out += fmt::format("<td class=\"num\">{:.6f}</td>", m[static_cast<std::size_t>(3 * r + k)]);
    out += "</tr>";
  }
  return out + "</table>";
}

std::string vector_html(const std::array<double, 3>& v) { return fmt::format("[{:.4f}, {:.4f}, {:.4f}]", v[0], v[1], v[2]); }

/// The run's own certificate (source run): a replay never stands in for it.
std::optional<db::Certificate> certificate_of(const db::RunStore& store, db::RunId run) {
  return store.run_certificate(run);
}

/// Who signed a certificate, for a table cell: the key's fingerprint, or "unsigned".
std::string signer_html(const db::Certificate& c, bool full) {
  if (!c.signature) return "<span class=\"bad\">unsigned</span>";
  const std::string fp = c.key_fingerprint.value_or("?");
  return "<code>" + html_escape(full ? fp : fp.substr(0, 16) + "...") + "</code>";
}

std::string verdict_class(const std::optional<db::Certificate>& c) {
  if (!c) return "none";
  return db::grade(*c);
}

std::string verdict_text(const std::optional<db::Certificate>& c) {
  if (!c) return "NOT CERTIFIED";
  const std::string g = db::grade(*c);
  return g == "marginal" ? "MARGINAL" : g == "pass" ? "PASS" : "FAIL";
}

/// Heading error of each verification position: computed with the certificate's calibration,
/// and the unit's own heading, both against encoder truth + the run's north offset.
struct PositionRow {
  const db::Position* position = nullptr;
  std::optional<double> error_deg;       ///< mean over the position's samples
  std::optional<double> peak_sample_deg; ///< largest |error| of one sample
  std::optional<double> unit_error_deg;  ///< the unit's own heading, mean
};

std::vector<PositionRow> position_rows(const std::vector<db::Position>& positions, const db::Run& run,
                                       const std::optional<db::Calibration>& calibration) {
  std::map<int, calib::PositionError> errors;  // by position index
  if (calibration) {
    const calib::Calibration cal = from_db(*calibration);
    const auto samples = to_calib_samples(positions, run.north_offset_deg);
    for (const auto& e : calib::heading_error_stats(cal.mag, cal.accel, samples, 0.0).per_position)
      errors.emplace(e.position_index, e);
  }
  std::vector<PositionRow> rows;
  for (const auto& p : positions) {
    PositionRow r;
    r.position = &p;
    if (const auto it = errors.find(p.index); it != errors.end()) {
      r.error_deg = it->second.mean_error_deg;
      r.peak_sample_deg = it->second.peak_abs_error_deg;
    }
    r.unit_error_deg = unit_heading_error_deg(p, run.north_offset_deg);
    rows.push_back(r);
  }
  return rows;
}

/// What a person reads for each figure of a calibration's quality document (calibration_io.cpp):
/// its name, its unit and what it says. Figures not listed here are shown under their key.
struct QualityFigure {
  const char* key;
  const char* name;
  const char* unit;  ///< "" for a count or a pure number
  const char* what;
};

constexpr QualityFigure kQualityFigures[] = {
    {"samples_total", "samples", "", "calibration samples recorded"},
    {"samples_used", "samples used", "", "after outlier rejection"},
    {"samples_rejected", "samples rejected", "", "left out as outliers"},
    {"mag_residual_rms", "magnetometer fit residual (RMS)", "", "of the fitted model, relative to the field"},
    {"field_magnitude_mean_uT", "calibrated field magnitude (mean)", "uT", "|m_cal| over the samples"},
    {"field_magnitude_std_uT", "calibrated field magnitude (spread)", "uT", "standard deviation of |m_cal|: 0 for a perfect sphere"},
    {"dip_mean_deg", "dip angle (mean)", "deg", "angle of the calibrated field below the horizontal"},
    {"dip_std_deg", "dip angle (spread)", "deg", "standard deviation of the dip: constant for a perfect calibration"},
    {"gravity_mean_mps2", "calibrated gravity (mean)", "m/s^2", "|a_cal| over the samples"},
    {"gravity_std_mps2", "calibrated gravity (spread)", "m/s^2", "standard deviation of |a_cal|"},
    {"accel_residual_rms", "accelerometer fit residual (RMS)", "", ""},
    {"mag_coverage_isotropy", "magnetometer coverage isotropy", "", "0 .. 1: how evenly the field directions cover the sphere"},
    {"mag_coverage_bins", "magnetometer coverage", "", "fraction of the sphere's bins reached"},
    {"accel_coverage_isotropy", "accelerometer coverage isotropy", "", "0 .. 1"},
    {"accel_coverage_bins", "accelerometer coverage", "", "fraction of the sphere's bins reached"},
    {"accel_route", "accelerometer calibration route", "", "ellipsoid, truth or planar"},
    {"accel_columns_observed", "accelerometer columns observed", "", "matrix columns the schedule excites"},
    {"mag_condition_number", "magnetometer fit condition number", "", "large: poorly determined"},
    {"accel_condition_number", "accelerometer fit condition number", "", ""},
    {"rotation_condition_number", "rotation step condition number", "", "0 for the ellipsoid method"},
    {"rotation_angle_deg", "rotation applied on top of the ellipsoid fit", "deg", "misalignment corrected"},
    {"lambda", "Tikhonov lambda", "", "regularisation of cia-linear"},
    {"iterations", "iterations", "", ""},
    {"predicted_heading_sigma_deg", "predicted heading error (1 sigma)", "deg", "at level, from the fit's covariance"},
    {"dip_sigma_deg", "dip uncertainty (1 sigma)", "deg", ""},
    {"noise_sigma_uT", "magnetometer noise (1 sigma)", "uT", "estimated from the residuals"},
    {"singular_values", "singular values of the rotation step", "", ""},
};

std::string quality_value(const nlohmann::json& value) {
  if (value.is_number_float()) return fmt::format("{:.6g}", value.get<double>());
  if (value.is_string()) return value.get<std::string>();
  if (value.is_array()) {
    std::string out;
    for (const auto& v : value) out += (out.empty() ? "" : ", ") + quality_value(v);
    return "[" + out + "]";
  }
  return value.dump();
}

/// The quality document as a table a person reads: known figures by name with their unit and
/// meaning, in a fixed order, then any other figure under its key.
std::string quality_table(const nlohmann::json& quality) {
  std::string b = "<table class=\"quality\">\n<thead><tr><th>figure</th><th class=\"num\">value</th><th>unit</th>"
                  "<th>what it says</th></tr></thead>\n";
  for (const QualityFigure& f : kQualityFigures) {
    if (!quality.contains(f.key)) continue;
    b += fmt::format("<tr><td>{}</td><td class=\"num\">{}</td><td>{}</td><td>{}</td></tr>\n", html_escape(f.name),
                     html_escape(quality_value(quality[f.key])), html_escape(f.unit), html_escape(f.what));
  }
  for (const auto& [key, value] : quality.items()) {
    const bool known = std::any_of(std::begin(kQualityFigures), std::end(kQualityFigures),
                                   [&](const QualityFigure& f) { return key == f.key; });
    if (!known)
      b += fmt::format("<tr><td><code>{}</code></td><td class=\"num\">{}</td><td></td><td></td></tr>\n", html_escape(key),
                       html_escape(quality_value(value)));
  }
  return b + "</table>\n";
}

/// Every limit the certificate was judged on, with its value and outcome: the peak heading
/// error (with the guard band, if any) and the limits beyond it recorded in the detail.
std::string limits_table(const db::Certificate& c) {
  const auto outcome = [](const std::string& css, const std::string& text) {
    return fmt::format("<td class=\"{}\">{}</td>", css, text);
  };
  std::string b = "<h3>Limits</h3>\n<table class=\"limits\">\n<thead><tr><th>limit</th><th class=\"num\">value</th>"
                  "<th class=\"num\">limit</th><th>unit</th><th>outcome</th></tr></thead>\n";
  const std::string g = db::grade(c);
  const bool peak_over = c.peak_error_deg > c.limit_deg;
  b += fmt::format("<tr><td>peak heading error (per-position mean)</td><td class=\"num\">{:.4f}</td><td class=\"num\">{:.4f}{}</td>"
                   "<td>deg</td>{}</tr>\n",
                   c.peak_error_deg, c.limit_deg,
                   c.guard_band_deg ? fmt::format(" (guard band {:.4f})", *c.guard_band_deg) : std::string(),
                   peak_over ? outcome("fail", "FAIL") : g == "marginal" ? outcome("marginal", "MARGINAL") : outcome("pass", "PASS"));
  const auto number = [](const std::optional<double>& v) { return v ? fmt::format("{:.4f}", *v) : std::string("-"); };
  for (const db::LimitOutcome& l : db::limit_outcomes(c))
    b += fmt::format("<tr><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{:.4f}</td><td>{}</td>{}</tr>\n",
                     html_escape(l.name), number(l.value), l.limit, html_escape(l.unit),
                     l.pass ? outcome("pass", "PASS") : outcome("fail", "FAIL"));
  return b + "</table>\n";
}

std::string number_or_dash(const std::optional<double>& v, const char* format = "{:+.4f}") {
  return v ? fmt::format(fmt::runtime(format), *v) : std::string("-");
}

}  // namespace

std::string unit_report_html(const db::RunStore& store, const std::string& serial, std::optional<db::RunId> run_id,
                             const std::string& store_name) {
  const auto unit = store.unit(serial);
  if (!unit) throw std::runtime_error(fmt::format("unit '{}' is not in {}", serial, store_name));
  std::optional<db::Run> run;
  if (run_id) {
    run = store.run(*run_id);
    if (!run || run->unit_serial != serial)
      throw std::runtime_error(fmt::format("run {} of unit '{}' is not in {}", *run_id, serial, store_name));
  } else {
    run = store.latest_run(serial, db::RunState::completed);
    if (!run) run = store.latest_run(serial);  // an unfinished run still has a report: not certified
    if (!run) throw std::runtime_error(fmt::format("unit '{}' has no run in {}", serial, store_name));
  }
  const auto certificates = store.certificates(run->id);
  const auto certificate = certificate_of(store, run->id);
  std::optional<db::Calibration> calibration;
  if (certificate) {
    calibration = store.calibration(certificate->calibration_id);
  } else {
    calibration = store.run_calibration(run->id);
  }
  const auto verification = store.positions(run->id, db::Phase::verification);
  const std::size_t calibration_positions = store.positions(run->id, db::Phase::calibration).size();
  const std::string samples_now = store.samples_sha256(run->id);

  std::string b;
  b += fmt::format("<h1>Compass unit {}</h1>\n", html_escape(unit->serial));
  b += fmt::format("<p><span class=\"verdict {}\">{}</span>{}</p>\n", verdict_class(certificate), verdict_text(certificate),
                   certificate && !certificate->signature ? " <span class=\"bad\">UNSIGNED</span>" : "");
  std::string reason;
  nlohmann::json detail;
  if (certificate) {
    detail = nlohmann::json::parse(certificate->detail_json, nullptr, false);
    if (detail.is_object() && detail.contains("reason") && detail["reason"].is_string())
      reason = detail["reason"].get<std::string>();
  }

  b += "<h2>Result</h2>\n<table>\n";
  if (certificate) {
    b += row("heading error limit", fmt::format("{:.3f} deg", certificate->limit_deg));
    b += row("peak heading error", fmt::format("{:.4f} deg", certificate->peak_error_deg));
    b += row("RMS heading error", fmt::format("{:.4f} deg", certificate->rms_error_deg));
    b += row("mean heading error", fmt::format("{:+.4f} deg", certificate->mean_error_deg));
    b += row("margin to the limit", fmt::format("{:+.4f} deg", certificate->limit_deg - certificate->peak_error_deg));
    if (certificate->guard_band_deg)
      b += row("guard band", fmt::format("{:.4f} deg below the limit: a passing unit whose peak lies above {:.4f} deg is "
                                         "MARGINAL (it passes and is shipped); this one is {}",
                                         *certificate->guard_band_deg, certificate->limit_deg - *certificate->guard_band_deg,
                                         certificate->marginal ? "MARGINAL" : db::grade(*certificate) == std::string_view("pass") ? "not marginal" : "FAIL"));
    if (!reason.empty()) b += row("reason", html_escape(reason));
    b += row("issued", html_escape(utc_text(certificate->created_utc_ms)) + " (" + db::to_string(certificate->source) + ")");
  } else {
    b += row("certificate", fmt::format("none: the run is {}{}", db::to_string(run->state),
                                        run->state_detail.empty() ? "" : " (" + html_escape(run->state_detail) + ")"));
  }
  b += row("verification positions", fmt::format("{}", verification.size()));
  b += "</table>\n";
  if (certificate) b += limits_table(*certificate);

  b += "<h2>Evidence</h2>\n<table>\n";
  if (certificate) {
    const bool ok = certificate->samples_sha256 == samples_now;
    b += row("samples SHA-256 at certification", "<code>" + html_escape(certificate->samples_sha256) + "</code>");
    b += row("samples SHA-256 now", "<code>" + html_escape(samples_now) + "</code>");
    b += row("check", ok ? "<span class=\"ok\">matches: the certificate rests on the recorded samples</span>"
                         : "<span class=\"bad\">DOES NOT MATCH: the samples changed after certification</span>");
    if (certificate->signature) {
      b += row("signature", "Ed25519 by the station key with fingerprint " + signer_html(*certificate, true));
      b += row("signature (base64)", "<code>" + html_escape(db::base64_encode(*certificate->signature)) + "</code>");
      b += row("signed payload", "<code>" + html_escape(certificate->payload.value_or("")) + "</code>");
      b += row("checking it", "<code>compass-rig verify --db FILE --trust STATION.pub</code> (this page does not check "
                              "signatures)");
    } else {
      b += row("signature", "<span class=\"bad\">unsigned</span>: no station key signed this certificate, so nothing "
                            "proves where it came from");
    }
  } else {
    b += row("samples SHA-256 now", "<code>" + html_escape(samples_now) + "</code>");
  }
  b += row("run store", html_escape(store_name));
  b += "</table>\n";

  b += "<h2>Unit and run</h2>\n<table>\n";
  b += row("serial", html_escape(unit->serial));
  b += row("model", html_escape(unit->model));
  b += row("firmware", html_escape(unit->firmware));
  b += row("station", html_escape(run->station_id));
  b += row("run", fmt::format("{} ({}{})", run->id, db::to_string(run->state),
                              run->state_detail.empty() ? "" : ": " + html_escape(run->state_detail)));
  b += row("started", html_escape(utc_text(run->started_utc_ms)));
  b += row("ended", html_escape(utc_text(run->ended_utc_ms)));
  b += row("operator", html_escape(run->operator_name.empty() ? "-" : run->operator_name));
  b += row("software", html_escape(run->software_version) + " (git " + html_escape(run->git_revision) + ")");
  b += row("configuration SHA-256", "<code>" + html_escape(run->config_sha256) + "</code>");
  b += row("north offset", fmt::format("{:.3f} deg (encoder zero to magnetic north)", run->north_offset_deg));
  b += "</table>\n";

  b += "<h2>Calibration</h2>\n";
  if (calibration) {
    b += "<table>\n";
    b += row("method", html_escape(calibration->method) + " (fit " + html_escape(calibration->fit_status) + ")");
    b += row("calibration positions", fmt::format("{}", calibration_positions));
    if (calibration->lambda) b += row("Tikhonov lambda", fmt::format("{:.4g}", *calibration->lambda));
    b += row("magnetometer matrix", matrix_html(calibration->mag_matrix));
    b += row("magnetometer offset (uT)", vector_html(calibration->mag_offset_uT));
    b += row("accelerometer matrix", matrix_html(calibration->accel_matrix));
    b += row("accelerometer offset (m/s^2)", vector_html(calibration->accel_offset_mps2));
    b += "</table>\n<p class=\"meta\">m_cal = matrix (m_raw - offset), body frame FRD.</p>\n";
    const auto quality = nlohmann::json::parse(calibration->quality_json, nullptr, false);
    if (quality.is_object() && !quality.empty()) b += "<h3>Calibration quality</h3>\n" + quality_table(quality);
  } else {
    b += "<p>No calibration was stored for this run.</p>\n";
  }

  b += "<h2>Verification</h2>\n";
  const auto rows = position_rows(verification, *run, calibration);
  if (rows.empty()) {
    b += "<p>No verification position was recorded.</p>\n";
  } else {
    b += "<table>\n<thead><tr><th class=\"num\">position</th><th class=\"num\">heading (deg)</th><th class=\"num\">pitch (deg)</th>"
         "<th class=\"num\">roll (deg)</th><th class=\"num\">samples</th><th class=\"num\">heading error (deg)</th>"
         "<th class=\"num\">peak sample |error| (deg)</th><th class=\"num\">unit's own heading error (deg)</th></tr></thead>\n";
    const double limit = certificate ? certificate->limit_deg : run->max_heading_error_deg;
    for (const auto& r : rows) {
      const bool over = r.error_deg && std::abs(*r.error_deg) > limit;
      b += fmt::format(
          "<tr class=\"position\"><td class=\"num\">{}</td><td class=\"num\">{:.3f}</td><td class=\"num\">{:.3f}</td>"
          "<td class=\"num\">{:.3f}</td><td class=\"num\">{}</td><td class=\"num{}\">{}</td><td class=\"num\">{}</td>"
          "<td class=\"num\">{}</td></tr>\n",
          r.position->index + 1, r.position->truth_heading_deg, r.position->truth_pitch_deg, r.position->truth_roll_deg,
          r.position->samples.size(), over ? " bad" : "", number_or_dash(r.error_deg),
          number_or_dash(r.peak_sample_deg, "{:.4f}"), number_or_dash(r.unit_error_deg));
    }
    b += "</table>\n<p class=\"meta\">Truth: encoder heading from its zero; errors are against encoder heading + the "
         "north offset. Positions steeper than the heading's pitch limit carry no error.</p>\n";
  }

  const double chart_limit = certificate ? certificate->limit_deg : run->max_heading_error_deg;
  b += before_after_section(verification, *run, chart_methods(store, calibration, certificates), chart_limit);
  b += field_planes_section(store.positions(run->id), calibration);

  std::vector<db::Certificate> replays;
  for (const auto& c : certificates)
    if (c.source == db::Source::replay) replays.push_back(c);
  if (!replays.empty()) {
    b += "<h2>Replays</h2>\n<table>\n<thead><tr><th>when</th><th>verdict</th><th class=\"num\">peak (deg)</th>"
         "<th class=\"num\">RMS (deg)</th><th>samples SHA-256</th><th>signature</th></tr></thead>\n";
    for (const auto& c : replays)
      b += fmt::format("<tr><td>{}</td><td class=\"{}\">{}</td><td class=\"num\">{:.4f}</td><td class=\"num\">{:.4f}</td>"
                       "<td><code>{}</code></td><td>{}</td></tr>\n",
                       html_escape(utc_text(c.created_utc_ms)), verdict_class(c), verdict_text(c), c.peak_error_deg,
                       c.rms_error_deg, html_escape(c.samples_sha256.substr(0, 16)) + "...", signer_html(c, false));
    b += "</table>\n";
  }

  const auto events = store.events(run->id);
  b += fmt::format("<h2>Events ({})</h2>\n", events.size());
  if (!events.empty()) {
    b += "<table class=\"events\">\n<thead><tr><th>time</th><th>level</th><th>kind</th><th>detail</th></tr></thead>\n";
    for (const auto& e : events)
      b += fmt::format("<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>\n", html_escape(utc_text(e.time_utc_ms)),
                       db::to_string(e.level), html_escape(e.kind), html_escape(e.detail));
    b += "</table>\n";
  }
  b += traceability_section(store, *run, certificate, store_name);
  b += signoff_block();
  return page("compass unit " + unit->serial + ": " + verdict_text(certificate), b,
              fmt::format("compass unit {}, run {}: {}", unit->serial, run->id, verdict_text(certificate)));
}

namespace {

/// Peak errors of the certified runs against the limit: bins limit/k wide, so that one edge lies
/// at the limit, up to the largest of 1.5 x the limit and the largest peak.
std::string histogram(const std::vector<double>& peaks, double limit_deg) {
  if (peaks.empty()) return {};
  return histogram_svg(peaks, limit_deg, "peak heading error (deg)", "runs", "peak-errors", 720, 220,
                       "histogram of peak heading errors");
}

/// Any non-negative quantity: about 20 bins of a round width from 0.
std::string value_histogram(const std::vector<double>& values, const std::string& label, const std::string& id) {
  return histogram_svg(values, std::nullopt, label, "runs", id, 360, 200);
}

/// A station's peak errors over time, the baseline mean and its -+3 sigma limits; points beyond a
/// limit in red.
std::string run_chart_svg(const RunChart& c) {
  std::vector<RunChartPoint> points;
  for (const auto& p : c.points)
    points.push_back({p.peak_error_deg, p.out_of_limits, fmt::format("{} {}: {:.4f} deg", utc_text(p.time_utc_ms), p.unit_serial,
                                                                     p.peak_error_deg)});
  std::string svg = rig::run_chart_svg(points, c.mean_deg, c.lower_limit_deg, c.upper_limit_deg,
                                       c.baseline > 0 ? std::optional<std::size_t>(static_cast<std::size_t>(c.baseline))
                                                      : std::nullopt,
                                       "station " + c.station_id);
  if (!c.points.empty())
    svg += fmt::format("<p class=\"meta\">runs from {} to {}</p>\n", html_escape(utc_text(c.points.front().time_utc_ms)),
                       html_escape(utc_text(c.points.back().time_utc_ms)));
  return svg;
}

std::string percent(const std::optional<double>& v) { return v ? fmt::format("{:.1f} %", 100.0 * *v) : "-"; }

std::string yield_table(const std::vector<YieldFigures>& groups, const std::string& what, const std::string& css,
                        const std::vector<RunChart>* charts) {
  std::string b = fmt::format("<table>\n<tr><th>{}</th><th class=\"num\">runs ended</th><th class=\"num\">certified</th>"
                              "<th class=\"num\">pass</th><th class=\"num\">of those marginal</th><th class=\"num\">fail</th>"
                              "<th class=\"num\">yield</th>"
                              "<th class=\"num\">first-pass yield</th><th class=\"num\">retests</th>{}</tr>\n",
                              html_escape(what), charts ? "<th class=\"num\">beyond control limits</th>" : "");
  for (const auto& g : groups) {
    std::string extra;
    if (charts) {
      for (const auto& c : *charts)
        if (c.station_id == g.key) extra = c.mean_deg ? fmt::format("{}", c.out_of_limits) : "- (baseline too short)";
      extra = "<td class=\"num\">" + (extra.empty() ? std::string("-") : extra) + "</td>";
    }
    b += fmt::format("<tr class=\"{}\" data-key=\"{}\"><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td>"
                     "<td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td>{}</tr>\n",
                     css, html_escape(g.key), html_escape(g.key), g.runs_ended, g.certified, g.passed, g.marginal, g.certified - g.passed,
                     percent(g.yield()), percent(g.first_pass_yield()), g.retests, extra);
  }
  return b + "</table>\n";
}

std::string unit_link(const std::string& serial) {
  static constexpr char kHex[] = "0123456789ABCDEF";
  std::string out;
  for (unsigned char c : serial) {
    if (std::isalnum(c) || c == '-' || c == '_' || c == '.') {
      out.push_back(static_cast<char>(c));
    } else {
      out += '%';
      out.push_back(kHex[c >> 4]);
      out.push_back(kHex[c & 0xF]);
    }
  }
  return out + ".html";
}

}  // namespace

std::string line_view_html(const db::LineData& data) {
  // Each unit's latest completed run (data.runs is in time order), else its latest run.
  std::map<std::string, const db::LineRun*> latest_completed, latest_any;
  for (const auto& r : data.runs) {
    latest_any[r.unit_serial] = &r;
    if (r.state == db::RunState::completed) latest_completed[r.unit_serial] = &r;
  }
  int pass = 0, marginal = 0, fail = 0, uncertified = 0, changed = 0, unchecked = 0, unsigned_count = 0;
  std::string rows;
  for (const auto& u : data.units) {
    const db::LineRun* run = nullptr;
    if (auto it = latest_completed.find(u.serial); it != latest_completed.end()) {
      run = it->second;
    } else if (auto jt = latest_any.find(u.serial); jt != latest_any.end()) {
      run = jt->second;
    }
    const std::optional<db::Certificate> cert = run ? run->certificate : std::nullopt;
    const std::optional<db::Calibration> cal = run ? run->calibration : std::nullopt;
    std::string evidence = "-";
    std::string signer = "-";
    if (cert) {
      signer = signer_html(*cert, false);
      if (!cert->signature) ++unsigned_count;
      if (!run->samples_match) {
        ++unchecked;
        evidence = "not checked";
      } else {
        if (!*run->samples_match) ++changed;
        evidence = *run->samples_match ? "<span class=\"ok\">matches</span>" : "<span class=\"bad\">CHANGED</span>";
      }
    }
    if (!cert) {
      ++uncertified;
    } else {
      ++(cert->verdict == db::Verdict::pass ? pass : fail);
      marginal += std::string_view(db::grade(*cert)) == "marginal";
    }
    rows += fmt::format(
        "<tr class=\"unit\"><td><a href=\"{}\">{}</a></td><td>{}</td><td>{}</td><td>{}</td><td class=\"num\">{}</td><td>{}</td><td>{}</td><td>{}</td>"
        "<td class=\"{}\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td>{}</td>"
        "<td>{}</td></tr>\n",
        html_escape(unit_link(u.serial)), html_escape(u.serial), html_escape(u.model), html_escape(u.firmware), run ? html_escape(run->station_id) : "-",
        run ? std::to_string(run->line_run_id ? run->line_run_id : run->run_id) : "-", run ? db::to_string(run->state) : "no run",
        run ? html_escape(utc_text(run->ended_utc_ms ? run->ended_utc_ms : run->started_utc_ms)) : "-", cal ? html_escape(cal->method) : "-",
        verdict_class(cert), verdict_text(cert), cert ? fmt::format("{:.4f}", cert->peak_error_deg) : "-",
        cert ? fmt::format("{:.4f}", cert->rms_error_deg) : "-", cert ? fmt::format("{:.3f}", cert->limit_deg) : "-", evidence,
        signer);
  }
  const LineFigures f = line_figures(data);
  const int certified = pass + fail;
  std::string b = "<h1>Line view</h1>\n";
  b += "<table>\n";
  b += row("run store", html_escape(data.source));
  b += row("stations", fmt::format("{}", f.stations.size()));
  b += row("units", fmt::format("{}", data.units.size()));
  b += row("pass", fmt::format("{}", pass));
  b += row("of those marginal (within the guard band, shipped)", fmt::format("{}", marginal));
  b += row("fail", fmt::format("{}", fail));
  b += row("not certified", fmt::format("{}", uncertified));
  b += row("yield (pass / certified)", certified > 0 ? fmt::format("{:.1f} %", 100.0 * pass / certified) : "-");
  b += row("runs ended", fmt::format("{}", f.line.runs_ended));
  b += row("certified runs", fmt::format("{}", f.line.certified));
  b += row("run yield (passed / certified runs)", percent(f.line.yield()));
  b += row("first-pass yield", percent(f.line.first_pass_yield()));
  b += row("retests", fmt::format("{}", f.line.retests));
  b += row("certificates whose samples changed", changed > 0 ? fmt::format("<span class=\"bad\">{}</span>", changed) : "0");
  b += row("unsigned certificates", unsigned_count > 0 ? fmt::format("<span class=\"bad\">{}</span>", unsigned_count) : "0");
  if (unchecked > 0)
    b += row("certificates not checked against their samples here", fmt::format("{} (compass-rig verify checks them)", unchecked));
  b += "</table>\n";
  b += "<h2>Stations</h2>\n" + yield_table(f.stations, "station", "station", &f.charts);
  b += "<h2>Days (UTC, by the run's end)</h2>\n" + yield_table(f.days, "day", "day", nullptr);
  const auto& d = f.distributions;
  if (!d.peak_error_deg.empty()) b += "<h2>Peak heading errors</h2>\n" + histogram(d.peak_error_deg, d.largest_limit_deg);
  b += "<h2>Distributions (certified runs)</h2>\n<div>\n";
  b += value_histogram(d.hard_iron_uT, "hard-iron offset |b| (uT)", "hard-iron");
  b += value_histogram(d.misalignment_deg, "misalignment angle (deg)", "misalignment");
  b += value_histogram(d.mag_residual_rms, "magnetometer fit residual RMS", "residuals");
  b += "</div>\n";
  b += fmt::format("<h2>Run charts</h2>\n<p class=\"meta\">Peak heading error of each certified run of a station in time order. "
                   "Solid: the mean of the station's first {} certified runs (the baseline, left of the grey line); dashed: "
                   "mean -+ 3 standard deviations of the baseline; red points lie beyond them.</p>\n",
                   kBaselineRuns);
  for (const auto& c : f.charts) {
    b += fmt::format("<h3>{}</h3>\n", html_escape(c.station_id));
    if (c.mean_deg)
      b += fmt::format("<p class=\"meta\">baseline {} runs: mean {:.4f} deg, sigma {:.4f} deg, limits {:.4f} .. {:.4f} deg; "
                       "{} of {} runs beyond the limits</p>\n",
                       c.baseline, *c.mean_deg, *c.sigma_deg, *c.lower_limit_deg, *c.upper_limit_deg, c.out_of_limits,
                       c.points.size());
    else
      b += fmt::format("<p class=\"meta\">{} certified run(s): control limits need {}</p>\n", c.points.size(), kMinBaselineRuns);
    b += run_chart_svg(c);
  }
  b += "<h2>Units</h2>\n<table>\n<tr><th>serial</th><th>model</th><th>firmware</th><th>station</th><th class=\"num\">run</th><th>state</th>"
       "<th>ended</th><th>method</th><th>verdict</th><th class=\"num\">peak (deg)</th><th class=\"num\">RMS (deg)</th>"
       "<th class=\"num\">limit (deg)</th><th>samples</th><th>signed by</th></tr>\n";
  b += rows;
  b += "</table>\n<p class=\"meta\">Each unit's latest completed run (else its latest run) and that run's own "
       "certificate. A serial links to <code>SERIAL.html</code> beside this page: <code>compass-rig report --unit SERIAL "
       "--output SERIAL.html</code> (with the same <code>--db</code> or <code>--pg</code>) writes it.</p>\n";
  return page("compass-rig line view", b, "compass-rig line view: " + data.source);
}

std::string line_view_html(const db::RunStore& store, const std::string& store_name) {
  return line_view_html(db::read_line_data(store, store_name, true));
}

}  // namespace compass::rig
