// The line service (`compass-rig serve`): several stations in one process on one io_context,
// an HTTP API to start and stop units and to watch them, and the operator panel (docs/serve.md).
//
// Flow: the line file names station configurations; each becomes a StationEngine with its own
// devices and heartbeat, sharing one db::RecordWriter per distinct store. A start request
// validates the serial (the rule of `run`), claims the station's resources (station_lock.hpp)
// on a helper thread and spawns the engine's run_unit() on the io_context; what the run says
// (its observer calls) becomes the records of `run --json`, each with its "station", sent to
// every client of GET /api/events, and the station's status (GET /api/stations). A fault on one
// station ends that station's run only: engines share nothing but the thread and the writer.
//
// Nothing that can wait on a disk or a resolver runs on the io_context's thread (which carries
// every table's heartbeat): store work goes through each engine's Recorder, claims and report
// pages run on a helper thread and complete back on the io_context. A slow HTTP client is
// dropped rather than waited for (a bounded queue per event stream).
//
// Thread safety: LineService::run() blocks on the calling thread; stop() and port() may be
// called from any thread.
#pragma once

#include <atomic>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// A line file (interfaces: `serve`), validated.
struct LineConfig {
  std::string listen_host = "127.0.0.1";
  int listen_port = 8080;
  std::filesystem::path token_file;  ///< empty: no token (then the listen address is loopback)
  std::string token;                 ///< its content, surrounding white space removed
  std::vector<StationConfig> stations;
  std::string source_name;  ///< the line file, for messages
  /// [line] pg: the line store's libpq connection string; empty: no continuous sync.
  std::string pg_conninfo;
};

/// Reads and validates a line file and every station configuration it names (relative to the
/// line file). Throws config::ConfigError with one line naming the file, section and key.
LineConfig load_line_config(const std::filesystem::path& path);
/// Same for text; `base_dir` resolves the station and token files.
LineConfig parse_line_config(std::string_view text, const std::string& source_name,
                             const std::filesystem::path& base_dir);

/// The largest request body accepted (413 beyond).
inline constexpr std::size_t kMaxRequestBodyBytes = 16 * 1024;
/// Records queued for one event-stream client before it is dropped as too slow.
inline constexpr std::size_t kMaxQueuedEvents = 4096;
/// Version of the API's JSON (GET /api/stations "version", each SSE record's "v").
inline constexpr int kLineApiVersion = 1;

class LineService {
 public:
  /// Opens every store and loads every signing key (throws db::DbError / std::runtime_error),
  /// binds the listen address (throws std::runtime_error naming it).
  explicit LineService(LineConfig config);
  ~LineService();
  LineService(const LineService&) = delete;
  LineService& operator=(const LineService&) = delete;

  /// The bound port (useful with port 0).
  int port() const noexcept;
  /// Serves until stop(): stops every run in progress (the runs stay resumable), waits for
  /// them to end, closes every connection and returns.
  void run();
  /// Safe from any thread and from a signal handler's context of asio (not a raw handler).
  void stop();

  struct Impl;  ///< the stations and the server (line_service.cpp)

 private:
  std::unique_ptr<Impl> impl_;
};

/// The operator panel: one self-contained HTML page.
const char* operator_panel_html();

}  // namespace compass::rig
