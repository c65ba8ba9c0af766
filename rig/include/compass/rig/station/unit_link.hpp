// The compass unit under test as the run uses it: identify it (and refuse any other unit),
// reopen its port after silence or a disconnect, set its stream rate, collect a position's
// samples, and write a calibration into it with one read-back check.
//
// A port that vanished or went silent is reopened with the unit's retry policy (50 ms doubling
// to 1 s, for up to `reopen_timeout_s`), the unit identified again and its rate set again; the
// samples of a position in progress are then taken again (RestartPosition), since the unit may
// have been swapped or may have missed part of the position.
//
// Thread safety: none; used by one run on the engine's executor.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>

#include "compass/db/run_store.hpp"
#include "compass/drivers/compass_unit.hpp"
#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// The retry policy of the unit's port: reopening (deadline `reopen_timeout_s`), identifying
/// and writing the calibration (2 retries each).
RetryPolicy unit_policy(const CompassConfig& compass);

class UnitLink {
 public:
  UnitLink(boost::asio::any_io_executor executor, const StationConfig& config, const std::string& expected_serial,
           const StopToken& stop, RunLog& log);
  ~UnitLink();

  /// Opens the port and identifies the unit; throws DeviceFailure for no identity or another
  /// unit (an `identity_mismatch` station event) before anything moves.
  boost::asio::awaitable<void> connect();
  /// Starts the stream at the configured rate (reopening the port if that fails).
  boost::asio::awaitable<void> start_streaming();
  /// Drops what arrived before, then collects `count` samples; throws RestartPosition when the
  /// port had to be reopened meanwhile.
  boost::asio::awaitable<std::vector<db::Sample>> collect_samples(int count);
  /// Every sample that arrives from now on, appended to `out` in order, until `done` is set
  /// (checked at each sample); samples that arrived before the call are discarded. Throws
  /// RestartPosition when the port is reopened meanwhile (the samples since are incomplete).
  boost::asio::awaitable<void> collect_until(const bool& done, std::vector<db::Sample>& out);
  /// Writes the calibration and reads it back (written again after a read-back that differs).
  boost::asio::awaitable<void> write_calibration(const drivers::UnitCalibration& calibration);

  const drivers::UnitIdentity& identity() const { return identity_; }
  /// Sentences the unit's link dropped so far (bad checksums, garbage, implausible values ...).
  drivers::DropCounters dropped() const { return unit_ ? unit_->drop_counters() : drivers::DropCounters{}; }
  /// Closes the port (while the executor still runs its completions).
  void close() { unit_.reset(); }

 private:
  boost::asio::awaitable<void> identify(bool initial);
  boost::asio::awaitable<void> reopen(const std::string& why);
  /// One reading of the stream for collect_samples / collect_until: a sample that arrived since
  /// `started`, or none (an older one, or a link error the port was reopened for); throws
  /// RestartPosition when the port was reopened since `epoch` ("... while <activity>").
  boost::asio::awaitable<std::optional<db::Sample>> next_sample(SteadyClock::time_point started, std::uint64_t epoch,
                                                                const char* activity);

  boost::asio::any_io_executor executor_;
  const StationConfig& config_;
  const std::string& expected_serial_;
  StopToken stop_;
  RunLog& log_;
  std::unique_ptr<drivers::CompassUnit> unit_;
  drivers::UnitIdentity identity_;
  std::uint64_t serial_epoch_ = 0;  ///< +1 for every reopen
};

}  // namespace compass::rig
