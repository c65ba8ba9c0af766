// The table's watchdog, fed for the whole run on a connection of its own.
//
// The heartbeat register must change at least every 2 s or the table stops and latches fault 5;
// the loop writes it every `heartbeat_period_ms` on its own Modbus connection, so that a main
// link busy with a long command or reconnecting never starves it. start() spawns the loop; it
// sleeps on a timer that stop() cancels, and stop() waits for the loop on a second timer the
// loop cancels when it ends (no polled flags). A failing write is one `heartbeat` event (and
// one more once it has been writing again for the backoff's cap); while it fails, the
// connection is reconnected and the write tried again after the link's backoff (at least one
// period, at most the backoff's cap). On a
// clean end, stop(disarm) writes 0 once the loop has ended, which disarms the table's
// watchdog: the next run does not find fault 5 latched.
//
// Thread safety: none; used by one run on the engine's executor.
#pragma once

#include <chrono>
#include <memory>
#include <system_error>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>
#include <boost/asio/steady_timer.hpp>

#include "compass/drivers/turntable.hpp"
#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

class Heartbeat {
 public:
  Heartbeat(boost::asio::any_io_executor executor, const StationConfig& config, const StopToken& stop, RunLog& log);
  ~Heartbeat();

  /// Opens the heartbeat's own connection to the table (with the link's retries).
  boost::asio::awaitable<void> connect();
  /// Spawns the loop on the executor.
  void start();
  bool started() const { return started_; }
  /// Ends the loop and waits for it; with `disarm`, then writes 0 to the heartbeat register.
  /// Returns the disarm's error (none without disarm).
  boost::asio::awaitable<std::error_code> stop(bool disarm);
  /// Writes that completed (for tests and statistics).
  std::uint64_t writes() const { return writes_; }
  /// Closes the connection (while the executor still runs its completions).
  void close();

 private:
  boost::asio::awaitable<void> loop();
  boost::asio::awaitable<void> body();

  boost::asio::any_io_executor executor_;
  const StationConfig& config_;
  StopToken stop_token_;
  RunLog& log_;
  std::unique_ptr<drivers::Turntable> table_;
  boost::asio::steady_timer wake_;  ///< the loop sleeps on it; stop() cancels it
  boost::asio::steady_timer done_;  ///< stop() waits on it; the loop cancels it when it ends
  bool started_ = false;
  bool stopping_ = false;
  bool finished_ = false;
  std::uint64_t writes_ = 0;
};

}  // namespace compass::rig
