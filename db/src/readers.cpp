// The readers used by the station (resume), export, replay, report and verify.
#include <algorithm>
#include <string>

#include "schema.hpp"
#include "store_impl.hpp"

namespace compass::db {

namespace fs = std::filesystem;
using detail::Connection;
using detail::Statement;
using detail::StatementUse;

namespace {

constexpr const char* kRunColumns =
    "r.id, u.serial, st.station_id, r.state, r.state_detail, r.started_utc_ms, r.ended_utc_ms, "
    "r.software_version, r.git_revision, r.config_text, r.config_sha256, "
    "coalesce(r.operator_name, ''), r.method, r.north_offset_deg, r.max_heading_error_deg "
    "FROM runs r JOIN units u ON u.id = r.unit_id JOIN stations st ON st.id = r.station_id ";

Run read_run(const Statement& s) {
  Run r;
  r.id = s.column_int(0);
  r.unit_serial = s.column_text(1);
  r.station_id = s.column_text(2);
  r.state = run_state_from_string(s.column_text(3));
  r.state_detail = s.column_text(4);
  r.started_utc_ms = s.column_int(5);
  r.ended_utc_ms = s.column_optional_int(6);
  r.software_version = s.column_text(7);
  r.git_revision = s.column_text(8);
  r.config_text = s.column_text(9);
  r.config_sha256 = s.column_text(10);
  r.operator_name = s.column_text(11);
  r.method = s.column_text(12);
  r.north_offset_deg = s.column_double(13);
  r.max_heading_error_deg = s.column_double(14);
  return r;
}

Unit read_unit(const Statement& s) {
  return Unit{s.column_text(0), s.column_text(1), s.column_text(2), s.column_int(3), s.column_int(4)};
}

}  // namespace

std::optional<Station> RunStore::station(std::string_view station_id) const {
  return impl_->read([&]() -> std::optional<Station> {
    StatementUse s(impl_->stmt("SELECT station_id, description FROM stations WHERE station_id = ?1"));
    s->bind(1, station_id);
    if (!s->step()) return std::nullopt;
    return Station{s->column_text(0), s->column_text(1)};
  });
}

std::optional<Unit> RunStore::unit(std::string_view serial) const {
  return impl_->read([&]() -> std::optional<Unit> {
    StatementUse s(impl_->stmt(
        "SELECT serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms FROM units WHERE serial = ?1"));
    s->bind(1, serial);
    if (!s->step()) return std::nullopt;
    return read_unit(*s);
  });
}

std::vector<Unit> RunStore::units() const {
  return impl_->read([&]() -> std::vector<Unit> {
    StatementUse s(impl_->stmt(
        "SELECT serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms FROM units ORDER BY serial"));
    std::vector<Unit> out;
    while (s->step()) out.push_back(read_unit(*s));
    return out;
  });
}

std::optional<Run> RunStore::run(RunId id) const {
  return impl_->read([&]() -> std::optional<Run> {
    static const std::string sql = std::string("SELECT ") + kRunColumns + "WHERE r.id = ?1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, id);
    if (!s->step()) return std::nullopt;
    return read_run(*s);
  });
}

std::vector<Run> RunStore::runs(std::string_view unit_serial) const {
  return impl_->read([&]() -> std::vector<Run> {
    static const std::string sql =
        std::string("SELECT ") + kRunColumns + "WHERE (?1 = '' OR u.serial = ?1) ORDER BY r.id";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, unit_serial);
    std::vector<Run> out;
    while (s->step()) out.push_back(read_run(*s));
    return out;
  });
}

std::optional<Run> RunStore::latest_run(std::string_view unit_serial,
                                        std::optional<RunState> state) const {
  return impl_->read([&]() -> std::optional<Run> {
    static const std::string sql = std::string("SELECT ") + kRunColumns +
                                   "WHERE u.serial = ?1 AND (?2 = '' OR r.state = ?2) "
                                   "ORDER BY r.id DESC LIMIT 1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, unit_serial);
    s->bind(2, state ? to_string(*state) : "");
    if (!s->step()) return std::nullopt;
    return read_run(*s);
  });
}

std::optional<Run> RunStore::find_unfinished_run(std::string_view unit_serial) const {
  return impl_->read([&]() -> std::optional<Run> {
    static const std::string sql = std::string("SELECT ") + kRunColumns +
                                   "WHERE u.serial = ?1 AND r.state IN ('running', 'interrupted') "
                                   "ORDER BY r.id DESC LIMIT 1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, unit_serial);
    if (!s->step()) return std::nullopt;
    return read_run(*s);
  });
}

ResumePoint RunStore::resume_point(RunId run) const {
  return impl_->read([&]() -> ResumePoint {
    if (!this->run(run))
      throw DbError(DbErrorKind::not_found, impl_->file() + ": run " + std::to_string(run) + " does not exist");
    ResumePoint rp;
    rp.run_id = run;
    StatementUse s(impl_->stmt("SELECT phase, idx FROM positions WHERE run_id = ?1 ORDER BY phase, idx"));
    s->bind(1, run);
    while (s->step()) {
      const auto idx = static_cast<std::int32_t>(s->column_int(1));
      if (phase_from_string(s->column_text(0)) == Phase::calibration)
        rp.calibration_indices.push_back(idx);
      else
        rp.verification_indices.push_back(idx);
    }
    if (!rp.calibration_indices.empty()) rp.last_calibration_index = rp.calibration_indices.back();
    if (!rp.verification_indices.empty()) rp.last_verification_index = rp.verification_indices.back();
    return rp;
  });
}

std::vector<Position> RunStore::positions(RunId run, std::optional<Phase> phase) const {
  return impl_->read([&]() -> std::vector<Position> {
    const char* const first = phase ? to_string(*phase) : "calibration";
    const char* const last = phase ? to_string(*phase) : "verification";
    std::vector<Position> out;
    {
      StatementUse s(impl_->stmt(
          "SELECT id, phase, idx, commanded_heading_deg, commanded_pitch_deg, commanded_roll_deg, "
          "truth_heading_deg, truth_pitch_deg, truth_roll_deg, settle_time_ms, recorded_utc_ms, sample_count "
          "FROM positions WHERE run_id = ?1 AND phase BETWEEN ?2 AND ?3 ORDER BY phase, idx"));
      s->bind(1, run);
      s->bind(2, first);
      s->bind(3, last);
      while (s->step()) {
        Position p;
        p.id = s->column_int(0);
        p.phase = phase_from_string(s->column_text(1));
        p.index = static_cast<std::int32_t>(s->column_int(2));
        p.commanded_heading_deg = s->column_double(3);
        p.commanded_pitch_deg = s->column_double(4);
        p.commanded_roll_deg = s->column_double(5);
        p.truth_heading_deg = s->column_double(6);
        p.truth_pitch_deg = s->column_double(7);
        p.truth_roll_deg = s->column_double(8);
        p.settle_time_ms = s->column_double(9);
        p.recorded_utc_ms = s->column_int(10);
        p.samples.reserve(static_cast<std::size_t>(std::max<std::int64_t>(0, s->column_int(11))));
        out.push_back(std::move(p));
      }
    }
    // The samples in the same (phase, idx, ordinal) order, only their own columns per row; a
    // store before version 5 has no samples of their own truth.
    const bool has_truth = impl_->schema_version >= 5;
    if (has_truth) {
      StatementUse e(impl_->stmt(
          "SELECT e.position_id, e.host_monotonic_ns, e.heading_deg, e.pitch_deg, e.roll_deg "
          "FROM positions p JOIN encoder_readings e ON e.position_id = p.id "
          "WHERE p.run_id = ?1 AND p.phase BETWEEN ?2 AND ?3 ORDER BY p.phase, p.idx, e.ordinal"));
      e->bind(1, run);
      e->bind(2, first);
      e->bind(3, last);
      std::size_t k = 0;
      while (e->step()) {
        const PositionId id = e->column_int(0);
        while (k < out.size() && out[k].id != id) ++k;
        if (k == out.size())
          throw DbError(DbErrorKind::damaged, impl_->file() + ": encoder readings of run " + std::to_string(run) +
                                                  " out of position order");
        out[k].encoder_readings.push_back(
            EncoderSample{e->column_int(1), e->column_double(2), e->column_double(3), e->column_double(4)});
      }
    }
    StatementUse s(impl_->stmt(
        has_truth ? "SELECT s.position_id, s.sequence, s.device_time_ms, s.host_monotonic_ns, s.mag_x_uT, s.mag_y_uT, "
                    "s.mag_z_uT, s.accel_x_mps2, s.accel_y_mps2, s.accel_z_mps2, s.temperature_degC, "
                    "s.unit_heading_deg, s.truth_heading_deg, s.truth_pitch_deg, s.truth_roll_deg "
                    "FROM positions p JOIN samples s ON s.position_id = p.id "
                    "WHERE p.run_id = ?1 AND p.phase BETWEEN ?2 AND ?3 ORDER BY p.phase, p.idx, s.ordinal"
                  : "SELECT s.position_id, s.sequence, s.device_time_ms, s.host_monotonic_ns, s.mag_x_uT, s.mag_y_uT, "
                    "s.mag_z_uT, s.accel_x_mps2, s.accel_y_mps2, s.accel_z_mps2, s.temperature_degC, "
                    "s.unit_heading_deg "
                    "FROM positions p JOIN samples s ON s.position_id = p.id "
                    "WHERE p.run_id = ?1 AND p.phase BETWEEN ?2 AND ?3 ORDER BY p.phase, p.idx, s.ordinal"));
    s->bind(1, run);
    s->bind(2, first);
    s->bind(3, last);
    std::size_t k = 0;
    while (s->step()) {
      const PositionId id = s->column_int(0);
      while (k < out.size() && out[k].id != id) ++k;
      if (k == out.size())
        throw DbError(DbErrorKind::damaged, impl_->file() + ": samples of run " + std::to_string(run) +
                                                " out of position order");
      Sample x;
      x.sequence = s->column_int(1);
      x.device_time_ms = s->column_int(2);
      x.host_monotonic_ns = s->column_int(3);
      x.mag_raw_uT = {s->column_double(4), s->column_double(5), s->column_double(6)};
      x.accel_raw_mps2 = {s->column_double(7), s->column_double(8), s->column_double(9)};
      x.temperature_degC = s->column_double(10);
      x.unit_heading_deg = s->column_optional_double(11);
      if (has_truth) {
        const auto h = s->column_optional_double(12);
        const auto p = s->column_optional_double(13);
        const auto r = s->column_optional_double(14);
        if (h && p && r) x.truth_deg = std::array<double, 3>{*h, *p, *r};
      }
      out[k].samples.push_back(x);
    }
    return out;
  });
}

std::size_t RunStore::sample_count(RunId run) const {
  return impl_->read([&]() -> std::size_t {
    StatementUse s(impl_->stmt(
        "SELECT count(*) FROM samples s JOIN positions p ON p.id = s.position_id WHERE p.run_id = ?1"));
    s->bind(1, run);
    s->step();
    return static_cast<std::size_t>(s->column_int(0));
  });
}

namespace {

const std::string& calibration_select() {
  static const std::string sql = [] {
    std::string cols = "SELECT id, run_id, method, fit_status";
    for (const auto& c : detail::calibration_coefficient_columns()) cols += ", " + c;
    return cols + ", lambda, quality_json, calibration_json, source, created_utc_ms FROM calibrations ";
  }();
  return sql;
}

Calibration read_calibration(const Statement& s) {
  Calibration c;
  c.id = s.column_int(0);
  c.run_id = s.column_int(1);
  c.method = s.column_text(2);
  c.fit_status = s.column_text(3);
  int n = 4;
  for (double& v : c.mag_matrix) v = s.column_double(n++);
  for (double& v : c.mag_offset_uT) v = s.column_double(n++);
  for (double& v : c.accel_matrix) v = s.column_double(n++);
  for (double& v : c.accel_offset_mps2) v = s.column_double(n++);
  c.lambda = s.column_optional_double(n++);
  c.quality_json = s.column_text(n++);
  c.calibration_json = s.column_text(n++);
  c.source = source_from_string(s.column_text(n++));
  c.created_utc_ms = s.column_int(n++);
  return c;
}

Certificate read_certificate(const Statement& s) {
  Certificate c;
  c.id = s.column_int(0);
  c.run_id = s.column_int(1);
  c.calibration_id = s.column_int(2);
  c.verdict = verdict_from_string(s.column_text(3));
  c.limit_deg = s.column_double(4);
  c.peak_error_deg = s.column_double(5);
  c.rms_error_deg = s.column_double(6);
  c.mean_error_deg = s.column_double(7);
  c.samples_sha256 = s.column_text(8);
  c.detail_json = s.column_text(9);
  c.source = source_from_string(s.column_text(10));
  c.created_utc_ms = s.column_int(11);
  c.payload = s.column_optional_text(12);
  if (!s.column_is_null(13)) c.signature = std::string(s.column_bytes(13));
  c.key_fingerprint = s.column_optional_text(14);
  if (!s.column_is_null(15)) {
    c.guard_band_deg = s.column_double(15);
    c.marginal = s.column_int(16) != 0;
  }
  return c;
}

/// The certificate columns; a version-1 store (read-only, not migrated) has no signature ones,
/// a store before version 4 no guard band.
const char* certificate_select(int schema_version) {
  return schema_version >= 4
             ? "SELECT id, run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, mean_error_deg, "
               "samples_sha256, detail_json, source, created_utc_ms, payload, signature, key_fingerprint, "
               "guard_band_deg, marginal FROM certificates "
         : schema_version >= 2
             ? "SELECT id, run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, mean_error_deg, "
               "samples_sha256, detail_json, source, created_utc_ms, payload, signature, key_fingerprint, NULL, NULL "
               "FROM certificates "
             : "SELECT id, run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, mean_error_deg, "
               "samples_sha256, detail_json, source, created_utc_ms, NULL, NULL, NULL, NULL, NULL FROM certificates ";
}

}  // namespace

std::vector<Calibration> RunStore::calibrations(RunId run) const {
  return impl_->read([&]() -> std::vector<Calibration> {
    static const std::string sql = calibration_select() + "WHERE run_id = ?1 ORDER BY id";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, run);
    std::vector<Calibration> out;
    while (s->step()) out.push_back(read_calibration(*s));
    return out;
  });
}

std::optional<Calibration> RunStore::calibration(CalibrationId id) const {
  return impl_->read([&]() -> std::optional<Calibration> {
    static const std::string sql = calibration_select() + "WHERE id = ?1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, id);
    if (!s->step()) return std::nullopt;
    return read_calibration(*s);
  });
}

std::vector<Certificate> RunStore::certificates(RunId run) const {
  return impl_->read([&]() -> std::vector<Certificate> {
    static const std::string sql[3] = {std::string(certificate_select(1)) + "WHERE run_id = ?1 ORDER BY id",
                                       std::string(certificate_select(2)) + "WHERE run_id = ?1 ORDER BY id",
                                       std::string(certificate_select(4)) + "WHERE run_id = ?1 ORDER BY id"};
    StatementUse s(impl_->stmt(sql[impl_->schema_version >= 4 ? 2 : impl_->schema_version >= 2 ? 1 : 0]));
    s->bind(1, run);
    std::vector<Certificate> out;
    while (s->step()) out.push_back(read_certificate(*s));
    return out;
  });
}

std::optional<Calibration> RunStore::run_calibration(RunId run) const {
  return impl_->read([&]() -> std::optional<Calibration> {
    static const std::string sql = calibration_select() + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1";
    StatementUse s(impl_->stmt(sql));
    s->bind(1, run);
    if (!s->step()) return std::nullopt;
    return read_calibration(*s);
  });
}

std::optional<Certificate> RunStore::run_certificate(RunId run) const {
  return impl_->read([&]() -> std::optional<Certificate> {
    static const std::string sql[3] = {
        std::string(certificate_select(1)) + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1",
        std::string(certificate_select(2)) + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1",
        std::string(certificate_select(4)) + "WHERE run_id = ?1 AND source = 'run' ORDER BY id LIMIT 1"};
    StatementUse s(impl_->stmt(sql[impl_->schema_version >= 4 ? 2 : impl_->schema_version >= 2 ? 1 : 0]));
    s->bind(1, run);
    if (!s->step()) return std::nullopt;
    return read_certificate(*s);
  });
}

std::vector<Event> RunStore::events(std::optional<RunId> run) const {
  return impl_->read([&]() -> std::vector<Event> {
    // Two statements: "?1 IS NULL OR run_id = ?1" kept SQLite from using events_by_run, so
    // reading one run's events scanned every event of the store.
    StatementUse s(impl_->stmt(run ? "SELECT id, run_id, time_utc_ms, level, kind, detail FROM events "
                                     "WHERE run_id = ?1 ORDER BY id"
                                   : "SELECT id, run_id, time_utc_ms, level, kind, detail FROM events ORDER BY id"));
    if (run) s->bind(1, *run);
    std::vector<Event> out;
    while (s->step()) {
      Event e;
      e.id = s->column_int(0);
      e.run_id = s->column_optional_int(1);
      e.time_utc_ms = s->column_int(2);
      e.level = event_level_from_string(s->column_text(3));
      e.kind = s->column_text(4);
      e.detail = s->column_text(5);
      out.push_back(std::move(e));
    }
    return out;
  });
}

RecordIds RunStore::record_ids() const {
  return impl_->read([&]() -> RecordIds {
    RecordIds ids;
    {
      StatementUse s(impl_->stmt("SELECT id, run_id FROM calibrations ORDER BY id"));
      while (s->step()) ids.calibrations.emplace_back(s->column_int(0), s->column_int(1));
    }
    {
      StatementUse s(impl_->stmt("SELECT id, run_id FROM certificates ORDER BY id"));
      while (s->step()) ids.certificates.emplace_back(s->column_int(0), s->column_int(1));
    }
    StatementUse s(impl_->stmt("SELECT id, run_id FROM events ORDER BY id"));
    while (s->step()) ids.events.emplace_back(s->column_int(0), s->column_optional_int(1));
    return ids;
  });
}

std::string RunStore::store_id() const {
  return impl_->read([&]() -> std::string {
    if (impl_->schema_version < 3) return {};
    StatementUse s(impl_->stmt("SELECT store_uuid FROM store_identity WHERE id = 1"));
    return s->step() ? s->column_text(0) : std::string();
  });
}

std::string RunStore::integrity_check() const {
  return impl_->read([&]() -> std::string {
    Statement s(impl_->conn, "PRAGMA integrity_check", false);
    std::string result;
    while (s.step()) result += (result.empty() ? "" : "; ") + s.column_text(0);
    return result;
  });
}

}  // namespace compass::db
