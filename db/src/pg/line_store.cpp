// The line store's connection and readers: the line view's rows, a unit's whole run, the
// samples hash of a copied run and the completeness check, all from PostgreSQL with binary
// results (exact doubles, no text parsing).
#include <array>
#include <algorithm>
#include <cctype>
#include <string>

#include <fmt/format.h>

#include "../canonical_samples.hpp"
#include "../schema.hpp"
#include "line_store_impl.hpp"
#include "pg_schema.hpp"

namespace compass::db::pg {

using detail::Params;
using detail::Result;
using detail::RowReader;

namespace detail {

const std::vector<std::string>& pg_coefficient_columns() {
  static const std::vector<std::string> columns = [] {
    std::vector<std::string> c = db::detail::calibration_coefficient_columns();
    for (auto& name : c)
      std::transform(name.begin(), name.end(), name.begin(), [](unsigned char ch) { return std::tolower(ch); });
    return c;
  }();
  return columns;
}

std::string coefficient_list(const std::string& prefix) {
  std::string out;
  for (const auto& c : pg_coefficient_columns()) out += (out.empty() ? "" : ", ") + prefix + c;
  return out;
}

}  // namespace detail

LineStore::LineStore(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
LineStore::LineStore(LineStore&&) noexcept = default;
LineStore& LineStore::operator=(LineStore&&) noexcept = default;
LineStore::~LineStore() = default;

LineStore LineStore::connect(const std::string& conninfo, Mode mode) {
  auto impl = std::make_unique<Impl>(Impl{detail::Connection(conninfo), 0});
  impl->schema_version = detail::ensure_schema(impl->conn, mode == Mode::read_write);
  return LineStore(std::move(impl));
}

const std::string& LineStore::name() const noexcept { return impl_->conn.name(); }
int LineStore::schema_version() const { return impl_->schema_version; }

namespace {

Certificate read_certificate(RowReader& row) {
  Certificate c;
  c.id = row.i64();
  c.calibration_id = row.i64();
  c.verdict = verdict_from_string(row.text());
  c.limit_deg = row.f64();
  c.peak_error_deg = row.f64();
  c.rms_error_deg = row.f64();
  c.mean_error_deg = row.f64();
  c.samples_sha256 = row.text();
  c.detail_json = row.text();
  c.source = source_from_string(row.text());
  c.created_utc_ms = row.i64();
  c.payload = row.opt_text();
  c.signature = row.opt_text();
  c.key_fingerprint = row.opt_text();
  c.guard_band_deg = row.opt_f64();
  c.marginal = row.opt_text().value_or("f") == "t";
  return c;
}
constexpr const char* kCertificateColumns =
    "c.local_id, k.local_id, c.verdict, c.limit_deg, c.peak_error_deg, c.rms_error_deg, c.mean_error_deg, "
    "c.samples_sha256, c.detail_json, c.source, c.created_utc_ms, c.payload, c.signature, c.key_fingerprint, "
    "c.guard_band_deg, c.marginal";

Calibration read_calibration(RowReader& row, bool with_document) {
  Calibration c;
  c.id = row.i64();
  c.method = row.text();
  c.fit_status = row.text();
  for (double& v : c.mag_matrix) v = row.f64();
  for (double& v : c.mag_offset_uT) v = row.f64();
  for (double& v : c.accel_matrix) v = row.f64();
  for (double& v : c.accel_offset_mps2) v = row.f64();
  c.lambda = row.opt_f64();
  c.quality_json = row.text();
  if (with_document) c.calibration_json = row.text();
  c.source = source_from_string(row.text());
  c.created_utc_ms = row.i64();
  return c;
}
/// A run's row as recorded in its station store (id: its id there).
Run read_run(RowReader& row) {
  Run run;
  run.id = row.i64();
  run.unit_serial = row.text();
  run.station_id = row.text();
  run.state = run_state_from_string(row.text());
  run.state_detail = row.text();
  run.started_utc_ms = row.i64();
  run.ended_utc_ms = row.i64();
  run.software_version = row.text();
  run.git_revision = row.text();
  run.config_text = row.text();
  run.config_sha256 = row.text();
  run.operator_name = row.opt_text().value_or("");
  run.method = row.text();
  run.north_offset_deg = row.f64();
  run.max_heading_error_deg = row.f64();
  return run;
}
constexpr const char* kRunColumns =
    "r.local_run_id, r.unit_serial, r.station_id, r.state, r.state_detail, r.started_utc_ms, r.ended_utc_ms, "
    "r.software_version, r.git_revision, r.config_text, r.config_sha256, r.operator_name, r.method, "
    "r.north_offset_deg, r.max_heading_error_deg";

std::string calibration_columns(bool with_document) {
  return "k.local_id, k.method, k.fit_status, " + detail::coefficient_list("k.") + ", k.lambda, k.quality_json, " +
         (with_document ? "k.calibration_json, " : "") + "k.source, k.created_utc_ms";
}

}  // namespace

LineData LineStore::line_data() const {
  auto& c = impl_->conn;
  LineData d;
  d.source = name();
  {
    const Result u = c.query_binary(
        "SELECT serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms FROM units ORDER BY serial", Params());
    for (int i = 0; i < u.rows(); ++i) {
      RowReader row(u, i);
      Unit unit;
      unit.serial = row.text();
      unit.model = row.text();
      unit.firmware = row.text();
      unit.first_seen_utc_ms = row.i64();
      unit.last_seen_utc_ms = row.i64();
      d.units.push_back(std::move(unit));
    }
  }
  // The run's own certificate is its earliest source-run one; a replay never stands in for it.
  static const std::string sql =
      "SELECT r.id, s.store_uuid::text, r.local_run_id, r.station_id, r.unit_serial, r.state, r.started_utc_ms, "
      "r.ended_utc_ms, r.max_heading_error_deg, c.local_id IS NOT NULL, " +
      std::string(kCertificateColumns) + ", k.local_id IS NOT NULL, " + calibration_columns(false) +
      " FROM runs r JOIN stores s ON s.id = r.store_id "
      "LEFT JOIN LATERAL (SELECT * FROM certificates c WHERE c.run_id = r.id AND c.source = 'run' "
      "ORDER BY c.local_id LIMIT 1) c ON true "
      "LEFT JOIN calibrations k ON k.id = coalesce(c.calibration_id, (SELECT k2.id FROM calibrations k2 WHERE "
      "k2.run_id = r.id AND k2.source = 'run' ORDER BY k2.local_id LIMIT 1)) "
      "ORDER BY r.started_utc_ms, s.store_uuid, r.local_run_id";
  const Result r = c.query_binary(sql.c_str(), Params());
  d.runs.reserve(static_cast<std::size_t>(r.rows()));
  for (int i = 0; i < r.rows(); ++i) {
    RowReader row(r, i);
    LineRun l;
    l.line_run_id = row.i64();
    l.store_id = row.text();
    l.run_id = row.i64();
    l.station_id = row.text();
    l.unit_serial = row.text();
    l.state = run_state_from_string(row.text());
    l.started_utc_ms = row.i64();
    l.ended_utc_ms = row.i64();
    l.max_heading_error_deg = row.f64();
    const bool has_certificate = row.text() == std::string(1, '\1');
    if (has_certificate) {
      l.certificate = read_certificate(row);
      l.certificate->run_id = l.run_id;
    } else {
      for (int k = 0; k < 14; ++k) row.skip();
    }
    const bool has_calibration = row.text() == std::string(1, '\1');
    if (has_calibration) {
      l.calibration = read_calibration(row, false);
      l.calibration->run_id = l.run_id;
    }
    d.runs.push_back(std::move(l));
  }
  return d;
}

std::optional<RunRecord> LineStore::unit_run(std::string_view serial, std::optional<std::int64_t> line_run_id) const {
  auto& c = impl_->conn;
  const Result pick = c.query(
      "SELECT id FROM runs WHERE unit_serial = $1 AND ($2::bigint IS NULL OR id = $2::bigint) "
      "ORDER BY (state = 'completed') DESC, ended_utc_ms DESC, id DESC LIMIT 1",
      Params().text(serial).optional_integer(line_run_id));
  if (pick.rows() == 0) return std::nullopt;
  const std::int64_t id = pick.integer(0, 0);
  RunRecord rec;
  {
    static const std::string sql =
        "SELECT s.store_uuid::text, " + std::string(kRunColumns) +
        ", st.description, u.model, u.firmware, u.first_seen_utc_ms, u.last_seen_utc_ms FROM runs r "
        "JOIN stores s ON s.id = r.store_id JOIN stations st ON st.station_id = r.station_id "
        "JOIN units u ON u.serial = r.unit_serial WHERE r.id = $1";
    const Result r = c.query_binary(sql.c_str(), Params().integer(id));
    RowReader row(r, 0);
    rec.store_id = row.text();
    const Run& run = rec.run = read_run(row);
    rec.station = Station{run.station_id, row.text()};
    rec.unit.serial = run.unit_serial;
    rec.unit.model = row.text();
    rec.unit.firmware = row.text();
    rec.unit.first_seen_utc_ms = row.i64();
    rec.unit.last_seen_utc_ms = row.i64();
  }
  {
    const Result p = c.query_binary(
        "SELECT phase, idx, commanded_heading_deg, commanded_pitch_deg, commanded_roll_deg, truth_heading_deg, "
        "truth_pitch_deg, truth_roll_deg, settle_time_ms, recorded_utc_ms, sample_count FROM positions "
        "WHERE run_id = $1 ORDER BY phase, idx",
        Params().integer(id));
    for (int i = 0; i < p.rows(); ++i) {
      RowReader row(p, i);
      Position x;
      x.phase = phase_from_string(row.text());
      x.index = row.i32();
      x.commanded_heading_deg = row.f64();
      x.commanded_pitch_deg = row.f64();
      x.commanded_roll_deg = row.f64();
      x.truth_heading_deg = row.f64();
      x.truth_pitch_deg = row.f64();
      x.truth_roll_deg = row.f64();
      x.settle_time_ms = row.f64();
      x.recorded_utc_ms = row.i64();
      x.samples.reserve(static_cast<std::size_t>(std::max(0, row.i32())));
      rec.positions.push_back(std::move(x));
    }
    const Result s = c.query_binary(
        "SELECT phase, idx, sequence, device_time_ms, host_monotonic_ns, mag_x_ut, mag_y_ut, mag_z_ut, accel_x_mps2, "
        "accel_y_mps2, accel_z_mps2, temperature_degc, unit_heading_deg, truth_heading_deg, truth_pitch_deg, "
        "truth_roll_deg FROM samples WHERE run_id = $1 ORDER BY phase, idx, ordinal",
        Params().integer(id));
    std::size_t k = 0;
    for (int i = 0; i < s.rows(); ++i) {
      RowReader row(s, i);
      const Phase phase = phase_from_string(row.text());
      const std::int32_t index = row.i32();
      while (k < rec.positions.size() && (rec.positions[k].phase != phase || rec.positions[k].index != index)) ++k;
      if (k == rec.positions.size())
        throw PgError(PgErrorKind::server, fmt::format("{}: samples of line run {} without their position", name(), id));
      Sample x;
      x.sequence = row.i64();
      x.device_time_ms = row.i64();
      x.host_monotonic_ns = row.i64();
      for (double& v : x.mag_raw_uT) v = row.f64();
      for (double& v : x.accel_raw_mps2) v = row.f64();
      x.temperature_degC = row.f64();
      x.unit_heading_deg = row.opt_f64();
      const auto h = row.opt_f64();
      const auto p = row.opt_f64();
      const auto r = row.opt_f64();
      if (h && p && r) x.truth_deg = std::array<double, 3>{*h, *p, *r};
      rec.positions[k].samples.push_back(x);
    }
    const Result e = c.query_binary(
        "SELECT phase, idx, host_monotonic_ns, heading_deg, pitch_deg, roll_deg FROM encoder_readings "
        "WHERE run_id = $1 ORDER BY phase, idx, ordinal",
        Params().integer(id));
    k = 0;
    for (int i = 0; i < e.rows(); ++i) {
      RowReader row(e, i);
      const Phase phase = phase_from_string(row.text());
      const std::int32_t index = row.i32();
      while (k < rec.positions.size() && (rec.positions[k].phase != phase || rec.positions[k].index != index)) ++k;
      if (k == rec.positions.size())
        throw PgError(PgErrorKind::server,
                      fmt::format("{}: encoder readings of line run {} without their position", name(), id));
      EncoderSample x;
      x.host_monotonic_ns = row.i64();
      x.heading_deg = row.f64();
      x.pitch_deg = row.f64();
      x.roll_deg = row.f64();
      rec.positions[k].encoder_readings.push_back(x);
    }
  }
  {
    static const std::string sql = "SELECT " + calibration_columns(true) +
                                   " FROM calibrations k WHERE k.run_id = $1 ORDER BY k.local_id";
    const Result r = c.query_binary(sql.c_str(), Params().integer(id));
    for (int i = 0; i < r.rows(); ++i) {
      RowReader row(r, i);
      rec.calibrations.push_back(read_calibration(row, true));
      rec.calibrations.back().run_id = rec.run.id;
    }
  }
  {
    static const std::string sql = "SELECT " + std::string(kCertificateColumns) +
                                   " FROM certificates c JOIN calibrations k ON k.id = c.calibration_id "
                                   "WHERE c.run_id = $1 ORDER BY c.local_id";
    const Result r = c.query_binary(sql.c_str(), Params().integer(id));
    for (int i = 0; i < r.rows(); ++i) {
      RowReader row(r, i);
      rec.certificates.push_back(read_certificate(row));
      rec.certificates.back().run_id = rec.run.id;
    }
  }
  {
    const Result r = c.query_binary(
        "SELECT local_id, time_utc_ms, level, kind, detail FROM events WHERE run_id = $1 ORDER BY local_id",
        Params().integer(id));
    for (int i = 0; i < r.rows(); ++i) {
      RowReader row(r, i);
      Event e;
      e.id = row.i64();
      e.run_id = rec.run.id;
      e.time_utc_ms = row.i64();
      e.level = event_level_from_string(row.text());
      e.kind = row.text();
      e.detail = row.text();
      rec.events.push_back(std::move(e));
    }
  }
  return rec;
}

namespace {

/// Steps the rows RunStore's samples digests serialize, in the same order, from PostgreSQL into
/// `sink` (a CanonicalSamples or CanonicalDigests).
template <class Sink>
void canonical_rows(detail::Connection& conn, std::int64_t line_run_id, Sink& sink) {
  const Result r = conn.query_binary(
      "SELECT s.phase, s.idx, p.truth_heading_deg, p.truth_pitch_deg, p.truth_roll_deg, s.sequence, s.device_time_ms, "
      "s.host_monotonic_ns, s.mag_x_ut, s.mag_y_ut, s.mag_z_ut, s.accel_x_mps2, s.accel_y_mps2, s.accel_z_mps2, "
      "s.temperature_degc, s.unit_heading_deg FROM samples s JOIN positions p ON p.run_id = s.run_id AND "
      "p.phase = s.phase AND p.idx = s.idx WHERE s.run_id = $1 ORDER BY s.phase, s.idx, s.ordinal",
      Params().integer(line_run_id));
  db::detail::CanonicalSamples::Row x;
  bool started = false;
  for (int i = 0; i < r.rows(); ++i) {
    RowReader row(r, i);
    const Phase phase = phase_from_string(row.text());
    const std::int32_t index = row.i32();
    if (!started || phase != x.phase || index != x.index) {
      x.ordinal = 0;
      started = true;
    }
    x.phase = phase;
    x.index = index;
    for (double& v : x.truth) v = row.f64();
    x.sequence = row.i64();
    x.device_time_ms = row.i64();
    x.host_monotonic_ns = row.i64();
    for (double& v : x.mag_raw_uT) v = row.f64();
    for (double& v : x.accel_raw_mps2) v = row.f64();
    x.temperature_degC = row.f64();
    x.unit_heading_deg = row.opt_f64();
    sink.add(x);
    ++x.ordinal;
  }
}

}  // namespace

std::string LineStore::samples_sha256(std::int64_t line_run_id) const {
  db::detail::CanonicalSamples canonical(std::nullopt);
  canonical_rows(impl_->conn, line_run_id, canonical);
  return canonical.sha256_hex();
}

SamplesDigests LineStore::samples_digests(std::int64_t line_run_id) const {
  db::detail::CanonicalDigests digests;
  canonical_rows(impl_->conn, line_run_id, digests);
  return digests.digests();
}

namespace {

std::vector<CertifiedRun> read_certified_runs(detail::Connection& conn, std::string_view unit_serial) {
  static const std::string sql = "SELECT r.id, s.store_uuid::text, " + std::string(kRunColumns) + ", " +
                                 std::string(kCertificateColumns) +
                                 " FROM certificates c JOIN calibrations k ON k.id = c.calibration_id "
                                 "JOIN runs r ON r.id = c.run_id JOIN stores s ON s.id = r.store_id "
                                 "WHERE $1 = '' OR r.unit_serial = $1 ORDER BY r.id, c.local_id";
  const Result r = conn.query_binary(sql.c_str(), Params().text(unit_serial));
  std::vector<CertifiedRun> out;
  for (int i = 0; i < r.rows(); ++i) {
    RowReader row(r, i);
    const std::int64_t id = row.i64();
    if (out.empty() || out.back().line_run_id != id) {
      CertifiedRun run;
      run.line_run_id = id;
      run.store_id = row.text();
      run.run = read_run(row);
      run.run_id = run.run.id;
      run.station_id = run.run.station_id;
      run.unit_serial = run.run.unit_serial;
      out.push_back(std::move(run));
    } else {
      for (int k = 0; k < 16; ++k) row.skip();
    }
    out.back().certificates.push_back(read_certificate(row));
    out.back().certificates.back().run_id = out.back().run_id;
  }
  // The calibrations those certificates rest on, in the same run order.
  static const std::string calibrations_sql =
      "SELECT r.id, " + calibration_columns(false) +
      " FROM calibrations k JOIN runs r ON r.id = k.run_id WHERE ($1 = '' OR r.unit_serial = $1) "
      "AND EXISTS (SELECT 1 FROM certificates c WHERE c.calibration_id = k.id) ORDER BY r.id, k.local_id";
  const Result k = conn.query_binary(calibrations_sql.c_str(), Params().text(unit_serial));
  std::size_t at = 0;
  for (int i = 0; i < k.rows(); ++i) {
    RowReader row(k, i);
    const std::int64_t id = row.i64();
    while (at < out.size() && out[at].line_run_id < id) ++at;
    if (at == out.size() || out[at].line_run_id != id) continue;
    out[at].calibrations.push_back(read_calibration(row, false));
    out[at].calibrations.back().run_id = out[at].run_id;
  }
  return out;
}

}  // namespace

std::vector<CertifiedRun> LineStore::certified_runs(std::string_view unit_serial) const {
  // Both queries see one snapshot, so that a sync committing meanwhile cannot part a
  // certificate from its calibration.
  auto& conn = impl_->conn;
  conn.exec("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY");
  try {
    std::vector<CertifiedRun> out = read_certified_runs(conn, unit_serial);
    conn.exec("COMMIT");
    return out;
  } catch (...) {
    conn.rollback_quietly();
    throw;
  }
}

std::vector<IncompleteRun> LineStore::incomplete_runs() const {
  const Result r = impl_->conn.query(
      "SELECT r.id, s.store_uuid, r.local_run_id, r.position_count, coalesce(p.n, 0), r.sample_count, "
      "coalesce(x.n, 0), r.encoder_reading_count, coalesce(e.n, 0) FROM runs r JOIN stores s ON s.id = r.store_id "
      "LEFT JOIN (SELECT run_id, count(*) AS n FROM positions GROUP BY run_id) p ON p.run_id = r.id "
      "LEFT JOIN (SELECT run_id, count(*) AS n FROM samples GROUP BY run_id) x ON x.run_id = r.id "
      "LEFT JOIN (SELECT run_id, count(*) AS n FROM encoder_readings GROUP BY run_id) e ON e.run_id = r.id "
      "WHERE r.position_count <> coalesce(p.n, 0) OR r.sample_count <> coalesce(x.n, 0) "
      "OR r.encoder_reading_count <> coalesce(e.n, 0) ORDER BY r.id",
      Params());
  std::vector<IncompleteRun> out;
  for (int i = 0; i < r.rows(); ++i)
    out.push_back({r.integer(i, 0), r.text(i, 1), r.integer(i, 2), r.integer(i, 3), r.integer(i, 4), r.integer(i, 5),
                   r.integer(i, 6), r.integer(i, 7), r.integer(i, 8)});
  return out;
}

LineCounts LineStore::counts() const {
  const Result r = impl_->conn.query(
      "SELECT (SELECT count(*) FROM stores), (SELECT count(*) FROM stations), (SELECT count(*) FROM units), "
      "(SELECT count(*) FROM runs), (SELECT count(*) FROM positions), (SELECT count(*) FROM samples), "
      "(SELECT count(*) FROM calibrations), (SELECT count(*) FROM certificates), (SELECT count(*) FROM events)",
      Params());
  return {r.integer(0, 0), r.integer(0, 1), r.integer(0, 2), r.integer(0, 3), r.integer(0, 4),
          r.integer(0, 5), r.integer(0, 6), r.integer(0, 7), r.integer(0, 8)};
}

bool LineStore::has_run(std::string_view store_id, RunId run_id) const {
  const Result r = impl_->conn.query(
      "SELECT 1 FROM runs r JOIN stores s ON s.id = r.store_id WHERE s.store_uuid = $1::uuid AND r.local_run_id = $2",
      Params().text(store_id).integer(run_id));
  return r.rows() > 0;
}

}  // namespace compass::db::pg
