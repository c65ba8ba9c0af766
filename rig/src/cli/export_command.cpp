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
// With --units all (or --from/--to) instead of --unit: the certified units table for a MES, one
// row per unit (its latest certified run) with the certificate, coefficients and signature, in
// a versioned CSV (docs/line-store.md, "Export for a MES"), from a station store or the whole
// line (--pg). A unit of the line store (--pg --unit) is read into an in-memory store and
// exported by the same code as a station's.
//
// The store is opened read-only. Output goes to stdout or, atomically, to --output FILE.
#include <array>
#include <cctype>
#include <ctime>
#include <limits>
#include <map>
#include <tuple>
#include <cstdio>
#include <iostream>
#include <optional>
#include <string>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "calibration_io.hpp"
#include "cli/commands.hpp"
#include "compass/calib/attitude.hpp"
#include "compass/db/pg/line_store.hpp"
#include "compass/db/run_record.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "compass/rig/version.hpp"
#include "line_figures.hpp"
#include "records.hpp"

namespace compass::rig::cli {

namespace {

struct ExportOptions {
  std::string db;
  std::string pg;
  std::string units;     ///< "all": the certified units table
  std::string from, to;  ///< YYYY-MM-DD (UTC), inclusive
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

// ---- the certified units table (MES) ----

/// Version of the certified units CSV: its first column, in every row. A new version may add
/// columns at the end; existing ones keep their name, place and meaning.
constexpr int kUnitsCsvVersion = 1;

std::string csv_field(std::string_view text) {
  if (text.find_first_of(",\"\r\n") == std::string_view::npos) return std::string(text);
  std::string out = "\"";
  for (char c : text) {
    if (c == '"') out += '"';
    out += c;
  }
  return out + "\"";
}

std::string iso_utc(std::optional<std::int64_t> ms) {
  if (!ms) return "";
  const std::time_t t = static_cast<std::time_t>(*ms / 1000);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%S", &tm);
  return fmt::format("{}.{:03d}Z", buf, static_cast<int>(((*ms % 1000) + 1000) % 1000));
}

std::string hex_of(std::string_view bytes) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out;
  for (unsigned char c : bytes) {
    out.push_back(kHex[c >> 4]);
    out.push_back(kHex[c & 0xF]);
  }
  return out;
}

/// Midnight UTC of YYYY-MM-DD, in ms; UsageError otherwise.
std::int64_t day_start_utc_ms(const std::string& day, const char* option) {
  std::tm tm{};
  const char* end = ::strptime(day.c_str(), "%Y-%m-%d", &tm);
  if (end == nullptr || *end != '\0' || day.size() != 10)
    throw UsageError(fmt::format("{} {}: not a date (YYYY-MM-DD, UTC)", option, day));
  return static_cast<std::int64_t>(::timegm(&tm)) * 1000;
}

std::string units_csv(const db::LineData& data, const ExportOptions& o) {
  // [from, to): the whole of both days; plain bounds (g++ 12 warns about optionals here).
  const std::int64_t from = o.from.empty() ? std::numeric_limits<std::int64_t>::min() : day_start_utc_ms(o.from, "--from");
  const std::int64_t to =
      o.to.empty() ? std::numeric_limits<std::int64_t>::max() : day_start_utc_ms(o.to, "--to") + 86'400'000;
  if (from >= to) throw UsageError(fmt::format("--from {} is after --to {}", o.from, o.to));
  // Each unit's latest certified run (by its end) within the range.
  std::map<std::string, const db::LineRun*> chosen;
  for (const auto& r : data.runs) {
    if (!is_certified(r)) continue;
    const std::int64_t t = run_time_utc_ms(r);
    if (t < from || t >= to) continue;
    auto& c = chosen[r.unit_serial];
    if (c == nullptr || std::tuple(run_time_utc_ms(*c), c->store_id, c->run_id) < std::tuple(t, r.store_id, r.run_id)) c = &r;
  }
  std::map<std::string, const db::Unit*> units;
  for (const auto& u : data.units) units[u.serial] = &u;
  std::string out = "format_version,serial,model,firmware,station_id,store_id,run_id,line_run_id,run_started_utc,run_ended_utc,"
                    "certificate_id,verdict,limit_deg,peak_error_deg,rms_error_deg,mean_error_deg,samples_sha256,certified_utc,"
                    "calibration_id,method,fit_status";
  for (const char* sensor : {"mag", "accel"}) {
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k) out += fmt::format(",{}_m{}{}", sensor, r, k);
    for (const char* axis : {"x", "y", "z"}) out += fmt::format(",{}_offset_{}_{}", sensor, axis, sensor[0] == 'm' ? "uT" : "mps2");
  }
  out += ",key_fingerprint,signature_hex,payload_base64\n";
  for (const auto& [serial, r] : chosen) {
    const db::Certificate& c = *r->certificate;
    const db::Unit* u = units.count(serial) ? units[serial] : nullptr;
    out += fmt::format("{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}", kUnitsCsvVersion, csv_field(serial),
                       csv_field(u ? u->model : ""), csv_field(u ? u->firmware : ""), csv_field(r->station_id), r->store_id,
                       r->run_id, r->line_run_id ? std::to_string(r->line_run_id) : "", iso_utc(r->started_utc_ms),
                       iso_utc(r->ended_utc_ms), c.id, db::to_string(c.verdict), c.limit_deg, c.peak_error_deg,
                       c.rms_error_deg, c.mean_error_deg, c.samples_sha256, iso_utc(c.created_utc_ms));
    if (r->calibration) {
      const auto& k = *r->calibration;
      out += fmt::format(",{},{},{}", k.id, csv_field(k.method), csv_field(k.fit_status));
      for (double v : k.mag_matrix) out += fmt::format(",{}", v);
      for (double v : k.mag_offset_uT) out += fmt::format(",{}", v);
      for (double v : k.accel_matrix) out += fmt::format(",{}", v);
      for (double v : k.accel_offset_mps2) out += fmt::format(",{}", v);
    } else {
      out += std::string(3 + 24, ',');
    }
    out += fmt::format(",{},{},{}\n", csv_field(c.key_fingerprint.value_or("")), c.signature ? hex_of(*c.signature) : "",
                       c.signature && c.payload ? db::base64_encode(*c.payload) : "");
  }
  return out;
}

void run_export(const ExportOptions& o) {
  if (o.format != "csv" && o.format != "json" && o.format != "c-header")
    throw UsageError(fmt::format("unknown export format '{}' (csv, json, c-header)", o.format));
  if (o.db.empty() == o.pg.empty()) throw UsageError("give the store: --db FILE or --pg CONNINFO");
  const bool table = !o.units.empty() || !o.from.empty() || !o.to.empty();
  if (table == !o.unit.empty()) throw UsageError("give --unit SERIAL, or --units all (or --from/--to) for every certified unit");
  if (!o.units.empty() && o.units != "all") throw UsageError(fmt::format("--units {}: only 'all' is known", o.units));
  if (table && o.format != "csv") throw UsageError("the certified units table is exported as csv only");
  if (table && o.run) throw UsageError("--run goes with --unit");
  std::string text;
  if (table) {
    if (!o.pg.empty()) {
      text = units_csv(db::pg::LineStore::connect(o.pg, db::pg::LineStore::Mode::read_only).line_data(), o);
    } else {
      const auto store = db::RunStore::open_read_only(o.db);
      text = units_csv(db::read_line_data(store, o.db, false), o);
    }
  } else {
    std::optional<db::RunStore> line_copy;
    ExportOptions which = o;
    if (!o.pg.empty()) {
      // The unit's run of the line store (--run: its line run number) read into memory.
      const auto line = db::pg::LineStore::connect(o.pg, db::pg::LineStore::Mode::read_only);
      const auto record = line.unit_run(o.unit, o.run);
      if (!record)
        throw UsageError(o.run ? fmt::format("line run {} of unit '{}' is not in {}", *o.run, o.unit, line.name())
                               : fmt::format("unit '{}' has no run in {}", o.unit, line.name()));
      line_copy = db::RunStore::open_memory();
      line_copy->import_run(*record);
      which.run = record->run.id;
      which.db = line.name();
    }
    const db::RunStore store = line_copy ? std::move(*line_copy) : db::RunStore::open_read_only(o.db);
    const db::Run run = select_run(store, which);
    text = o.format == "csv" ? csv_of(store, run) : o.format == "json" ? json_of(store, run) : c_header_of(store, run);
  }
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
  auto* db = sub->add_option("--db", opts->db, "Run store (SQLite file)");
  sub->add_option("--pg", opts->pg, "The line-wide PostgreSQL store (connection string or URI) instead of --db")->excludes(db);
  sub->add_option("--unit", opts->unit, "Serial number of the unit");
  sub->add_option("--units", opts->units, "all: one CSV row per certified unit (its latest certified run) for a MES");
  sub->add_option("--from", opts->from, "with the certified units table: runs that ended on or after this UTC day (YYYY-MM-DD)");
  sub->add_option("--to", opts->to, "with the certified units table: runs that ended on or before this UTC day (YYYY-MM-DD)");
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
