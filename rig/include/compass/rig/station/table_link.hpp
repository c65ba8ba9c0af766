// The turntable and its encoder as the run uses them: every Modbus call goes through call(),
// which retries, reconnects and gives up by the link's RetryPolicy; on top of it the table's
// steps (status, encoder truth, homing, preparing, waiting for a fault to be cleared, moving to
// a setpoint and waiting until the encoder says it has settled).
//
// Retries: a timeout, a busy or garbled reply, and a device failure (exception 4) of a read are
// retried after the backoff, `retries` times; a lost link (or one still failing after every
// retry) is reconnected, with the same backoff between connection attempts. A connection is
// not a recovery: only a completed request ends an outage, so the backoff, the retry count and
// the `reconnect_timeout_s` deadline run from the first failure to the next completed request,
// however often the peer accepts and drops the connection meanwhile. A reconnected link is on
// probation for the backoff's cap: dropping again meanwhile continues the same outage (a
// flapping link backs off too). One outage is one `connection_lost` event and one `reconnect`
// event (with the count of attempts), whatever the number of attempts in between. An outage
// that outlasts the deadline aborts the run resumable.
//
// Thread safety: none; used by one run on the engine's executor.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <system_error>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>

#include "compass/drivers/modbus.hpp"
#include "compass/drivers/turntable.hpp"
#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// The station's link settings as the drivers take them.
drivers::ModbusEndpoint to_endpoint(const ModbusLinkConfig& link);
drivers::TurntableConfig to_driver(const TurntableConfig& table);
drivers::EncoderConfig to_driver(const EncoderConfig& encoder);
/// The retry policy of one Modbus link: its backoff and retries, `reconnect_timeout_s` as the
/// deadline of an outage.
RetryPolicy modbus_policy(const ModbusLinkConfig& link, int reconnect_timeout_s);

/// A connection lost, a port gone, a host that could not be reached.
bool is_link_loss(const std::error_code& ec);

/// Connects `connect` with the retry policy's backoff; throws DeviceFailure naming `name` at
/// `endpoint` when every attempt failed.
boost::asio::awaitable<void> connect_with_retries(const std::function<boost::asio::awaitable<std::error_code>()>& connect,
                                                  const std::string& name, const drivers::ModbusEndpoint& endpoint,
                                                  const RetryPolicy& policy, const StopToken& stop);

class TableLink {
 public:
  enum class Device { turntable, encoder };
  /// Reads may be repeated after a device failure (exception 4); commands are not.
  enum class Access { read, command };
  /// Arguments of coroutines are named lvalues passed by reference: g++ 12 may destroy
  /// temporaries (lambdas, std::function, strings) handed to a coroutine twice.
  using Operation = std::function<boost::asio::awaitable<std::error_code>()>;

  TableLink(boost::asio::any_io_executor executor, const StationConfig& config, const StopToken& stop, RunLog& log);
  ~TableLink();

  /// Connects the table (the encoder with connect_encoder()).
  boost::asio::awaitable<void> connect_table();
  boost::asio::awaitable<void> connect_encoder();

  /// One Modbus operation with retries, backoff and reconnects (see the top of this file).
  /// Throws TableFaulted when the table refuses it with a fault, DeviceFailure for an error
  /// repeating cannot fix, Aborted for an outage beyond the deadline.
  boost::asio::awaitable<void> call(Device device, const char* what, const Operation& op, Access access);

  boost::asio::awaitable<drivers::TableStatus> read_status();
  /// read_status(), throwing TableFaulted for a fault, an e-stop or a lost heartbeat.
  boost::asio::awaitable<drivers::TableStatus> check_table();
  /// A valid encoder reading (waits while the encoder reports its position as not valid).
  boost::asio::awaitable<drivers::EncoderReading> read_encoder();

  /// Clears a fault whose cause is gone, homes if not homed, sets the max rate.
  boost::asio::awaitable<void> prepare();
  boost::asio::awaitable<void> home();
  /// Stops the table and waits until the fault is cleared (clearing it once its cause is gone),
  /// then homes if needed; aborts after fault_abort_after_s.
  boost::asio::awaitable<void> handle_fault(drivers::TableStatus status);
  /// Moves to `setpoint` (refused before anything is sent when outside the travel) and waits
  /// until the encoder has stayed inside the in-position window for the settle time; returns
  /// the time from the command to settled (ms). A reconnect meanwhile commands it again.
  boost::asio::awaitable<double> move_and_settle(const drivers::AxisAngles& setpoint);
  /// Commands `setpoint` without waiting for it (a sweep's next waypoint; the table goes on at
  /// its rate); refused before anything is sent when outside the travel.
  boost::asio::awaitable<void> command_move(const drivers::AxisAngles& setpoint);
  /// Writes the table's max rate (deg/s): a sweep's rate, and back to [turntable]
  /// max_rate_deg_per_s after it.
  boost::asio::awaitable<void> set_max_rate(double rate_deg_per_s);
  /// One stop command, no retries (the run is ending or a position is repeated).
  boost::asio::awaitable<std::error_code> stop();

  /// +1 for every reconnect of the table or encoder link.
  std::uint64_t link_epoch() const { return link_epoch_; }
  /// True once the run has commanded the table (prepare() was called).
  bool commanded() const { return commanded_; }
  bool connected() const { return table_ != nullptr; }
  /// Closes both connections (while the executor still runs their completions).
  void close();

 private:
  struct Outage;
  Outage& outage(Device device);
  boost::asio::awaitable<void> reconnect(Device device, const char* what, const std::error_code& ec);

  boost::asio::any_io_executor executor_;
  const StationConfig& config_;
  StopToken stop_;
  RunLog& log_;
  std::unique_ptr<drivers::Turntable> table_;
  std::unique_ptr<drivers::Encoder> encoder_;
  std::unique_ptr<Outage> table_outage_;
  std::unique_ptr<Outage> encoder_outage_;
  std::uint64_t link_epoch_ = 0;
  bool commanded_ = false;
};

}  // namespace compass::rig
