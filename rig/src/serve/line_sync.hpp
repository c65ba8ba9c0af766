// Continuous sync of the line's station stores into the line store (`[line] pg`, docs/serve.md).
//
// Flow: finished runs of every station store -> db::pg::Replicator (the code of `compass-rig
// sync`, one PostgreSQL transaction per run, idempotent) -> the line store. It all happens on a
// thread of its own, at a lower scheduling priority, never on the io_context's thread that
// carries the stations' heartbeats: the stores are read through read-only connections (WAL, so
// a station's writer never waits for them), and the service only calls kick() (a station's run
// ended) and status() (a snapshot under a mutex held for a copy), which never wait for a sync.
// While the server is unreachable the attempts back off (rig::Backoff: doubling up to a cap,
// reset by a success), and one line is logged per change of state, not per attempt.
//
// Thread safety: every member may be called from any thread.
#pragma once

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "compass/rig/station/backoff.hpp"

namespace compass::rig {

/// One station store's part of the sync state.
struct StoreSyncStatus {
  std::filesystem::path path;
  std::string store_id;       ///< empty until first read
  std::size_t in_line_store = 0;  ///< finished runs the line store holds (after the last sync of it)
  std::size_t waiting = 0;        ///< runs still running or interrupted
  std::string error;              ///< the last sync of this store failed (a station store problem)
};

struct LineSyncStatus {
  /// `idle` (everything finished is copied), `syncing` (a pass under way; the first one starts
  /// with the service), `unreachable` (retrying with backoff),
  /// `error` (refused: foreign or newer database, a conflict, credentials, a station store that
  /// cannot be read; retried with the same backoff).
  std::string state = "idle";
  std::string message;             ///< the last failure's one line, empty when fine
  std::size_t runs_copied = 0;     ///< by this service since it started
  std::size_t samples_copied = 0;
  std::size_t failures = 0;        ///< consecutive failed attempts
  std::optional<double> retry_in_s;  ///< the wait before the next attempt, while failing
  std::optional<std::int64_t> last_success_utc_ms;
  struct Copied {
    std::string station_id, unit;
    std::int64_t run_id = 0, line_run_id = 0, samples = 0;
  };
  std::optional<Copied> last_copied;
  std::vector<StoreSyncStatus> stores;
  std::uint64_t generation = 0;    ///< increases with every change (the service publishes on a change)

  nlohmann::json to_json() const;
};

class LineSync {
 public:
  struct Options {
    /// Attempts after a failure: doubling from 1 s up to 30 s.
    RetryPolicy retry{std::chrono::milliseconds(1000), std::chrono::milliseconds(30000), -1,
                      std::chrono::milliseconds(0)};
    /// A sync pass this often even without a kick (runs ended by another process, replays).
    std::chrono::milliseconds poll{std::chrono::seconds(30)};
    /// Where the state changes are logged (one line each); default: stderr.
    std::function<void(const std::string&)> log;
  };

  /// Starts the sync thread; the first pass runs at once.
  LineSync(std::string conninfo, std::vector<std::filesystem::path> stores, Options options);
  /// stop().
  ~LineSync();
  LineSync(const LineSync&) = delete;
  LineSync& operator=(const LineSync&) = delete;

  /// A run ended: sync soon (at once when the server was reachable, else when the backoff
  /// allows). Never waits.
  void kick();
  LineSyncStatus status() const;
  /// Ends the thread: the run being copied is finished or rolled back, nothing is half-copied.
  /// Waits up to `wait` for a connection attempt in progress, then leaves it behind.
  void stop(std::chrono::milliseconds wait = std::chrono::seconds(10));

  struct Shared;

 private:
  std::shared_ptr<Shared> shared_;
};

}  // namespace compass::rig
