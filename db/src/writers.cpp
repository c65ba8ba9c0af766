// The durable write path: each call one transaction (or a savepoint of an open Transaction),
// refusing what the store must never hold (a position twice, NaN, a second run certificate)
// before it writes.
#include <algorithm>
#include <cmath>
#include <string>

#include "schema.hpp"
#include "store_impl.hpp"

namespace compass::db {

namespace fs = std::filesystem;
using detail::Connection;
using detail::Statement;
using detail::StatementUse;

namespace {

void require_finite(double v, const char* field, const std::string& file) {
  if (!std::isfinite(v))
    throw DbError(DbErrorKind::invalid_argument,
                  file + ": " + field + " is not a finite number; nothing was stored");
}

std::int64_t or_now(std::int64_t t) { return t != 0 ? t : now_utc_ms(); }

constexpr int kUniqueViolation = SQLITE_CONSTRAINT_UNIQUE;
constexpr int kForeignKeyViolation = SQLITE_CONSTRAINT_FOREIGNKEY;

std::int64_t id_of(Statement& s, std::string_view key) {
  s.bind(1, key);
  return s.step() ? s.column_int(0) : 0;
}

}  // namespace

namespace detail {

void bind_calibration_columns(Statement& s, int first, const Calibration& c, std::int64_t created_utc_ms) {
  int n = first;
  s.bind(n++, c.method);
  s.bind(n++, c.fit_status);
  for (double v : c.mag_matrix) s.bind(n++, v);
  for (double v : c.mag_offset_uT) s.bind(n++, v);
  for (double v : c.accel_matrix) s.bind(n++, v);
  for (double v : c.accel_offset_mps2) s.bind(n++, v);
  s.bind(n++, c.lambda);
  s.bind(n++, c.quality_json);
  s.bind(n++, c.calibration_json);
  s.bind(n++, to_string(c.source));
  s.bind(n++, created_utc_ms);
}

}  // namespace detail

void RunStore::upsert_station(const Station& station) {
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "INSERT INTO stations (station_id, description, created_utc_ms) VALUES (?1, ?2, ?3) "
      "ON CONFLICT (station_id) DO UPDATE SET description = excluded.description"));
  s->bind(1, station.station_id);
  s->bind(2, station.description);
  s->bind(3, now_utc_ms());
  s->run();
  tx.commit();
}

void RunStore::upsert_unit(const Unit& unit) {
  if (unit.serial.empty())
    throw DbError(DbErrorKind::invalid_argument, impl_->file() + ": a unit needs a serial number");
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "INSERT INTO units (serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms) "
      "VALUES (?1, ?2, ?3, ?4, ?4) ON CONFLICT (serial) DO UPDATE SET "
      "model = CASE WHEN excluded.model <> '' THEN excluded.model ELSE model END, "
      "firmware = CASE WHEN excluded.firmware <> '' THEN excluded.firmware ELSE firmware END, "
      "last_seen_utc_ms = excluded.last_seen_utc_ms"));
  s->bind(1, unit.serial);
  s->bind(2, unit.model);
  s->bind(3, unit.firmware);
  s->bind(4, now_utc_ms());
  s->run();
  tx.commit();
}

RunId RunStore::begin_run(const NewRun& run) {
  const auto& file = impl_->file();
  require_finite(run.north_offset_deg, "north_offset_deg", file);
  require_finite(run.max_heading_error_deg, "max_heading_error_deg", file);
  Transaction tx(*this);
  std::int64_t unit_id = 0;
  std::int64_t station_id = 0;
  {
    StatementUse s(impl_->stmt("SELECT id FROM units WHERE serial = ?1"));
    unit_id = id_of(*s, run.unit_serial);
  }
  {
    StatementUse s(impl_->stmt("SELECT id FROM stations WHERE station_id = ?1"));
    station_id = id_of(*s, run.station_id);
  }
  if (unit_id == 0)
    throw DbError(DbErrorKind::not_found, file + ": unit '" + run.unit_serial + "' is not in the run store");
  if (station_id == 0)
    throw DbError(DbErrorKind::not_found, file + ": station '" + run.station_id + "' is not in the run store");
  StatementUse s(impl_->stmt(
      "INSERT INTO runs (unit_id, station_id, state, started_utc_ms, software_version, git_revision, "
      "config_text, config_sha256, operator_name, method, north_offset_deg, max_heading_error_deg) "
      "VALUES (?1, ?2, 'running', ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)"));
  s->bind(1, unit_id);
  s->bind(2, station_id);
  s->bind(3, or_now(run.started_utc_ms));
  s->bind(4, run.software_version);
  s->bind(5, run.git_revision);
  s->bind(6, run.config_text);
  s->bind(7, sha256_hex(run.config_text));
  if (run.operator_name.empty()) s->bind_null(8); else s->bind(8, run.operator_name);
  s->bind(9, run.method);
  s->bind(10, run.north_offset_deg);
  s->bind(11, run.max_heading_error_deg);
  s->run();
  const RunId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

PositionId RunStore::record_position(RunId run, const Position& p) {
  const auto& file = impl_->file();
  for (double v : {p.commanded_heading_deg, p.commanded_pitch_deg, p.commanded_roll_deg,
                   p.truth_heading_deg, p.truth_pitch_deg, p.truth_roll_deg, p.settle_time_ms})
    require_finite(v, "a position angle or settle time", file);
  for (const auto& s : p.samples) {
    for (double v : s.mag_raw_uT) require_finite(v, "mag_raw_uT", file);
    for (double v : s.accel_raw_mps2) require_finite(v, "accel_raw_mps2", file);
    require_finite(s.temperature_degC, "temperature_degC", file);
    if (s.unit_heading_deg) require_finite(*s.unit_heading_deg, "unit_heading_deg", file);
    if (s.truth_deg) for (double v : *s.truth_deg) require_finite(v, "a sample's truth", file);
  }
  for (const auto& e : p.encoder_readings) {
    for (double v : {e.heading_deg, e.pitch_deg, e.roll_deg}) require_finite(v, "an encoder reading", file);
  }
  if (p.index < 0) throw DbError(DbErrorKind::invalid_argument, file + ": negative position index");

  Transaction tx(*this);
  {
    StatementUse st(impl_->stmt("SELECT state FROM runs WHERE id = ?1"));
    st->bind(1, run);
    if (!st->step())
      throw DbError(DbErrorKind::not_found, file + ": run " + std::to_string(run) + " does not exist");
    const std::string state = st->column_text(0);
    if (state != "running")
      throw DbError(DbErrorKind::invalid_state, file + ": run " + std::to_string(run) + " is " + state +
                                                    ", not running; position not recorded");
  }
  PositionId position_id = 0;
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO positions (run_id, phase, idx, commanded_heading_deg, commanded_pitch_deg, "
        "commanded_roll_deg, truth_heading_deg, truth_pitch_deg, truth_roll_deg, settle_time_ms, "
        "recorded_utc_ms, sample_count) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)"));
    s->bind(1, run);
    s->bind(2, to_string(p.phase));
    s->bind(3, p.index);
    s->bind(4, p.commanded_heading_deg);
    s->bind(5, p.commanded_pitch_deg);
    s->bind(6, p.commanded_roll_deg);
    s->bind(7, p.truth_heading_deg);
    s->bind(8, p.truth_pitch_deg);
    s->bind(9, p.truth_roll_deg);
    s->bind(10, p.settle_time_ms);
    s->bind(11, or_now(p.recorded_utc_ms));
    s->bind(12, static_cast<std::int64_t>(p.samples.size()));
    try {
      s->run();
    } catch (const DbError& e) {
      if (e.sqlite_code() == kUniqueViolation)
        throw DbError(DbErrorKind::duplicate_position,
                      file + ": run " + std::to_string(run) + " already holds " + to_string(p.phase) +
                          " position " + std::to_string(p.index) + "; not recorded twice",
                      e.sqlite_code());
      throw;
    }
    position_id = sqlite3_last_insert_rowid(impl_->conn.get());
  }
  {
    StatementUse s(impl_->stmt(
        "INSERT INTO samples (position_id, ordinal, sequence, device_time_ms, host_monotonic_ns, "
        "mag_x_uT, mag_y_uT, mag_z_uT, accel_x_mps2, accel_y_mps2, accel_z_mps2, temperature_degC, "
        "unit_heading_deg, truth_heading_deg, truth_pitch_deg, truth_roll_deg) "
        "VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16)"));
    std::int64_t ordinal = 0;
    for (const auto& sample : p.samples) {
      s->bind(1, position_id);
      s->bind(2, ordinal++);
      s->bind(3, sample.sequence);
      s->bind(4, sample.device_time_ms);
      s->bind(5, sample.host_monotonic_ns);
      for (int k = 0; k < 3; ++k) s->bind(6 + k, sample.mag_raw_uT[static_cast<std::size_t>(k)]);
      for (int k = 0; k < 3; ++k) s->bind(9 + k, sample.accel_raw_mps2[static_cast<std::size_t>(k)]);
      s->bind(12, sample.temperature_degC);
      s->bind(13, sample.unit_heading_deg);
      for (int k = 0; k < 3; ++k) {
        if (sample.truth_deg) {
          s->bind(14 + k, (*sample.truth_deg)[static_cast<std::size_t>(k)]);
        } else {
          s->bind_null(14 + k);
        }
      }
      s->run();
      s->reset();
    }
  }
  if (!p.encoder_readings.empty()) {
    StatementUse s(impl_->stmt(
        "INSERT INTO encoder_readings (position_id, ordinal, host_monotonic_ns, heading_deg, pitch_deg, roll_deg) "
        "VALUES (?1, ?2, ?3, ?4, ?5, ?6)"));
    std::int64_t ordinal = 0;
    for (const auto& e : p.encoder_readings) {
      s->bind(1, position_id);
      s->bind(2, ordinal++);
      s->bind(3, e.host_monotonic_ns);
      s->bind(4, e.heading_deg);
      s->bind(5, e.pitch_deg);
      s->bind(6, e.roll_deg);
      s->run();
      s->reset();
    }
  }
  tx.commit();
  return position_id;
}

EventId RunStore::record_event(const Event& event) {
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "INSERT INTO events (run_id, time_utc_ms, level, kind, detail) VALUES (?1, ?2, ?3, ?4, ?5)"));
  s->bind(1, event.run_id);
  s->bind(2, or_now(event.time_utc_ms));
  s->bind(3, to_string(event.level));
  s->bind(4, event.kind);
  s->bind(5, event.detail);
  try {
    s->run();
  } catch (const DbError& e) {
    if (e.sqlite_code() == kForeignKeyViolation)
      throw DbError(DbErrorKind::not_found,
                    impl_->file() + ": event refers to run " + std::to_string(event.run_id.value_or(0)) +
                        ", which does not exist",
                    e.sqlite_code());
    throw;
  }
  const EventId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

CalibrationId RunStore::store_calibration(const Calibration& c) {
  const auto& file = impl_->file();
  for (double v : c.mag_matrix) require_finite(v, "mag_matrix", file);
  for (double v : c.mag_offset_uT) require_finite(v, "mag_offset_uT", file);
  for (double v : c.accel_matrix) require_finite(v, "accel_matrix", file);
  for (double v : c.accel_offset_mps2) require_finite(v, "accel_offset_mps2", file);
  if (c.lambda) require_finite(*c.lambda, "lambda", file);
  static const std::string sql = [] {
    std::string cols = "run_id, method, fit_status";
    std::string vals = "?1, ?2, ?3";
    int n = 4;
    for (const auto& col : detail::calibration_coefficient_columns()) {
      cols += ", " + col;
      vals += ", ?" + std::to_string(n++);
    }
    cols += ", lambda, quality_json, calibration_json, source, created_utc_ms";
    for (int k = 0; k < 5; ++k) vals += ", ?" + std::to_string(n++);
    return "INSERT INTO calibrations (" + cols + ") VALUES (" + vals + ")";
  }();
  Transaction tx(*this);
  if (c.source == Source::run) {
    StatementUse e(impl_->stmt("SELECT id FROM calibrations WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1"));
    e->bind(1, c.run_id);
    if (e->step())
      throw DbError(DbErrorKind::duplicate_record,
                    file + ": run " + std::to_string(c.run_id) + " already has its own calibration (" +
                        std::to_string(e->column_int(0)) +
                        "); a second one is not stored (a recomputed one is stored with source replay)");
  }
  StatementUse s(impl_->stmt(sql));
  s->bind(1, c.run_id);
  detail::bind_calibration_columns(*s, 2, c, or_now(c.created_utc_ms));
  try {
    s->run();
  } catch (const DbError& e) {
    if (e.sqlite_code() == kForeignKeyViolation)
      throw DbError(DbErrorKind::not_found,
                    file + ": calibration refers to run " + std::to_string(c.run_id) + ", which does not exist",
                    e.sqlite_code());
    throw;
  }
  const CalibrationId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

CertificateId RunStore::store_certificate(const Certificate& c) {
  const auto& file = impl_->file();
  for (double v : {c.limit_deg, c.peak_error_deg, c.rms_error_deg, c.mean_error_deg})
    require_finite(v, "a certificate figure", file);
  if (c.samples_sha256.size() != 64 ||
      c.samples_sha256.find_first_not_of("0123456789abcdef") != std::string::npos)
    throw DbError(DbErrorKind::invalid_argument,
                  file + ": samples_sha256 must be 64 lower-case hex digits");
  if (c.signature.has_value() != c.key_fingerprint.has_value() || (c.signature && !c.payload))
    throw DbError(DbErrorKind::invalid_argument,
                  file + ": a certificate's signature goes with its payload and its key fingerprint");
  if (c.signature && c.signature->size() != kEd25519SignatureBytes)
    throw DbError(DbErrorKind::invalid_argument, file + ": an Ed25519 signature is 64 bytes, not " +
                                                     std::to_string(c.signature->size()));
  if (c.key_fingerprint) {
    const std::string& f = *c.key_fingerprint;
    const bool printable = std::all_of(f.begin(), f.end(), [](char ch) { return ch > 0x20 && ch < 0x7F; });
    if (f.empty() || f.size() > 128 || !printable)
      throw DbError(DbErrorKind::invalid_argument,
                    file + ": a key fingerprint is 1 to 128 printable ASCII characters without spaces");
  }
  Transaction tx(*this);
  {
    StatementUse s(impl_->stmt("SELECT run_id, source FROM calibrations WHERE id = ?1"));
    s->bind(1, c.calibration_id);
    if (!s->step())
      throw DbError(DbErrorKind::not_found,
                    file + ": calibration " + std::to_string(c.calibration_id) + " does not exist");
    if (s->column_int(0) != c.run_id)
      throw DbError(DbErrorKind::invalid_argument,
                    file + ": calibration " + std::to_string(c.calibration_id) + " belongs to run " +
                        std::to_string(s->column_int(0)) + ", not run " + std::to_string(c.run_id));
    if (c.source == Source::run && source_from_string(s->column_text(1)) != Source::run)
      throw DbError(DbErrorKind::invalid_argument,
                    file + ": a run's own certificate rests on the run's own calibration, not on calibration " +
                        std::to_string(c.calibration_id) + " (a replay)");
  }
  if (c.source == Source::run) {
    StatementUse e(impl_->stmt("SELECT id FROM certificates WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1"));
    e->bind(1, c.run_id);
    if (e->step())
      throw DbError(DbErrorKind::duplicate_record,
                    file + ": run " + std::to_string(c.run_id) + " already has its own certificate (" +
                        std::to_string(e->column_int(0)) +
                        "); a second one is not stored (a recomputed one is stored with source replay)");
  }
  StatementUse s(impl_->stmt(
      "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, "
      "rms_error_deg, mean_error_deg, samples_sha256, detail_json, source, created_utc_ms, payload, signature, "
      "key_fingerprint, guard_band_deg, marginal) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, "
      "?15, ?16)"));
  s->bind(1, c.run_id);
  s->bind(2, c.calibration_id);
  s->bind(3, to_string(c.verdict));
  s->bind(4, c.limit_deg);
  s->bind(5, c.peak_error_deg);
  s->bind(6, c.rms_error_deg);
  s->bind(7, c.mean_error_deg);
  s->bind(8, c.samples_sha256);
  s->bind(9, c.detail_json);
  s->bind(10, to_string(c.source));
  s->bind(11, or_now(c.created_utc_ms));
  if (c.payload) s->bind(12, *c.payload); else s->bind_null(12);
  if (c.signature) s->bind_blob(13, c.signature->data(), c.signature->size()); else s->bind_null(13);
  if (c.key_fingerprint) s->bind(14, *c.key_fingerprint); else s->bind_null(14);
  if (c.guard_band_deg) {
    s->bind(15, *c.guard_band_deg);
    s->bind(16, std::int64_t{c.marginal ? 1 : 0});
  } else {
    s->bind_null(15);
    s->bind_null(16);
  }
  s->run();
  const CertificateId id = sqlite3_last_insert_rowid(impl_->conn.get());
  tx.commit();
  return id;
}

void RunStore::set_run_state(RunId run, RunState state, std::string_view detail) {
  const auto& file = impl_->file();
  Transaction tx(*this);
  RunState current;
  {
    StatementUse s(impl_->stmt("SELECT state FROM runs WHERE id = ?1"));
    s->bind(1, run);
    if (!s->step())
      throw DbError(DbErrorKind::not_found, file + ": run " + std::to_string(run) + " does not exist");
    current = run_state_from_string(s->column_text(0));
  }
  const bool allowed = current == RunState::running ||
                       (current == RunState::interrupted &&
                        (state == RunState::running || state == RunState::interrupted || is_final(state)));
  if (!allowed)
    throw DbError(DbErrorKind::invalid_state, file + ": run " + std::to_string(run) + " is " +
                                                  to_string(current) + "; it cannot become " +
                                                  to_string(state));
  StatementUse s(impl_->stmt(
      "UPDATE runs SET state = ?2, state_detail = ?3, ended_utc_ms = ?4 WHERE id = ?1"));
  s->bind(1, run);
  s->bind(2, to_string(state));
  s->bind(3, detail);
  s->bind(4, is_final(state) ? std::optional<std::int64_t>(now_utc_ms()) : std::nullopt);
  s->run();
  tx.commit();
}

int RunStore::mark_running_interrupted(std::string_view unit_serial) {
  Transaction tx(*this);
  StatementUse s(impl_->stmt(
      "UPDATE runs SET state = 'interrupted' WHERE state = 'running' AND "
      "(?1 = '' OR unit_id = (SELECT id FROM units WHERE serial = ?1))"));
  s->bind(1, unit_serial);
  s->run();
  const int n = sqlite3_changes(impl_->conn.get());
  tx.commit();
  return n;
}

}  // namespace compass::db
