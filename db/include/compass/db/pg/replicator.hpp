// Copies finished runs of station stores into the line-wide store (line_store.hpp).
//
// A run is copied once it has ended (completed, failed or aborted): a running or interrupted run
// may still gain positions (an interrupted one is resumed), so it waits. Each run goes in ONE
// PostgreSQL transaction with everything recorded about it, keyed by (store identity, run id):
// a kill, a server restart or a lost connection at any moment leaves every run either wholly
// there or absent, and the next sync copies what is missing, never anything twice (two syncs at
// once of the same store wait for each other on that key). Calibrations, certificates and events
// added to a run after it was copied (a replay) follow on later syncs, keyed by (store identity,
// their id in the store). The store is only read (a read-only connection: a station recording
// into it is never slowed by a lock); an older store without an identity is migrated first.
//
// For `compass-rig sync` and for the line service, which calls sync_once() from a worker thread
// in a loop with backoff: PgError::retryable() says whether waiting helps.
// Thread-safety: one Replicator per thread.
#pragma once

#include <atomic>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "compass/db/pg/error.hpp"
#include "compass/db/run_store.hpp"

namespace compass::db::pg {

class LineStore;

/// One run copied by a sync.
struct CopiedRun {
  RunId run_id = 0;               ///< in the station store
  std::int64_t line_run_id = 0;   ///< in the line store
  std::string unit_serial;
  std::string station_id;
  RunState state = RunState::completed;
  std::size_t positions = 0, samples = 0, calibrations = 0, certificates = 0, events = 0;
};

struct SyncReport {
  std::filesystem::path store;
  std::string store_id;
  std::vector<CopiedRun> copied;   ///< in run id order
  std::size_t already_there = 0;   ///< finished runs the line store held already
  std::vector<RunId> waiting;      ///< running or interrupted: copied once they end
  /// Rows of runs copied earlier that were added to the store since (replays), now copied.
  std::size_t late_calibrations = 0, late_certificates = 0, late_events = 0;
  std::size_t samples = 0;         ///< samples copied
  double seconds = 0.0;
  bool stopped = false;            ///< Options::stop was set: the remaining runs wait for the next sync
};

class Replicator {
 public:
  struct Options {
    /// Called after each run's transaction committed.
    std::function<void(const CopiedRun&)> on_copied;
    /// Checked between runs: set it to end sync_once() early (what was copied stays).
    const std::atomic<bool>* stop = nullptr;
  };

  /// Connects on the first sync_once(), and again after a failure.
  explicit Replicator(std::string conninfo);
  ~Replicator();
  Replicator(const Replicator&) = delete;
  Replicator& operator=(const Replicator&) = delete;

  /// Copies every finished run of the store at `store` (and late rows of runs copied before)
  /// that the line store does not hold yet. Safe to call again at any time, including after it
  /// threw. Throws PgError (retryable() for connection trouble) or DbError for the station store.
  SyncReport sync_once(const std::filesystem::path& store, const Options& options);
  SyncReport sync_once(const std::filesystem::path& store) { return sync_once(store, Options{}); }

 private:
  std::string conninfo_;
  std::unique_ptr<LineStore> line_;
};

}  // namespace compass::db::pg
