// The station engine: one station's devices, store and observer, and the sequence that takes
// one unit from connecting the devices to its certificate (docs/station.md).
//
// run_unit() is the sequence: connect the table, the heartbeat's own connection, the encoder and
// the unit (identified against the serial the operator gave); start the heartbeat; begin (or
// resume) the run in the store; prepare the table; the calibration phase; fit, store and write
// the calibration into the unit; the verification phase; certify, signed with the station's key
// (certificate_signing.hpp). Whatever ends it early is
// classified (run_errors.hpp) into the exit code, the run's state (interrupted = resumable, or
// failed) and a one-line message. The pieces it is made of (TableLink, UnitLink, Heartbeat,
// Recorder, RunLedger, PositionRunner, certification, RunObserver) are each in a header of
// their own beside this one.
//
// Several engines can share one io_context (a line service runs one per station): an engine
// holds no global state and never blocks its executor (the store is reached through its
// Recorder, off the I/O thread); engines on one store share its db::RecordWriter.
//
// Thread safety: run_unit() and everything it calls run on the engine's executor (one thread or
// a strand); request_stop() may be called from any thread.
#pragma once

#include <filesystem>
#include <optional>
#include <string>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>

#include "compass/db/record_writer.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/certificate_signing.hpp"
#include "compass/rig/station/recorder.hpp"
#include "compass/rig/station/run_errors.hpp"
#include "compass/rig/station/run_ledger.hpp"
#include "compass/rig/station/run_observer.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

struct RunResult {
  int exit_code = kExitError;
  db::RunId run_id = 0;
  std::optional<db::Verdict> verdict;
  bool marginal = false;  ///< verdict pass within the guard band (exit code kExitPass all the same)
  double peak_error_deg = 0.0;
  double rms_error_deg = 0.0;
  std::string message;  ///< one line: why the run did not end with a verdict (empty otherwise)
  bool resumable = false;  ///< the run stays interrupted and --resume continues it (run_id)
  std::filesystem::path db_path;
};

class StationEngine {
 public:
  /// `config`, `store`, `writer` (on `store`) and `observer` outlive the engine. `key` is
  /// config's [station] signing_key, loaded (load_station_key); null: certificates are stored
  /// unsigned, and each run says so once. Throws std::invalid_argument when the configuration
  /// names a key but none is given (it would silently sign nothing).
  StationEngine(boost::asio::any_io_executor executor, const StationConfig& config, db::RunStore& store,
                db::RecordWriter& writer, RunObserver& observer, StationKey key = nullptr);
  ~StationEngine();
  StationEngine(const StationEngine&) = delete;
  StationEngine& operator=(const StationEngine&) = delete;

  /// Runs one unit; what ends the run early comes back in RunResult (it throws only for a
  /// programming error). One run at a time per engine.
  boost::asio::awaitable<RunResult> run_unit(const UnitRequest& request);

  /// Asks the run in progress (or, if none, the next one) to stop: the table is stopped and the
  /// run left resumable. Safe from any thread.
  void request_stop(StopRequest request);
  /// On the engine's executor: whether a stop was requested.
  bool stop_requested() const { return stop_.stop_requested(); }

 private:
  struct UnitRun;
  boost::asio::awaitable<void> calibrate_and_write(UnitRun& run);
  boost::asio::awaitable<void> certify_and_finish(UnitRun& run);
  boost::asio::awaitable<void> end_run(UnitRun& run, std::exception_ptr failure);
  std::string db_display_path() const;

  boost::asio::any_io_executor executor_;
  const StationConfig& config_;
  db::RunStore& store_;
  RunObserver& observer_;
  StationKey key_;
  StopSource stop_;
  Recorder recorder_;  ///< last: its thread ends before the rest goes
};

}  // namespace compass::rig
