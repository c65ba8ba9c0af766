// Whole runs and the line view's rows, as they move between a station's run store and the
// line-wide PostgreSQL store (compass/db/pg/line_store.hpp).
//
// A RunRecord is everything recorded about one run: station, unit, run, positions with their
// samples, calibrations, certificates and events. Sync copies it from a station store to the
// line store; the line store hands one back for a unit's page or export, which then reads it
// through an in-memory RunStore (RunStore::import_run) with the same code as a station's run.
// A LineData is what the line view needs of every run, from either kind of store.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include "compass/db/run_store.hpp"

namespace compass::db {

struct RunRecord {
  std::string store_id;  ///< identity of the station store it was recorded in (RunStore::store_id)
  Station station;
  Unit unit;
  Run run;
  std::vector<Position> positions;        ///< both phases, (phase, index) order, with samples
  std::vector<Calibration> calibrations;  ///< oldest first
  std::vector<Certificate> certificates;  ///< oldest first
  std::vector<Event> events;              ///< oldest first
};

/// Everything about `run` in `store` (DbError not_found for an unknown run). Certificates are
/// read before calibrations, so every certificate's calibration is among them even while a
/// replay adds rows.
RunRecord read_run_record(const RunStore& store, RunId run);

/// One run as the line view sees it.
struct LineRun {
  std::string store_id;           ///< station store the run was recorded in
  RunId run_id = 0;               ///< its id there
  std::int64_t line_run_id = 0;   ///< its number in the line-wide store; 0 when read from a station store
  std::string station_id;
  std::string unit_serial;
  RunState state = RunState::running;
  std::int64_t started_utc_ms = 0;
  std::optional<std::int64_t> ended_utc_ms;
  double max_heading_error_deg = 0.0;
  /// The run's own certificate (source run); a replay never stands in for it.
  std::optional<Certificate> certificate;
  /// The calibration it rests on, else the run's own (calibration_json left empty).
  std::optional<Calibration> calibration;
  /// Whether the samples still hash to the certificate's samples_sha256; none: not checked.
  std::optional<bool> samples_match;
};

struct LineData {
  std::string source;          ///< how the pages name the store(s): a file, or "PostgreSQL DB on HOST"
  std::vector<Unit> units;     ///< by serial
  std::vector<LineRun> runs;   ///< every run, by start time, then store and id
};

/// The line data of one station store. With `check_samples`, every certified run's samples are
/// hashed again (samples_match); that is most of the time it takes.
LineData read_line_data(const RunStore& store, const std::string& source, bool check_samples = true);

}  // namespace compass::db
