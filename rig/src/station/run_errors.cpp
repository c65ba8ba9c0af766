// What ended a run -> exit code, resumable, message (run_errors.hpp).
#include "compass/rig/station/run_errors.hpp"

#include <signal.h>

#include <fmt/format.h>

namespace compass::rig {

RunEnd classify(std::exception_ptr error) {
  RunEnd end;
  try {
    std::rethrow_exception(error);
  } catch (const Interrupted& i) {
    end.interrupted_by = i.signal_number;
    if (i.signal_number == 0) {
      end.exit_code = kExitInterrupted;
      end.message = "stopped by the operator";
    } else {
      end.exit_code = 128 + i.signal_number;
      end.message = fmt::format("interrupted by {}", i.signal_number == SIGTERM ? "SIGTERM" : "SIGINT");
    }
  } catch (const Aborted& e) {
    end.exit_code = kExitAborted;
    end.message = e.what();
  } catch (const DeviceFailure& e) {
    end.exit_code = kExitError;
    end.message = e.what();
    end.recorded = e.recorded;
  } catch (const FitFailed& e) {
    end.exit_code = kExitFail;
    end.resumable = false;
    end.message = e.what();
  } catch (const TableFaulted& f) {
    end.exit_code = kExitAborted;
    end.message = "table " + describe_fault(f.status);
  } catch (const SettleTimeout&) {
    end.exit_code = kExitAborted;
    end.message = "the table did not settle";
  } catch (const RestartPosition& r) {
    end.exit_code = kExitAborted;
    end.message = r.reason;
  } catch (const std::exception& e) {
    end.exit_code = kExitError;
    end.message = e.what();
  } catch (...) {
    end.exit_code = kExitError;
    end.message = "unknown error";
  }
  return end;
}

std::string describe_fault(const drivers::TableStatus& s) {
  static const char* const kNames[] = {"none", "setpoint out of range", "following error", "e-stop", "not homed",
                                       "heartbeat lost"};
  const auto code = static_cast<unsigned>(s.fault_code);
  std::string text = fmt::format("fault {} ({})", code, code < 6 ? kNames[code] : "unknown");
  if (s.estop) text += ", e-stop pressed";
  if (s.heartbeat_lost) text += ", heartbeat lost";
  return text;
}

}  // namespace compass::rig
