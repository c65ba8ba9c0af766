// The station controller of `run` and `demo`: one unit, one run, from connecting the devices to
// the certificate, on the station engine (station/engine.hpp; docs/station.md).
//
// Flow (docs/station.md): connect the turntable, the encoder and the unit; check the unit's
// identity against the serial the operator gave; clear a latched fault and home the table;
// keep the table's heartbeat alive on its own connection for the whole run. Calibration phase:
// for each scheduled position move, wait until the encoder has been inside the in-position
// window for the settle time, drop what the unit sent while moving, collect the samples while
// the encoder stays still, and commit the position with its samples and the encoder truth in
// one database transaction. Fit the calibration, store it, write it into the unit (verified by
// read-back). Verification phase on the separate sweep, then certify and store the
// certificate with the SHA-256 of the samples it rests on.
//
// Faults: Modbus timeouts and busy replies are retried with a bounded exponential backoff; a
// lost link is reconnected and the table position re-checked; an e-stop or table fault stops
// the run until it is cleared (the fault is cleared once its cause is gone) or aborts after
// the configured time; a silent or vanished serial port is reopened. Every one is an event in
// the database and a log line. SIGINT/SIGTERM stop the table, drop the position in progress
// and leave the run `interrupted`; `--resume` continues it from its last committed position.
//
// run_station() holds what belongs to one process: the station claims, the io_context, the
// signals (a second signal exits at once), the store and its RecordWriter, and the RunOutput;
// the engine does the rest.
//
// Thread safety: run_station() is blocking and runs its own io_context on the calling thread.
#pragma once

#include <filesystem>
#include <iosfwd>
#include <optional>
#include <string>

#include "compass/db/run_store.hpp"
#include "compass/rig/run_output.hpp"
#include "compass/rig/station/engine.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

struct RunOptions {
  std::string unit_serial;  ///< the unit the operator says is on the table (--unit)
  bool resume = false;      ///< continue the unit's unfinished run
  OutputMode output = OutputMode::automatic;
  std::ostream* out = nullptr;  ///< nullptr: std::cout
  bool handle_signals = true;   ///< SIGINT/SIGTERM interrupt the run
  std::string config_text;      ///< recorded with the run; empty: to_toml(config)
  bool can_resume = true;       ///< the command has --resume (false: `demo`)
};

/// Runs one unit through the whole sequence against the devices the configuration names.
/// Throws config::ConfigError / db::DbError for bad configuration or an unusable database,
/// std::runtime_error when [station] signing_key names a key that cannot be used (before the
/// store is opened),
/// and ResourceBusy (station_lock.hpp) when another run holds the table, the compass port or
/// the unit's record, all before anything is sent to the table; device failures come back in
/// RunResult.
RunResult run_station(const StationConfig& config, const RunOptions& options);

}  // namespace compass::rig
