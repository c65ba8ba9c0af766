// Schema history. Version 0 is an empty database; each migration i takes version i to i + 1 and
// runs inside the opener's transaction, so a store is never left half-migrated.
#include "schema.hpp"

#include <openssl/rand.h>

#include <functional>
#include <string>

#include "compass/db/run_store.hpp"

namespace compass::db::detail {

const std::vector<std::string>& calibration_coefficient_columns() {
  static const std::vector<std::string> columns = [] {
    std::vector<std::string> c;
    for (const char* sensor : {"mag", "accel"}) {
      for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) c.push_back(std::string(sensor) + "_m" + std::to_string(r) + std::to_string(k));
      const char* unit = std::string(sensor) == "mag" ? "uT" : "mps2";
      for (const char* axis : {"x", "y", "z"}) c.push_back(std::string(sensor) + "_offset_" + axis + "_" + unit);
    }
    return c;
  }();
  return columns;
}

std::vector<std::string> required_tables(int version) {
  std::vector<std::string> tables = {"stations", "units",        "runs",         "positions",
                                     "samples",  "calibrations", "certificates", "events"};
  if (version >= 3) tables.push_back("store_identity");
  if (version >= 5) tables.push_back("encoder_readings");
  return tables;
}

std::string new_store_uuid() {
  unsigned char b[16];
  if (RAND_bytes(b, sizeof b) != 1)
    throw DbError(DbErrorKind::invalid_argument, "cannot draw a random store identity (OpenSSL RAND_bytes)");
  b[6] = static_cast<unsigned char>((b[6] & 0x0F) | 0x40);  // version 4
  b[8] = static_cast<unsigned char>((b[8] & 0x3F) | 0x80);  // RFC 4122 variant
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out;
  for (int i = 0; i < 16; ++i) {
    if (i == 4 || i == 6 || i == 8 || i == 10) out.push_back('-');
    out.push_back(kHex[b[i] >> 4]);
    out.push_back(kHex[b[i] & 0xF]);
  }
  return out;
}

namespace {

std::string schema_v1() {
  std::string coefficients;
  for (const auto& c : calibration_coefficient_columns()) coefficients += "  " + c + " REAL NOT NULL,\n";
  return R"sql(
CREATE TABLE stations (
  id INTEGER PRIMARY KEY,
  station_id TEXT NOT NULL UNIQUE,
  description TEXT NOT NULL DEFAULT '',
  created_utc_ms INTEGER NOT NULL
);
CREATE TABLE units (
  id INTEGER PRIMARY KEY,
  serial TEXT NOT NULL UNIQUE CHECK (length(serial) > 0),
  model TEXT NOT NULL DEFAULT '',
  firmware TEXT NOT NULL DEFAULT '',
  first_seen_utc_ms INTEGER NOT NULL,
  last_seen_utc_ms INTEGER NOT NULL
);
CREATE TABLE runs (
  id INTEGER PRIMARY KEY,
  unit_id INTEGER NOT NULL REFERENCES units(id),
  station_id INTEGER NOT NULL REFERENCES stations(id),
  state TEXT NOT NULL CHECK (state IN ('running','interrupted','completed','failed','aborted')),
  state_detail TEXT NOT NULL DEFAULT '',
  started_utc_ms INTEGER NOT NULL,
  ended_utc_ms INTEGER,
  software_version TEXT NOT NULL,
  git_revision TEXT NOT NULL,
  config_text TEXT NOT NULL,
  config_sha256 TEXT NOT NULL,
  operator_name TEXT,
  method TEXT NOT NULL DEFAULT '',
  north_offset_deg REAL NOT NULL,
  max_heading_error_deg REAL NOT NULL
);
CREATE INDEX runs_by_unit ON runs(unit_id, id);
CREATE TABLE positions (
  id INTEGER PRIMARY KEY,
  run_id INTEGER NOT NULL REFERENCES runs(id),
  phase TEXT NOT NULL CHECK (phase IN ('calibration','verification')),
  idx INTEGER NOT NULL CHECK (idx >= 0),
  commanded_heading_deg REAL NOT NULL,
  commanded_pitch_deg REAL NOT NULL,
  commanded_roll_deg REAL NOT NULL,
  truth_heading_deg REAL NOT NULL,
  truth_pitch_deg REAL NOT NULL,
  truth_roll_deg REAL NOT NULL,
  settle_time_ms REAL NOT NULL,
  recorded_utc_ms INTEGER NOT NULL,
  sample_count INTEGER NOT NULL,
  UNIQUE (run_id, phase, idx)
);
CREATE TABLE samples (
  position_id INTEGER NOT NULL REFERENCES positions(id),
  ordinal INTEGER NOT NULL,
  sequence INTEGER NOT NULL,
  device_time_ms INTEGER NOT NULL,
  host_monotonic_ns INTEGER NOT NULL,
  mag_x_uT REAL NOT NULL,
  mag_y_uT REAL NOT NULL,
  mag_z_uT REAL NOT NULL,
  accel_x_mps2 REAL NOT NULL,
  accel_y_mps2 REAL NOT NULL,
  accel_z_mps2 REAL NOT NULL,
  temperature_degC REAL NOT NULL,
  unit_heading_deg REAL,
  PRIMARY KEY (position_id, ordinal)
) WITHOUT ROWID;
CREATE TABLE calibrations (
  id INTEGER PRIMARY KEY,
  run_id INTEGER NOT NULL REFERENCES runs(id),
  method TEXT NOT NULL,
  fit_status TEXT NOT NULL,
)sql" + coefficients +
         R"sql(  lambda REAL,
  quality_json TEXT NOT NULL,
  calibration_json TEXT NOT NULL,
  source TEXT NOT NULL CHECK (source IN ('run','replay')),
  created_utc_ms INTEGER NOT NULL
);
CREATE INDEX calibrations_by_run ON calibrations(run_id, id);
CREATE TABLE certificates (
  id INTEGER PRIMARY KEY,
  run_id INTEGER NOT NULL REFERENCES runs(id),
  calibration_id INTEGER NOT NULL REFERENCES calibrations(id),
  verdict TEXT NOT NULL CHECK (verdict IN ('pass','fail')),
  limit_deg REAL NOT NULL,
  peak_error_deg REAL NOT NULL,
  rms_error_deg REAL NOT NULL,
  mean_error_deg REAL NOT NULL,
  samples_sha256 TEXT NOT NULL CHECK (length(samples_sha256) = 64),
  detail_json TEXT NOT NULL,
  source TEXT NOT NULL CHECK (source IN ('run','replay')),
  created_utc_ms INTEGER NOT NULL
);
CREATE INDEX certificates_by_run ON certificates(run_id, id);
CREATE TABLE events (
  id INTEGER PRIMARY KEY,
  run_id INTEGER REFERENCES runs(id),
  time_utc_ms INTEGER NOT NULL,
  level TEXT NOT NULL CHECK (level IN ('debug','info','warning','error')),
  kind TEXT NOT NULL,
  detail TEXT NOT NULL DEFAULT ''
);
CREATE INDEX events_by_run ON events(run_id, id);

-- Recorded evidence is append-only: nothing updates or deletes a reading, a calibration or a
-- certificate once written.
CREATE TRIGGER samples_no_update BEFORE UPDATE ON samples
  BEGIN SELECT RAISE(ABORT, 'recorded samples are immutable'); END;
CREATE TRIGGER samples_no_delete BEFORE DELETE ON samples
  BEGIN SELECT RAISE(ABORT, 'recorded samples are immutable'); END;
CREATE TRIGGER positions_no_update BEFORE UPDATE ON positions
  BEGIN SELECT RAISE(ABORT, 'recorded positions are immutable'); END;
CREATE TRIGGER positions_no_delete BEFORE DELETE ON positions
  BEGIN SELECT RAISE(ABORT, 'recorded positions are immutable'); END;
CREATE TRIGGER calibrations_no_update BEFORE UPDATE ON calibrations
  BEGIN SELECT RAISE(ABORT, 'stored calibrations are immutable'); END;
CREATE TRIGGER calibrations_no_delete BEFORE DELETE ON calibrations
  BEGIN SELECT RAISE(ABORT, 'stored calibrations are immutable'); END;
CREATE TRIGGER certificates_no_update BEFORE UPDATE ON certificates
  BEGIN SELECT RAISE(ABORT, 'stored certificates are immutable'); END;
CREATE TRIGGER certificates_no_delete BEFORE DELETE ON certificates
  BEGIN SELECT RAISE(ABORT, 'stored certificates are immutable'); END;
)sql";
}

// Version 2: what signing a certificate needs, and one calibration and one certificate of its
// own per run. The new columns are nullable: unsigned certificates and every row of a version-1
// store have none. The one-per-run rules are triggers, not unique indexes, because a version-1
// store may already hold a second 'run' row (nothing prevented its INSERT): such rows are kept
// as they are (evidence is never rewritten), the earliest is the run's own, and only new rows
// are refused.
constexpr const char* kSchemaV2 = R"sql(
ALTER TABLE certificates ADD COLUMN payload TEXT;
ALTER TABLE certificates ADD COLUMN signature BLOB
  CHECK (signature IS NULL OR (typeof(signature) = 'blob' AND length(signature) = 64));
ALTER TABLE certificates ADD COLUMN key_fingerprint TEXT
  CHECK (key_fingerprint IS NULL OR length(key_fingerprint) BETWEEN 1 AND 128);

CREATE TRIGGER calibrations_one_per_run BEFORE INSERT ON calibrations
  WHEN NEW.source = 'run' AND EXISTS (SELECT 1 FROM calibrations WHERE run_id = NEW.run_id AND source = 'run')
  BEGIN SELECT RAISE(ABORT, 'a run has one calibration of its own'); END;
CREATE TRIGGER certificates_one_per_run BEFORE INSERT ON certificates
  WHEN NEW.source = 'run' AND EXISTS (SELECT 1 FROM certificates WHERE run_id = NEW.run_id AND source = 'run')
  BEGIN SELECT RAISE(ABORT, 'a run has one certificate of its own'); END;
CREATE TRIGGER certificates_rest_on_their_run BEFORE INSERT ON certificates
  WHEN NOT EXISTS (SELECT 1 FROM calibrations WHERE id = NEW.calibration_id AND run_id = NEW.run_id
                   AND (NEW.source = 'replay' OR source = 'run'))
  BEGIN SELECT RAISE(ABORT, 'a certificate rests on a calibration of its run, a run certificate on the run calibration'); END;
CREATE TRIGGER certificates_signed_whole BEFORE INSERT ON certificates
  WHEN (NEW.signature IS NULL) <> (NEW.key_fingerprint IS NULL) OR (NEW.signature IS NOT NULL AND NEW.payload IS NULL)
  BEGIN SELECT RAISE(ABORT, 'a signature goes with its payload and its key fingerprint'); END;
)sql";

// Version 3: the store's identity, a random UUID drawn once when the store is created (or
// migrated to version 3) and never changed: with the store's run ids it is the natural key of
// every run copied to the line-wide PostgreSQL store (docs/line-store.md). A copy of the file
// is the same store.
constexpr const char* kSchemaV3 = R"sql(
CREATE TABLE store_identity (
  id INTEGER PRIMARY KEY CHECK (id = 1),
  store_uuid TEXT NOT NULL CHECK (length(store_uuid) = 36),
  created_utc_ms INTEGER NOT NULL
);
CREATE TRIGGER store_identity_no_update BEFORE UPDATE ON store_identity
  BEGIN SELECT RAISE(ABORT, 'a run store keeps its identity'); END;
CREATE TRIGGER store_identity_no_delete BEFORE DELETE ON store_identity
  BEGIN SELECT RAISE(ABORT, 'a run store keeps its identity'); END;
)sql";

// Version 4: the guard band a certificate was judged with and whether its unit was marginal
// (docs/certificates.md). Both NULL for every earlier row and when no guard band is configured,
// so the payload rebuilt from an earlier row is the one that was signed.
constexpr const char* kSchemaV4 = R"sql(
ALTER TABLE certificates ADD COLUMN guard_band_deg REAL CHECK (guard_band_deg IS NULL OR guard_band_deg >= 0);
ALTER TABLE certificates ADD COLUMN marginal INTEGER
  CHECK ((marginal IS NULL) = (guard_band_deg IS NULL) AND (marginal IS NULL OR marginal IN (0, 1)));
)sql";

// Version 5: samples taken on the move (the sweep calibration). Each such sample carries its own
// truth, the encoder attitude interpolated at its time of validity; the ring's raw encoder
// readings are kept beside it, so the truths can be recomputed (e.g. with another latency).
// The columns are nullable: stop-and-go samples, and every row of an older store, take their
// position's truth.
constexpr const char* kSchemaV5 = R"sql(
ALTER TABLE samples ADD COLUMN truth_heading_deg REAL;
ALTER TABLE samples ADD COLUMN truth_pitch_deg REAL;
ALTER TABLE samples ADD COLUMN truth_roll_deg REAL;
CREATE TABLE encoder_readings (
  position_id INTEGER NOT NULL REFERENCES positions(id),
  ordinal INTEGER NOT NULL,
  host_monotonic_ns INTEGER NOT NULL,
  heading_deg REAL NOT NULL,
  pitch_deg REAL NOT NULL,
  roll_deg REAL NOT NULL,
  PRIMARY KEY (position_id, ordinal)
) WITHOUT ROWID;
CREATE TRIGGER encoder_readings_no_update BEFORE UPDATE ON encoder_readings
  BEGIN SELECT RAISE(ABORT, 'recorded encoder readings are immutable'); END;
CREATE TRIGGER encoder_readings_no_delete BEFORE DELETE ON encoder_readings
  BEGIN SELECT RAISE(ABORT, 'recorded encoder readings are immutable'); END;
)sql";

void migrate_to_v3(const Connection& c) {
  c.exec(kSchemaV3);
  Statement s(c, "INSERT INTO store_identity (id, store_uuid, created_utc_ms) VALUES (1, ?1, ?2)", false);
  s.bind(1, new_store_uuid());
  s.bind(2, now_utc_ms());
  s.run();
}

}  // namespace

void migrate(const Connection& connection, int from_version, int to_version) {
  // migrations[i] takes the schema from version i to i + 1.
  const std::vector<std::function<void(const Connection&)>> migrations = {
      [](const Connection& c) { c.exec(schema_v1().c_str()); },
      [](const Connection& c) { c.exec(kSchemaV2); },
      [](const Connection& c) { migrate_to_v3(c); },
      [](const Connection& c) { c.exec(kSchemaV4); },
      [](const Connection& c) { c.exec(kSchemaV5); },
  };
  static_assert(kSchemaVersion == 5, "add the migration for the new schema version");
  for (int v = from_version; v < to_version; ++v) {
    migrations.at(static_cast<std::size_t>(v))(connection);
    connection.exec(("PRAGMA user_version = " + std::to_string(v + 1)).c_str());
  }
  connection.exec(("PRAGMA application_id = " + std::to_string(kApplicationId)).c_str());
}

}  // namespace compass::db::detail
