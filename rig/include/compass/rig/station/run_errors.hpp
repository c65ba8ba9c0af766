// How a run ends when it does not end with a certificate: the control-flow types thrown inside
// the run (they unwind the coroutine to where they are handled) and the one place that turns
// whatever ended a run into its exit code, whether it stays resumable, and its one-line message.
//
// Inside the run: TableFaulted, SettleTimeout and RestartPosition are handled by the position
// loop (stop, wait for the fault to clear, take the position again); when one escapes, the run
// aborts resumable. Interrupted is a stop request (a signal or an operator), Aborted a fault or
// a lost device not cleared in time (resumable), DeviceFailure an error repeating cannot fix
// (wrong unit, refused setpoint, ...), FitFailed a calibration that cannot be fitted from the
// recorded samples (the unit fails, the run cannot be resumed).
#pragma once

#include <exception>
#include <optional>
#include <stdexcept>
#include <string>
#include <system_error>

#include "compass/drivers/turntable.hpp"

namespace compass::rig {

/// Exit codes of `run` and `demo` (docs/station.md).
inline constexpr int kExitPass = 0;          ///< certified, verdict PASS
inline constexpr int kExitError = 1;         ///< bad input, device or database error
inline constexpr int kExitFail = 3;          ///< certified, verdict FAIL (or the fit failed)
inline constexpr int kExitAborted = 4;       ///< a fault/lost device not cleared in time; resumable
inline constexpr int kExitInterrupted = 130; ///< SIGINT (SIGTERM: 143); resumable

/// A stop was requested (StopToken::check).
struct Interrupted {
  int signal_number;  ///< 0: an operator's stop
};
/// A fault or a lost device that was not cleared in time: the run stays resumable.
struct Aborted : std::runtime_error {
  using std::runtime_error::runtime_error;
};
/// A device error repeating cannot fix (wrong unit, refused setpoint, ...).
struct DeviceFailure : std::runtime_error {
  DeviceFailure(std::error_code ec, const std::string& what, bool already_recorded = false)
      : std::runtime_error(what), code(ec), recorded(already_recorded) {}
  std::error_code code;
  bool recorded;  ///< the reason is already an event of its own (no run_error event repeats it)
};
/// The table reports a fault or an e-stop; handled by the position loop.
struct TableFaulted {
  drivers::TableStatus status;
};
/// The table did not settle in time.
struct SettleTimeout {
  double seconds;
};
/// The calibration cannot be fitted from the recorded samples: the unit fails.
struct FitFailed : std::runtime_error {
  using std::runtime_error::runtime_error;
};
/// Something happened that invalidates the position in progress (reconnect, moved table).
struct RestartPosition {
  std::string reason;
};

/// What ended a run, as the command reports it.
struct RunEnd {
  int exit_code = kExitError;
  bool resumable = true;                  ///< false: the run is marked failed
  std::string message;                    ///< one line
  std::optional<int> interrupted_by;      ///< the signal (0: an operator's stop), if interrupted
  bool recorded = false;                  ///< the message is already an event of its own
};

/// The one mapping from what ended a run (any exception) to its RunEnd.
RunEnd classify(std::exception_ptr error);

/// "fault 3 (e-stop), e-stop pressed", for messages.
std::string describe_fault(const drivers::TableStatus& status);

}  // namespace compass::rig
