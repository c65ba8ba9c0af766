// Sections of the unit's certificate report: see report_sections.hpp.
#include "report_sections.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <ctime>
#include <filesystem>
#include <set>

#include <Eigen/Core>
#include <fmt/format.h>
#include <toml++/toml.h>

#include "compass/calib/heading.hpp"
#include "compass/rig/station_config.hpp"
#include "records.hpp"
#include "report_charts.hpp"

namespace compass::rig {

std::string utc_text(std::optional<std::int64_t> ms) {
  if (!ms || *ms <= 0) return "-";
  const std::time_t t = static_cast<std::time_t>(*ms / 1000);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%d %H:%M:%S UTC", &tm);
  return buf;
}

namespace {

std::string signed_deg(long v) { return fmt::format("{}{} deg", v > 0 ? "+" : "", v); }

/// SERIAL-runN.html: the name the station gives a run's report in [store] report_dir.
std::string run_report_link(const std::string& serial, db::RunId run) {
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
  return fmt::format("{}-run{}.html", out, run);
}

std::string row(const std::string& key, const std::string& value_html) {
  return fmt::format("<tr><th>{}</th><td>{}</td></tr>\n", html_escape(key), value_html);
}

}  // namespace

std::vector<Sweep> sweeps_of(const std::vector<db::Position>& positions) {
  std::vector<Sweep> sweeps;
  for (const auto& p : positions) {
    const long pitch = std::lround(p.truth_pitch_deg), roll = std::lround(p.truth_roll_deg);
    auto it = std::find_if(sweeps.begin(), sweeps.end(), [&](const Sweep& s) { return s.pitch_deg == pitch && s.roll_deg == roll; });
    if (it == sweeps.end()) {
      Sweep s;
      s.pitch_deg = pitch;
      s.roll_deg = roll;
      if (pitch == 0 && roll == 0) s.name = "level";
      else if (roll == 0) s.name = "pitch " + signed_deg(pitch);
      else if (pitch == 0) s.name = "roll " + signed_deg(roll);
      else s.name = "pitch " + signed_deg(pitch) + ", roll " + signed_deg(roll);
      sweeps.push_back(std::move(s));
      it = sweeps.end() - 1;
    }
    it->positions.push_back(&p);
  }
  return sweeps;
}

std::vector<ChartMethod> chart_methods(const db::RunStore& store, const std::optional<db::Calibration>& calibration,
                                       const std::vector<db::Certificate>& certificates) {
  std::vector<ChartMethod> methods;
  methods.push_back({"uncalibrated (raw readings)", std::nullopt});
  std::set<db::CalibrationId> shown;
  if (calibration) {
    methods.push_back({"calibration: " + calibration->method + " (the certificate's)", calibration});
    shown.insert(calibration->id);
  }
  int replay = 0;
  for (const auto& c : certificates) {
    if (c.source != db::Source::replay) continue;
    ++replay;
    if (!shown.insert(c.calibration_id).second) continue;
    if (auto cal = store.calibration(c.calibration_id))
      methods.push_back({fmt::format("replay {}: {} ({})", replay, cal->method, utc_text(c.created_utc_ms)), cal});
  }
  return methods;
}

std::string before_after_section(const std::vector<db::Position>& verification, const db::Run& run,
                                 const std::vector<ChartMethod>& methods, double limit_deg) {
  std::string b = "<h2 id=\"before-and-after\">Before and after</h2>\n";
  const auto sweeps = sweeps_of(verification);
  if (sweeps.empty()) return b + "<p>No verification position was recorded.</p>\n";
  b += fmt::format("<p class=\"meta lead\">Heading error against encoder truth (+ the north offset) at every verification "
                   "position: one chart per ring of the verification schedule ({}) and per calibration ({}). A dot is the "
                   "mean over the position's samples, the band behind it runs from its smallest to its largest single-sample "
                   "error; red: beyond the {:.3g} deg limit (the mean or any sample).</p>\n",
                   sweeps.size(), methods.size(), limit_deg);
  for (const auto& m : methods) {
    const calib::Calibration cal = m.calibration ? from_db(*m.calibration) : calib::Calibration{};
    b += fmt::format("<h3>{}</h3>\n<div class=\"charts\">\n", html_escape(m.label));
    for (const auto& s : sweeps) {
      std::vector<ErrorPoint> points;
      for (const db::Position* p : s.positions) {
        const std::vector<db::Position> one{*p};
        const auto samples = to_calib_samples(one, run.north_offset_deg);
        const auto errors = calib::heading_errors_deg(cal.mag, cal.accel, samples, 0.0);
        ErrorPoint e;
        e.position = p->index + 1;
        e.heading_deg = p->truth_heading_deg;
        double sum = 0.0;
        for (const auto& err : errors) {
          if (!err) continue;
          if (e.samples == 0) e.min_error_deg = e.max_error_deg = *err;
          e.min_error_deg = std::min(e.min_error_deg, *err);
          e.max_error_deg = std::max(e.max_error_deg, *err);
          sum += *err;
          ++e.samples;
        }
        if (e.samples == 0) continue;  // steeper than the heading's pitch limit
        e.mean_error_deg = sum / static_cast<double>(e.samples);
        points.push_back(e);
      }
      b += heading_error_svg(points, limit_deg, s.name + ": " + m.label, "sweep");
    }
    b += "</div>\n";
  }
  return b;
}

std::string field_planes_section(const std::vector<db::Position>& positions,
                                 const std::optional<db::Calibration>& calibration) {
  std::string b = "<h2 id=\"ellipse-to-circle\">Ellipse to circle</h2>\n";
  std::vector<Eigen::Vector3d> raw, cal;
  std::size_t total = 0;
  for (const auto& p : positions) total += p.samples.size();
  if (total == 0) return b + "<p>No sample was recorded.</p>\n";
  // At most about 1500 dots per series: every k-th sample, in stored order.
  const std::size_t every = std::max<std::size_t>(1, (total + 1499) / 1500);
  const calib::Calibration c = calibration ? from_db(*calibration) : calib::Calibration{};
  std::size_t i = 0;
  double magnitude_sum = 0.0;
  std::size_t magnitude_count = 0;
  for (const auto& p : positions)
    for (const auto& s : p.samples) {
      const Eigen::Vector3d m(s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2]);
      if (!m.allFinite()) continue;
      if (calibration) {
        const Eigen::Vector3d mc = calib::apply(c.mag, m);
        magnitude_sum += mc.norm();
        ++magnitude_count;
        if (i % every == 0) cal.push_back(mc);
      }
      if (i % every == 0) raw.push_back(m);
      ++i;
    }
  const std::optional<double> radius =
      magnitude_count > 0 ? std::optional<double>(magnitude_sum / static_cast<double>(magnitude_count)) : std::nullopt;
  b += fmt::format("<p class=\"meta lead\">The magnetometer readings of every position, calibration and verification ({} samples{}) on the three "
                   "body-frame planes, in uT: raw (an offset, tilted ellipse) and calibrated{} (centred on the origin; on a "
                   "sphere of the field's magnitude, dashed: {}).</p>\n<div class=\"charts\">\n",
                   total, every > 1 ? fmt::format(", every {}th shown", every) : "",
                   calibration ? " with the " + html_escape(calibration->method) + " calibration" : " (no calibration stored)",
                   radius ? fmt::format("{:.2f} uT", *radius) : "-");
  const char* axis_names[] = {"x", "y", "z"};
  for (const auto& [u, v] : {std::pair{0, 1}, std::pair{0, 2}, std::pair{1, 2}}) {
    std::vector<PlaneSeries> series;
    PlaneSeries r{"raw", "#8c959f", {}};
    for (const auto& m : raw) r.points.emplace_back(m[u], m[v]);
    series.push_back(std::move(r));
    if (calibration) {
      PlaneSeries k{"calibrated", "#0969da", {}};
      for (const auto& m : cal) k.points.emplace_back(m[u], m[v]);
      series.push_back(std::move(k));
    }
    const std::string plane = std::string(axis_names[u]) + axis_names[v];
    b += plane_svg(series, fmt::format("m_{} (uT)", axis_names[u]), fmt::format("m_{} (uT)", axis_names[v]), radius,
                   plane + " plane");
  }
  return b + "</div>\n";
}

namespace {

/// One device's link as the run's configuration recorded it.
std::string link_text(const toml::node_view<const toml::node>& section, const ModbusLinkConfig& defaults) {
  const std::string transport = section["transport"].value_or(defaults.transport);
  const int unit_id = section["unit_id"].value_or(defaults.unit_id);
  if (transport == "rtu")
    return fmt::format("Modbus RTU on {} at {} baud, unit id {}", section["device"].value_or(defaults.device),
                       section["baud"].value_or(defaults.baud), unit_id);
  return fmt::format("Modbus TCP at {}:{}, unit id {}", section["host"].value_or(defaults.host),
                     section["port"].value_or(defaults.port), unit_id);
}

}  // namespace

std::string traceability_section(const db::RunStore& store, const db::Run& run, const std::optional<db::Certificate>& certificate,
                                 const std::string& store_name) {
  std::string b = "<h2 id=\"traceability\">Traceability</h2>\n";
  // Retest history: every run of this serial in the store.
  const auto runs = store.runs(run.unit_serial);
  b += fmt::format("<h3>Retest history ({} run{})</h3>\n", runs.size(), runs.size() == 1 ? "" : "s");
  b += "<table class=\"history\">\n<thead><tr><th class=\"num\">run</th><th>state</th><th>verdict</th><th class=\"num\">peak (deg)</th>"
       "<th>station</th><th>started</th><th>ended</th><th>report</th></tr></thead>\n";
  for (const auto& r : runs) {
    const auto c = store.run_certificate(r.id);
    const std::string grade = c ? db::grade(*c) : "none";
    const std::string verdict = !c ? "NOT CERTIFIED" : grade == "marginal" ? "MARGINAL" : grade == "pass" ? "PASS" : "FAIL";
    const std::string link = run_report_link(r.unit_serial, r.id);
    b += fmt::format("<tr class=\"history-run{}\" data-run=\"{}\"><td class=\"num\">{}</td><td>{}</td><td class=\"{}\">{}</td>"
                     "<td class=\"num\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>\n",
                     r.id == run.id ? " this" : "", r.id, r.id, db::to_string(r.state), grade, verdict,
                     c ? fmt::format("{:.4f}", c->peak_error_deg) : "-", html_escape(r.station_id), utc_text(r.started_utc_ms),
                     utc_text(r.ended_utc_ms),
                     r.id == run.id ? "this report" : fmt::format("<a href=\"{0}\">{0}</a>", html_escape(link)));
  }
  b += fmt::format("</table>\n<p class=\"meta\">A run's report is <code>SERIAL-runN.html</code> in the station's [store] "
                   "report_dir, or <code>compass-rig report --db STORE --unit {} --run N --output {}</code>.</p>\n",
                   html_escape(run.unit_serial), html_escape(run_report_link(run.unit_serial, run.id)));

  // Equipment, from the configuration text recorded with the run (its SHA-256 is shown below).
  b += "<h3>Equipment of this run</h3>\n<table class=\"equipment\">\n";
  const StationConfig defaults = default_station_config();
  toml::table config;
  bool parsed = false;
  try {
    config = toml::parse(run.config_text);
    parsed = true;
  } catch (const toml::parse_error&) {
  }
  const auto station = store.station(run.station_id);
  b += row("station", html_escape(run.station_id) +
                          (station && !station->description.empty() ? " (" + html_escape(station->description) + ")" : ""));
  if (parsed) {
    const auto cfg = toml::node_view<const toml::node>(config);
    b += row("turntable", html_escape(link_text(cfg["turntable"], defaults.turntable.link)));
    b += row("encoder", html_escape(link_text(cfg["encoder"], defaults.encoder.link)) +
                            fmt::format(", {} counts per revolution",
                                        cfg["encoder"]["counts_per_rev"].value_or<std::int64_t>(defaults.encoder.counts_per_rev)));
    b += row("compass port", "<code>" + html_escape(cfg["compass"]["port"].value_or(defaults.compass.port)) +
                                 "</code>" + fmt::format(" at {} baud", cfg["compass"]["baud"].value_or(defaults.compass.baud)));
  } else {
    b += row("turntable, encoder, compass port", "not recorded: the run's configuration text does not parse");
  }
  if (const auto unit = store.unit(run.unit_serial))
    b += row("unit under test", fmt::format("{}, model {}, firmware {} (as the unit identified itself)",
                                            html_escape(unit->serial), html_escape(unit->model), html_escape(unit->firmware)));
  b += row("configuration SHA-256", "<code>" + html_escape(run.config_sha256) + "</code>");
  b += "</table>\n<p class=\"meta\">The turntable and encoder are named by the link the run reached them on (their Modbus "
       "register map carries no serial number); keys the recorded configuration leaves out read as their defaults.</p>\n";

  b += "<h3>Signature and store</h3>\n<table class=\"signature\">\n";
  if (certificate && certificate->signature) {
    b += row("signed", "yes: Ed25519 by the station key");
    b += row("key fingerprint", "<code>" + html_escape(certificate->key_fingerprint.value_or("?")) + "</code>");
  } else if (certificate) {
    b += row("signed", "<span class=\"bad\">no</span>: unsigned certificate");
  } else {
    b += row("signed", "- (no certificate)");
  }
  std::string path = store_name;
  if (store.path() != ":memory:") {
    std::error_code ec;
    const auto absolute = std::filesystem::absolute(store.path(), ec);
    if (!ec) path = absolute.lexically_normal().string();
  }
  b += row("run store (absolute path)", "<code>" + html_escape(path) + "</code>");
  b += row("store identity", "<code>" + html_escape(store.store_id()) + "</code>");
  return b + "</table>\n";
}

const char* const kPrintStyle = R"css(
.charts { display: flex; flex-wrap: wrap; gap: 0.5em; }
svg.chart { max-width: 100%; height: auto; }
.signoff td { min-width: 16em; height: 2.2em; }
.events td:first-child { white-space: nowrap; } .events td:last-child { overflow-wrap: anywhere; }
@media print {
  body { margin: 0; max-width: none; font-size: 10pt; }
  * { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
  thead { display: table-header-group; }
  tr, svg, .signoff { break-inside: avoid; page-break-inside: avoid; }
  h1, h2, h3, h4 { break-after: avoid; page-break-after: avoid; }
  h2 + p, h3 + p { break-before: avoid; }
  p.lead { break-after: avoid; page-break-after: avoid; }
  a { color: inherit; text-decoration: none; }
}
)css";

std::string page_rule(const std::string& header) {
  // A CSS string: quotes and backslashes escaped, '<' as an escape so no "</style>" can end the sheet.
  std::string text;
  for (const char c : header) {
    if (c == '"' || c == '\\') text += '\\', text += c;
    else if (c == '<') text += "\\3c ";
    else if (static_cast<unsigned char>(c) < 0x20) text += ' ';
    else text += c;
  }
  return fmt::format("@page {{ size: A4; margin: 16mm 12mm;\n"
                     "  @top-left {{ content: \"{}\"; font: 9pt sans-serif; color: #555; }}\n"
                     "  @bottom-right {{ content: \"page \" counter(page) \" of \" counter(pages); font: 9pt sans-serif; "
                     "color: #555; }} }}\n",
                     text);
}

std::string signoff_block() {
  return "<h2>Review</h2>\n<table class=\"signoff\">\n<thead><tr><th>reviewed by (name)</th><th>signature</th><th>date</th>"
         "</tr></thead>\n<tr><td></td><td></td><td></td></tr>\n</table>\n";
}

}  // namespace compass::rig
