// The line-wide store: every station's finished runs in one PostgreSQL database, read by the
// line view, verify and export across all stations (docs/line-store.md).
//
// Flow: station stores (SQLite, each the station's durable journal) -> Replicator::sync_once
// (replicator.hpp), one PostgreSQL transaction per run keyed by (store identity, run id) ->
// LineStore readers -> report / verify / export. The schema has a version table and
// migrations like the station store's; a database with other tables and no line store, or one
// of a newer schema, is refused before anything is written. Recorded rows are never updated or
// deleted (triggers). libpq is loaded at first use (docs/line-store.md, "Linking"), so a
// program that never connects does not load it.
//
// Thread-safety: a LineStore is one connection; use it from one thread at a time.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "compass/db/pg/error.hpp"
#include "compass/db/run_record.hpp"

namespace compass::db::pg {

/// Schema version of the line store this build writes; older ones are migrated by writers.
inline constexpr int kLineSchemaVersion = 3;
/// The application the version table names.
inline constexpr const char* kLineApplication = "compass-rig line store";

/// Rows of each kind in the line store (tests, benchmark, sync's summary).
struct LineCounts {
  std::int64_t stores = 0, stations = 0, units = 0, runs = 0, positions = 0, samples = 0, calibrations = 0,
               certificates = 0, events = 0;
};

/// A copied run whose rows are not what sync recorded with it (verify --pg).
struct IncompleteRun {
  std::int64_t line_run_id = 0;
  std::string store_id;
  RunId run_id = 0;
  std::int64_t positions_expected = 0, positions_found = 0, samples_expected = 0, samples_found = 0;
  std::int64_t encoder_readings_expected = 0, encoder_readings_found = 0;  ///< a sweep run's rings
};

/// A copied run with every certificate it has and what they rest on (verify --pg).
struct CertifiedRun {
  std::int64_t line_run_id = 0;
  std::string store_id;
  RunId run_id = 0;
  std::string station_id;
  std::string unit_serial;
  Run run;                                ///< the run's row as recorded (id: its id in the station store)
  std::vector<Certificate> certificates;  ///< oldest first (ids as in the station store)
  std::vector<Calibration> calibrations;  ///< those the certificates rest on, oldest first (ids as in the station store)
};

class LineStore {
 public:
  enum class Mode {
    read_write,  ///< creates the line store in an empty database, migrates an older one (sync)
    read_only,   ///< refuses a database without a line store, never changes anything
  };

  /// Connects with a libpq connection string or URI ("host=/run/pg dbname=line",
  /// "postgresql://line@host/line") and checks (read_write: creates or migrates) the schema.
  /// Throws PgError (connection, authentication, foreign_database, schema_too_new, no_line_store).
  static LineStore connect(const std::string& conninfo, Mode mode = Mode::read_only);

  LineStore(LineStore&&) noexcept;
  LineStore& operator=(LineStore&&) noexcept;
  ~LineStore();

  /// How messages and pages name it: "line store DB on HOST:PORT" (no credentials).
  const std::string& name() const noexcept;
  int schema_version() const;

  /// Every run of the line with its own certificate (a replay never stands in for it) and
  /// calibration (LineData::runs by start time), and every unit.
  LineData line_data() const;
  /// A unit's run with all its rows: `line_run_id` (that run, which must be the unit's), else
  /// the unit's latest completed run by end time, else its latest run. None: the unit has no run
  /// here (or that run is another unit's).
  std::optional<RunRecord> unit_run(std::string_view serial, std::optional<std::int64_t> line_run_id = {}) const;
  /// The canonical samples SHA-256 of a copied run (RunStore::samples_sha256, the same bytes):
  /// computed from the rows in PostgreSQL.
  std::string samples_sha256(std::int64_t line_run_id) const;
  /// The three samples digests of a copied run (RunStore::samples_digests, the same bytes).
  SamplesDigests samples_digests(std::int64_t line_run_id) const;
  /// Every run with at least one certificate, of one unit (all if `unit_serial` is empty), by
  /// line run number.
  std::vector<CertifiedRun> certified_runs(std::string_view unit_serial = {}) const;
  /// Every run whose positions or samples differ in number from what sync copied with it.
  std::vector<IncompleteRun> incomplete_runs() const;
  LineCounts counts() const;
  /// Whether the line store holds run `run_id` of store `store_id`.
  bool has_run(std::string_view store_id, RunId run_id) const;

  struct Impl;

 private:
  explicit LineStore(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
  friend class Replicator;
};

}  // namespace compass::db::pg
