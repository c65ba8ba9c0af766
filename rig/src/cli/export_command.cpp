// `compass-rig export`: a recorded run out of the run store, in three forms.
//
//   csv      the calibration-phase samples in the samples CSV contract (heading_deg relative to
//            magnetic north: encoder heading + the run's north offset), lossless numbers, so
//            anyone can re-fit the run with `compass-rig calibrate`;
//   json     the run's own certificate and the calibration it rests on (Calibration JSON
//            contract inside "calibration"), with unit and run provenance and, for a signed
//            certificate, its payload verbatim, signature (base64) and key fingerprint;
//   c-header the coefficients as static const double arrays for firmware.
//
// The store is opened read-only. Output goes to stdout or, atomically, to --output FILE.
#include <array>
#include <cctype>
#include <cstdio>
#include <iostream>
#include <optional>
#include <string>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "calibration_io.hpp"
#include "cli/commands.hpp"
#include "compass/calib/attitude.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "compass/rig/version.hpp"
#include "records.hpp"

namespace compass::rig::cli {

namespace {

struct ExportOptions {
  std::string db;
  std::string unit;
  std::optional<std::int64_t> run;
  std::int64_t run_id = 0;
  std::string format;
  std::string output;
};

db::Run select_run(const db::RunStore& store, const ExportOptions& o) {
  if (!store.unit(o.unit)) throw UsageError(fmt::format("unit '{}' is not in {}", o.unit, o.db));
  if (o.run) {
    const auto run = store.run(*o.run);
    if (!run || run->unit_serial != o.unit)
      throw UsageError(fmt::format("run {} of unit '{}' is not in {}", *o.run, o.unit, o.db));
    return *run;
  }
  const auto run = store.latest_run(o.unit, db::RunState::completed);
  if (!run)
    throw UsageError(fmt::format("unit '{}' has no completed run in {} (choose one with --run ID)", o.unit, o.db));
  return *run;
}

std::string csv_of(const db::RunStore& store, const db::Run& run) {
  const auto positions = store.positions(run.id, db::Phase::calibration);
  if (positions.empty())
    throw UsageError(fmt::format("run {} of unit '{}' has no calibration samples", run.id, run.unit_serial));
  std::string out = "heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az\n";
  for (const auto& p : positions) {
    const double heading = calib::wrap_deg_360(p.truth_heading_deg + run.north_offset_deg);
    for (const auto& s : p.samples) {
      // fmt's default for double is the shortest representation that reads back exactly.
      out += fmt::format("{},{},{},{},{},{},{},{},{}\n", heading, p.truth_pitch_deg, p.truth_roll_deg,
                         s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2], s.accel_raw_mps2[0],
                         s.accel_raw_mps2[1], s.accel_raw_mps2[2]);
    }
  }
  return out;
}

/// The run's own certificate (a replay never stands in for it) and the calibration it rests on;
/// without a certificate, the run's own calibration.
struct Issued {
  std::optional<db::Certificate> certificate;
  db::Calibration calibration;
};

Issued issued_of(const db::RunStore& store, const db::Run& run) {
  Issued out;
  out.certificate = store.run_certificate(run.id);
  if (out.certificate) {
    out.calibration = store.calibration(out.certificate->calibration_id).value();
    return out;
  }
  auto own = store.run_calibration(run.id);
  if (!own) throw UsageError(fmt::format("run {} of unit '{}' has no calibration yet", run.id, run.unit_serial));
  out.calibration = *own;
  return out;
}

nlohmann::json parse_or_text(const std::string& text) {
  auto j = nlohmann::json::parse(text, nullptr, false);
  return j.is_discarded() ? nlohmann::json(text) : j;
}

std::string json_of(const db::RunStore& store, const db::Run& run) {
  const Issued issued = issued_of(store, run);
  const db::Calibration& c = issued.calibration;
  const auto unit = store.unit(run.unit_serial).value();
  nlohmann::json cal = coefficients_json(c);
  cal.update({{"quality", parse_or_text(c.quality_json)},
              {"fit_status", c.fit_status},
              {"id", c.id},
              {"source", db::to_string(c.source)},
              {"created_utc_ms", c.created_utc_ms}});
  if (c.lambda) cal["lambda"] = *c.lambda;
  nlohmann::json cert = nullptr;
  if (const auto& t = issued.certificate) {
    cert = {{"id", t->id},
            {"verdict", db::to_string(t->verdict)},
            {"limit_deg", t->limit_deg},
            {"peak_error_deg", t->peak_error_deg},
            {"rms_error_deg", t->rms_error_deg},
            {"mean_error_deg", t->mean_error_deg},
            {"samples_sha256", t->samples_sha256},
            {"calibration_id", t->calibration_id},
            {"source", db::to_string(t->source)},
            {"created_utc_ms", t->created_utc_ms},
            {"detail", parse_or_text(t->detail_json)},
            // What a customer checks with any Ed25519 implementation (docs/certificates.md): the
            // signed bytes verbatim, the signature in base64 and the key's fingerprint.
            {"signing", t->signature ? "ed25519" : "unsigned"},
            {"payload", t->signature && t->payload ? nlohmann::json(*t->payload) : nlohmann::json(nullptr)},
            {"signature", t->signature ? nlohmann::json(db::base64_encode(*t->signature)) : nlohmann::json(nullptr)},
            {"key_fingerprint", t->signature && t->key_fingerprint ? nlohmann::json(*t->key_fingerprint)
                                                                   : nlohmann::json(nullptr)}};
  }
  nlohmann::json doc{
      {"unit", {{"serial", unit.serial}, {"model", unit.model}, {"firmware", unit.firmware}}},
      {"run",
       {{"id", run.id},
        {"station", run.station_id},
        {"state", db::to_string(run.state)},
        {"started_utc_ms", run.started_utc_ms},
        {"ended_utc_ms", run.ended_utc_ms ? nlohmann::json(*run.ended_utc_ms) : nlohmann::json(nullptr)},
        {"software_version", run.software_version},
        {"git_revision", run.git_revision},
        {"config_sha256", run.config_sha256},
        {"operator", run.operator_name},
        {"north_offset_deg", run.north_offset_deg},
        {"max_heading_error_deg", run.max_heading_error_deg}}},
      {"calibration", cal},
      {"certificate", cert}};
  // Stored text is not guaranteed UTF-8 (a unit reports what it likes, a store can be edited):
  // invalid bytes become U+FFFD rather than failing the export.
  return doc.dump(2, ' ', false, nlohmann::json::error_handler_t::replace) + "\n";
}

std::string identifier_of(const std::string& serial) {
  std::string id = "COMPASS_CAL_";
  for (char ch : serial) id.push_back(std::isalnum(static_cast<unsigned char>(ch)) ? static_cast<char>(std::toupper(static_cast<unsigned char>(ch))) : '_');
  return id + "_H";
}

std::string comment_safe(std::string text) {
  for (std::size_t p = text.find("*/"); p != std::string::npos; p = text.find("*/")) text.replace(p, 2, "* /");
  for (char& ch : text)
    if (ch == '\n' || ch == '\r') ch = ' ';
  return text;
}

std::string c_header_of(const db::RunStore& store, const db::Run& run) {
  const Issued issued = issued_of(store, run);
  const db::Calibration& c = issued.calibration;
  const auto unit = store.unit(run.unit_serial).value();
  const std::string guard = identifier_of(unit.serial);
  auto num = [](double v) { return fmt::format("{:.17g}", v); };
  auto matrix = [&](const std::array<double, 9>& m) {
    return fmt::format("{{\n    {{{}, {}, {}}},\n    {{{}, {}, {}}},\n    {{{}, {}, {}}}}}", num(m[0]), num(m[1]),
                       num(m[2]), num(m[3]), num(m[4]), num(m[5]), num(m[6]), num(m[7]), num(m[8]));
  };
  auto vector = [&](const std::array<double, 3>& v) {
    return fmt::format("{{{}, {}, {}}}", num(v[0]), num(v[1]), num(v[2]));
  };
  std::string verdict = "no certificate";
  if (const auto& t = issued.certificate)
    verdict = fmt::format("certificate {}: {} (peak heading error {:.3f} deg, limit {:.3f} deg)", t->id,
                          db::to_string(t->verdict) == std::string("pass") ? "PASS" : "FAIL", t->peak_error_deg,
                          t->limit_deg);
  std::string out;
  out += "/*\n";
  out += fmt::format(" * Calibration of compass unit {} (model {}, firmware {}).\n", comment_safe(unit.serial),
                     comment_safe(unit.model), comment_safe(unit.firmware));
  out += fmt::format(" * Run {} at station {}, method {}, calibration {} ({}); {}.\n", run.id,
                     comment_safe(run.station_id), comment_safe(c.method), c.id, db::to_string(c.source), verdict);
  if (const auto& t = issued.certificate) {
    out += t->signature ? fmt::format(" * Certificate signed (Ed25519) by station key {};\n"
                                      " * its payload and signature: compass-rig export --format json.\n",
                                      comment_safe(t->key_fingerprint.value_or("?")))
                        : std::string(" * Certificate UNSIGNED: no station key signed it.\n");
  }
  out += fmt::format(" * Exported by compass-rig {} ({}).\n", kVersion, git_revision());
  out += " *\n";
  out += " * m_cal = MAG_MATRIX * (m_raw - MAG_OFFSET_UT)       (uT, body frame FRD, row-major)\n";
  out += " * a_cal = ACCEL_MATRIX * (a_raw - ACCEL_OFFSET_MPS2) (m/s^2)\n";
  out += " */\n";
  out += "#ifndef " + guard + "\n#define " + guard + "\n\n";
  out += "static const double compass_mag_matrix[3][3] = " + matrix(c.mag_matrix) + ";\n";
  out += "static const double compass_mag_offset_uT[3] = " + vector(c.mag_offset_uT) + ";\n";
  out += "static const double compass_accel_matrix[3][3] = " + matrix(c.accel_matrix) + ";\n";
  out += "static const double compass_accel_offset_mps2[3] = " + vector(c.accel_offset_mps2) + ";\n";
  out += "\n#endif /* " + guard + " */\n";
  return out;
}

void run_export(const ExportOptions& o) {
  if (o.format != "csv" && o.format != "json" && o.format != "c-header")
    throw UsageError(fmt::format("unknown export format '{}' (csv, json, c-header)", o.format));
  const auto store = db::RunStore::open_read_only(o.db);
  const db::Run run = select_run(store, o);
  const std::string text =
      o.format == "csv" ? csv_of(store, run) : o.format == "json" ? json_of(store, run) : c_header_of(store, run);
  if (o.output.empty() || o.output == "-") {
    std::cout << text;
    finish_stdout();
  } else {
    write_file_atomically(o.output, text);
  }
}

}  // namespace

void add_export_command(CLI::App& app, int& exit_code) {
  auto opts = std::make_shared<ExportOptions>();
  auto* sub = app.add_subcommand(
      "export", "Export a recorded run: calibration samples (csv), certificate and coefficients (json), or a C header");
  sub->add_option("--db", opts->db, "Run store (SQLite file)")->required();
  sub->add_option("--unit", opts->unit, "Serial number of the unit")->required();
  auto* run_opt = sub->add_option("--run", opts->run_id, "Run id (default: the unit's latest completed run)");
  sub->add_option("--format", opts->format, "csv | json | c-header")
      ->required()
      ->check(CLI::IsMember({"csv", "json", "c-header"}));
  sub->add_option("--output,-o", opts->output, "Output file, written atomically (default: stdout)");
  sub->callback([opts, run_opt, &exit_code] {
    if (run_opt->count() > 0) opts->run = opts->run_id;
    run_export(*opts);
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
