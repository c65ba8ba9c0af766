// Whole runs out of a station store and into an in-memory one, and the line view's rows of a
// station store: see compass/db/run_record.hpp.
#include "compass/db/run_record.hpp"

#include <algorithm>
#include <string>

#include "schema.hpp"
#include "store_impl.hpp"

namespace compass::db {

using detail::StatementUse;

RunRecord read_run_record(const RunStore& store, RunId id) {
  RunRecord r;
  const auto run = store.run(id);
  if (!run) throw DbError(DbErrorKind::not_found, store.path().string() + ": run " + std::to_string(id) + " does not exist");
  r.store_id = store.store_id();
  r.run = *run;
  r.station = store.station(run->station_id).value_or(Station{run->station_id, ""});
  r.unit = store.unit(run->unit_serial).value_or(Unit{run->unit_serial, "", "", 0, 0});
  r.positions = store.positions(id);
  r.certificates = store.certificates(id);  // before the calibrations they rest on
  r.calibrations = store.calibrations(id);
  r.events = store.events(id);
  return r;
}

LineData read_line_data(const RunStore& store, const std::string& source, bool check_samples) {
  LineData d;
  d.source = source;
  d.units = store.units();
  const std::string store_id = store.store_id();
  for (const Run& run : store.runs()) {
    LineRun l;
    l.store_id = store_id;
    l.run_id = run.id;
    l.station_id = run.station_id;
    l.unit_serial = run.unit_serial;
    l.state = run.state;
    l.started_utc_ms = run.started_utc_ms;
    l.ended_utc_ms = run.ended_utc_ms;
    l.max_heading_error_deg = run.max_heading_error_deg;
    l.certificate = store.run_certificate(run.id);  // a replay never stands in for it
    l.calibration = l.certificate ? store.calibration(l.certificate->calibration_id) : store.run_calibration(run.id);
    if (l.calibration) l.calibration->calibration_json.clear();
    if (check_samples && l.certificate) l.samples_match = l.certificate->samples_sha256 == store.samples_sha256(run.id);
    d.runs.push_back(std::move(l));
  }
  std::stable_sort(d.runs.begin(), d.runs.end(),
                   [](const LineRun& a, const LineRun& b) { return a.started_utc_ms < b.started_utc_ms; });
  return d;
}

void RunStore::import_run(const RunRecord& r) {
  if (impl_->path != ":memory:")
    throw DbError(DbErrorKind::invalid_argument,
                  impl_->file() + ": a run recorded elsewhere is imported into an in-memory store only");
  Transaction tx(*this);
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO stations (station_id, description, created_utc_ms) VALUES (?1, ?2, 0) "
        "ON CONFLICT (station_id) DO NOTHING"));
    s->bind(1, r.station.station_id);
    s->bind(2, r.station.description);
    s->run();
  }
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO units (serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms) VALUES (?1, ?2, ?3, ?4, ?5) "
        "ON CONFLICT (serial) DO NOTHING"));
    s->bind(1, r.unit.serial);
    s->bind(2, r.unit.model);
    s->bind(3, r.unit.firmware);
    s->bind(4, r.unit.first_seen_utc_ms);
    s->bind(5, r.unit.last_seen_utc_ms);
    s->run();
  }
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO runs (id, unit_id, station_id, state, state_detail, started_utc_ms, ended_utc_ms, "
        "software_version, git_revision, config_text, config_sha256, operator_name, method, north_offset_deg, "
        "max_heading_error_deg) VALUES (?1, (SELECT id FROM units WHERE serial = ?2), "
        "(SELECT id FROM stations WHERE station_id = ?3), 'running', ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)"));
    s->bind(1, r.run.id);
    s->bind(2, r.run.unit_serial);
    s->bind(3, r.run.station_id);
    s->bind(4, r.run.state_detail);
    s->bind(5, r.run.started_utc_ms);
    s->bind(6, r.run.ended_utc_ms);
    s->bind(7, r.run.software_version);
    s->bind(8, r.run.git_revision);
    s->bind(9, r.run.config_text);
    s->bind(10, r.run.config_sha256);
    if (r.run.operator_name.empty()) s->bind_null(11); else s->bind(11, r.run.operator_name);
    s->bind(12, r.run.method);
    s->bind(13, r.run.north_offset_deg);
    s->bind(14, r.run.max_heading_error_deg);
    s->run();
  }
  // Positions go in while the run is 'running' (as recorded), then the state it ended in.
  for (const auto& p : r.positions) record_position(r.run.id, p);
  {
    StatementUse s(impl_->stmt("UPDATE runs SET state = ?2 WHERE id = ?1"));
    s->bind(1, r.run.id);
    s->bind(2, to_string(r.run.state));
    s->run();
  }
  static const std::string calibration_sql = [] {
    std::string cols = "id, run_id, method, fit_status", vals = "?1, ?2, ?3, ?4";
    int n = 5;
    for (const auto& c : detail::calibration_coefficient_columns()) {
      cols += ", " + c;
      vals += ", ?" + std::to_string(n++);
    }
    cols += ", lambda, quality_json, calibration_json, source, created_utc_ms";
    for (int k = 0; k < 5; ++k) vals += ", ?" + std::to_string(n++);
    return "INSERT INTO calibrations (" + cols + ") VALUES (" + vals + ")";
  }();
  for (const auto& c : r.calibrations) {
    StatementUse s(impl_->stmt(calibration_sql));
    s->bind(1, c.id);
    s->bind(2, r.run.id);
    detail::bind_calibration_columns(*s, 3, c, c.created_utc_ms);
    s->run();
  }
  for (const auto& c : r.certificates) {
    StatementUse s(impl_->stmt(
        "INSERT INTO certificates (id, run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, "
        "mean_error_deg, samples_sha256, detail_json, source, created_utc_ms, payload, signature, key_fingerprint, "
        "guard_band_deg, marginal) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17)"));
    s->bind(1, c.id);
    s->bind(2, r.run.id);
    s->bind(3, c.calibration_id);
    s->bind(4, to_string(c.verdict));
    s->bind(5, c.limit_deg);
    s->bind(6, c.peak_error_deg);
    s->bind(7, c.rms_error_deg);
    s->bind(8, c.mean_error_deg);
    s->bind(9, c.samples_sha256);
    s->bind(10, c.detail_json);
    s->bind(11, to_string(c.source));
    s->bind(12, c.created_utc_ms);
    if (c.payload) s->bind(13, *c.payload); else s->bind_null(13);
    if (c.signature) s->bind_blob(14, c.signature->data(), c.signature->size()); else s->bind_null(14);
    if (c.key_fingerprint) s->bind(15, *c.key_fingerprint); else s->bind_null(15);
    if (c.guard_band_deg) {
      s->bind(16, *c.guard_band_deg);
      s->bind(17, std::int64_t{c.marginal ? 1 : 0});
    } else {
      s->bind_null(16);
      s->bind_null(17);
    }
    s->run();
  }
  for (const auto& e : r.events) {
    StatementUse s(impl_->stmt(
        "INSERT INTO events (id, run_id, time_utc_ms, level, kind, detail) VALUES (?1, ?2, ?3, ?4, ?5, ?6)"));
    s->bind(1, e.id);
    s->bind(2, r.run.id);
    s->bind(3, e.time_utc_ms);
    s->bind(4, to_string(e.level));
    s->bind(5, e.kind);
    s->bind(6, e.detail);
    s->run();
  }
  tx.commit();
}

}  // namespace compass::db
