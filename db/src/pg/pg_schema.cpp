// The line store's schema in PostgreSQL: a version table naming the application, migration i
// taking version i to i + 1 in one transaction, and the refusals (a database holding other
// tables, a newer schema) before anything is written (docs/line-store.md, "Schema").
#include "pg_schema.hpp"

#include <string>
#include <vector>

#include <fmt/format.h>

#include "compass/db/pg/line_store.hpp"

namespace compass::db::pg::detail {

namespace {

// Natural keys: a store by its identity (stores.store_uuid), a run by (store, its id in the
// store), a calibration, certificate or event by (store, its id in the store). Enumerations
// as enum types with the station store's names. Samples are keyed by (run, phase, index,
// ordinal) so that both COPY streams of a run are written without waiting for generated ids;
// their reference to the position is not declared as a foreign key (checking it for every
// sample would double the copy time; only sync writes them, with their position, in the run's
// transaction).
constexpr const char* kSchemaV1 = R"sql(
CREATE TYPE run_state AS ENUM ('running', 'interrupted', 'completed', 'failed', 'aborted');
CREATE TYPE phase AS ENUM ('calibration', 'verification');
CREATE TYPE record_source AS ENUM ('run', 'replay');
CREATE TYPE verdict AS ENUM ('pass', 'fail');
CREATE TYPE event_level AS ENUM ('debug', 'info', 'warning', 'error');

CREATE TABLE stores (
  id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  store_uuid uuid NOT NULL UNIQUE,
  last_path text NOT NULL,
  first_synced_utc_ms bigint NOT NULL,
  last_synced_utc_ms bigint NOT NULL
);
CREATE TABLE stations (
  station_id text PRIMARY KEY,
  description text NOT NULL DEFAULT ''
);
CREATE TABLE units (
  serial text PRIMARY KEY CHECK (serial <> ''),
  model text NOT NULL DEFAULT '',
  firmware text NOT NULL DEFAULT '',
  first_seen_utc_ms bigint NOT NULL,
  last_seen_utc_ms bigint NOT NULL
);
CREATE TABLE runs (
  id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  store_id bigint NOT NULL REFERENCES stores(id),
  local_run_id bigint NOT NULL,
  unit_serial text NOT NULL REFERENCES units(serial),
  station_id text NOT NULL REFERENCES stations(station_id),
  state run_state NOT NULL CHECK (state IN ('completed', 'failed', 'aborted')),
  state_detail text NOT NULL,
  started_utc_ms bigint NOT NULL,
  ended_utc_ms bigint NOT NULL,
  software_version text NOT NULL,
  git_revision text NOT NULL,
  config_text text NOT NULL,
  config_sha256 text NOT NULL,
  operator_name text,
  method text NOT NULL,
  north_offset_deg double precision NOT NULL,
  max_heading_error_deg double precision NOT NULL,
  position_count integer NOT NULL,
  sample_count bigint NOT NULL,
  synced_utc_ms bigint NOT NULL,
  UNIQUE (store_id, local_run_id)
);
CREATE INDEX runs_by_station_time ON runs (station_id, ended_utc_ms);
CREATE INDEX runs_by_unit_time ON runs (unit_serial, ended_utc_ms);
CREATE INDEX runs_by_end ON runs (ended_utc_ms);
CREATE TABLE positions (
  run_id bigint NOT NULL REFERENCES runs(id),
  phase phase NOT NULL,
  idx integer NOT NULL CHECK (idx >= 0),
  commanded_heading_deg double precision NOT NULL,
  commanded_pitch_deg double precision NOT NULL,
  commanded_roll_deg double precision NOT NULL,
  truth_heading_deg double precision NOT NULL,
  truth_pitch_deg double precision NOT NULL,
  truth_roll_deg double precision NOT NULL,
  settle_time_ms double precision NOT NULL,
  recorded_utc_ms bigint NOT NULL,
  sample_count integer NOT NULL,
  PRIMARY KEY (run_id, phase, idx)
);
CREATE TABLE samples (
  run_id bigint NOT NULL,
  phase phase NOT NULL,
  idx integer NOT NULL,
  ordinal integer NOT NULL,
  sequence bigint NOT NULL,
  device_time_ms bigint NOT NULL,
  host_monotonic_ns bigint NOT NULL,
  mag_x_ut double precision NOT NULL,
  mag_y_ut double precision NOT NULL,
  mag_z_ut double precision NOT NULL,
  accel_x_mps2 double precision NOT NULL,
  accel_y_mps2 double precision NOT NULL,
  accel_z_mps2 double precision NOT NULL,
  temperature_degc double precision NOT NULL,
  unit_heading_deg double precision,
  PRIMARY KEY (run_id, phase, idx, ordinal)
);
CREATE TABLE calibrations (
  id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  store_id bigint NOT NULL REFERENCES stores(id),
  local_id bigint NOT NULL,
  run_id bigint NOT NULL REFERENCES runs(id),
  method text NOT NULL,
  fit_status text NOT NULL,
  mag_m00 double precision NOT NULL, mag_m01 double precision NOT NULL, mag_m02 double precision NOT NULL,
  mag_m10 double precision NOT NULL, mag_m11 double precision NOT NULL, mag_m12 double precision NOT NULL,
  mag_m20 double precision NOT NULL, mag_m21 double precision NOT NULL, mag_m22 double precision NOT NULL,
  mag_offset_x_ut double precision NOT NULL, mag_offset_y_ut double precision NOT NULL,
  mag_offset_z_ut double precision NOT NULL,
  accel_m00 double precision NOT NULL, accel_m01 double precision NOT NULL, accel_m02 double precision NOT NULL,
  accel_m10 double precision NOT NULL, accel_m11 double precision NOT NULL, accel_m12 double precision NOT NULL,
  accel_m20 double precision NOT NULL, accel_m21 double precision NOT NULL, accel_m22 double precision NOT NULL,
  accel_offset_x_mps2 double precision NOT NULL, accel_offset_y_mps2 double precision NOT NULL,
  accel_offset_z_mps2 double precision NOT NULL,
  lambda double precision,
  quality_json text NOT NULL,
  calibration_json text NOT NULL,
  source record_source NOT NULL,
  created_utc_ms bigint NOT NULL,
  UNIQUE (store_id, local_id)
);
CREATE INDEX calibrations_by_run ON calibrations (run_id, local_id);
CREATE TABLE certificates (
  id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  store_id bigint NOT NULL REFERENCES stores(id),
  local_id bigint NOT NULL,
  run_id bigint NOT NULL REFERENCES runs(id),
  calibration_id bigint NOT NULL REFERENCES calibrations(id),
  verdict verdict NOT NULL,
  limit_deg double precision NOT NULL,
  peak_error_deg double precision NOT NULL,
  rms_error_deg double precision NOT NULL,
  mean_error_deg double precision NOT NULL,
  samples_sha256 text NOT NULL,
  detail_json text NOT NULL,
  source record_source NOT NULL,
  created_utc_ms bigint NOT NULL,
  payload text,
  signature bytea,
  key_fingerprint text,
  UNIQUE (store_id, local_id)
);
CREATE INDEX certificates_by_run ON certificates (run_id, local_id);
CREATE TABLE events (
  id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  store_id bigint NOT NULL REFERENCES stores(id),
  local_id bigint NOT NULL,
  run_id bigint REFERENCES runs(id),
  time_utc_ms bigint NOT NULL,
  level event_level NOT NULL,
  kind text NOT NULL,
  detail text NOT NULL,
  UNIQUE (store_id, local_id)
);
CREATE INDEX events_by_run ON events (run_id, local_id);

-- Recorded evidence is never changed: no UPDATE, DELETE or TRUNCATE of runs and their rows.
CREATE FUNCTION compass_refuse_change() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
  RAISE EXCEPTION 'recorded % rows are immutable in the compass-rig line store', TG_TABLE_NAME
    USING ERRCODE = 'integrity_constraint_violation';
END $$;
)sql";

const std::vector<std::string> kImmutableTables = {"runs", "positions", "samples", "calibrations", "certificates",
                                                   "events"};

std::string immutability_triggers() {
  std::string sql;
  for (const auto& t : kImmutableTables)
    sql += fmt::format(
        "CREATE TRIGGER {0}_immutable BEFORE UPDATE OR DELETE ON {0} FOR EACH ROW EXECUTE FUNCTION "
        "compass_refuse_change();\n"
        "CREATE TRIGGER {0}_no_truncate BEFORE TRUNCATE ON {0} FOR EACH STATEMENT EXECUTE FUNCTION "
        "compass_refuse_change();\n",
        t);
  return sql;
}

// Version 2: a certificate's guard band and marginal mark, as in the station store's version 4.
constexpr const char* kSchemaV2 = R"sql(
ALTER TABLE certificates ADD COLUMN guard_band_deg double precision;
ALTER TABLE certificates ADD COLUMN marginal boolean;
)sql";

// Version 3: a sweep run's samples with their own truths and its rings' encoder readings (as
// the station store's version 5), and the samples' primary key replaced by a plain index on the
// run. A run's rows are written only by the one transaction that inserted its run row (the
// run's key, unique, decides), so rows of a run cannot be copied twice and need no key of their
// own; the unique four-column index cost nearly half of the server's time per sample. A run's
// rows are read by run (the unit page, verify --pg): a B-tree on run_id alone, whose equal keys
// PostgreSQL stores once per leaf page. (A BRIN index is cheaper still to keep, but the block
// ranges a bulk copy fills stay unsummarized until a vacuum, and an unsummarized range matches
// every run: right after a sync, reading one run scanned the whole table.)
constexpr const char* kSchemaV3 = R"sql(
ALTER TABLE samples ADD COLUMN truth_heading_deg double precision;
ALTER TABLE samples ADD COLUMN truth_pitch_deg double precision;
ALTER TABLE samples ADD COLUMN truth_roll_deg double precision;
ALTER TABLE samples DROP CONSTRAINT samples_pkey;
CREATE INDEX samples_by_run ON samples (run_id);
CREATE TABLE encoder_readings (
  run_id bigint NOT NULL REFERENCES runs(id),
  phase phase NOT NULL,
  idx integer NOT NULL,
  ordinal integer NOT NULL,
  host_monotonic_ns bigint NOT NULL,
  heading_deg double precision NOT NULL,
  pitch_deg double precision NOT NULL,
  roll_deg double precision NOT NULL
);
CREATE INDEX encoder_readings_by_run ON encoder_readings (run_id);
ALTER TABLE runs ADD COLUMN encoder_reading_count bigint NOT NULL DEFAULT 0;
CREATE TRIGGER encoder_readings_immutable BEFORE UPDATE OR DELETE ON encoder_readings FOR EACH ROW
  EXECUTE FUNCTION compass_refuse_change();
CREATE TRIGGER encoder_readings_no_truncate BEFORE TRUNCATE ON encoder_readings FOR EACH STATEMENT
  EXECUTE FUNCTION compass_refuse_change();
)sql";

void migrate(Connection& c, int from) {
  // migrations[i] takes the schema from version i to i + 1.
  static_assert(kLineSchemaVersion == 3, "add the migration for the new line schema version");
  for (int v = from; v < kLineSchemaVersion; ++v) {
    if (v == 0) {
      c.exec(kSchemaV1);
      c.exec(immutability_triggers().c_str());
    }
    if (v == 1) c.exec(kSchemaV2);
    if (v == 2) c.exec(kSchemaV3);
  }
  c.exec("CREATE TABLE IF NOT EXISTS compass_line_store (application text NOT NULL, version integer NOT NULL, "
         "migrated_utc_ms bigint NOT NULL)");
  c.exec("DELETE FROM compass_line_store");
  c.query("INSERT INTO compass_line_store (application, version, migrated_utc_ms) VALUES ($1, $2, $3)",
          Params().text(kLineApplication).integer(kLineSchemaVersion).integer(now_utc_ms()));
}

struct Found {
  bool ours = false;
  int version = 0;
  std::int64_t other_tables = 0;
};

Found look(Connection& c) {
  Found f;
  const Result has = c.exec("SELECT to_regclass('compass_line_store') IS NOT NULL");
  if (has.text(0, 0) == "t") {
    const Result v = c.exec("SELECT application, version FROM compass_line_store");
    if (v.rows() != 1 || v.text(0, 0) != kLineApplication) {
      f.other_tables = -1;  // a version table of something else
      return f;
    }
    f.ours = true;
    f.version = static_cast<int>(v.integer(0, 1));
    return f;
  }
  const Result n = c.exec(
      "SELECT count(*) FROM pg_catalog.pg_class k JOIN pg_catalog.pg_namespace n ON n.oid = k.relnamespace "
      "WHERE k.relkind IN ('r', 'p', 'v', 'm', 'f') AND n.nspname NOT IN ('pg_catalog', 'information_schema') "
      "AND n.nspname NOT LIKE 'pg\\_toast%' AND n.nspname NOT LIKE 'pg\\_temp%'");
  f.other_tables = n.integer(0, 0);
  return f;
}

void refuse(const Connection& c, const Found& f) {
  if (!f.ours && f.other_tables != 0)
    throw PgError(PgErrorKind::foreign_database,
                  f.other_tables < 0
                      ? c.name() + ": the database's compass_line_store table names another application; refusing "
                                   "to use it as a line store (nothing was changed)"
                      : fmt::format("{}: the database holds {} table(s) of another application and no compass-rig "
                                    "line store; refusing to use it (nothing was changed; give an empty database)",
                                    c.name(), f.other_tables));
  if (f.ours && f.version > kLineSchemaVersion)
    throw PgError(PgErrorKind::schema_too_new,
                  fmt::format("{}: line store schema version {} is newer than this compass-rig supports ({}); use a "
                              "newer compass-rig (nothing was changed)",
                              c.name(), f.version, kLineSchemaVersion));
}

}  // namespace

int ensure_schema(Connection& c, bool writable) {
  Found f = look(c);
  refuse(c, f);
  if (f.ours && f.version == kLineSchemaVersion) return f.version;
  if (!writable)
    throw PgError(PgErrorKind::no_line_store,
                  f.ours ? fmt::format("{}: line store schema version {} is older than this compass-rig's ({}); "
                                       "compass-rig sync migrates it",
                                       c.name(), f.version, kLineSchemaVersion)
                         : c.name() + ": the database holds no line store yet (compass-rig sync creates it)");
  // One creator at a time: a session lock taken before the transaction begins, so that the
  // transaction's start sees (through fresh catalog caches) what a writer that held the lock
  // before committed; then look again.
  c.exec("SELECT pg_advisory_lock(1129140307)");  // 0x434D5053, "CMPS"
  try {
    c.exec("BEGIN");
    f = look(c);
    refuse(c, f);
    if (!f.ours || f.version < kLineSchemaVersion) migrate(c, f.ours ? f.version : 0);
    c.exec("COMMIT");
  } catch (...) {
    c.rollback_quietly();
    try {
      c.exec("SELECT pg_advisory_unlock(1129140307)");
    } catch (...) {
    }
    throw;
  }
  c.exec("SELECT pg_advisory_unlock(1129140307)");
  return kLineSchemaVersion;
}

}  // namespace compass::db::pg::detail
