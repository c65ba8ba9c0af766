// Errors of device I/O.
//
// Every driver operation completes with a std::error_code of the project's own category, so
// the controller can decide what to do without knowing which library or transport failed:
// is_retryable() says whether trying again (after a backoff or a reconnect) can help.
#pragma once

#include <string>
#include <system_error>

namespace compass::drivers {

enum class Errc {
  // retryable: the link or the device may recover
  timeout = 1,            ///< no reply within the response timeout
  busy,                   ///< the device asked us to try later (Modbus exception 5/6)
  connection_lost,        ///< reset, refused, broken pipe, port vanished
  not_connected,          ///< the link is closed; reconnect() first
  protocol_error,         ///< garbled reply: bad CRC, wrong length, unexpected function
  gateway_failure,        ///< Modbus exception 10/11: the gateway's target did not answer
  // fatal: repeating the same request cannot succeed
  illegal_function,       ///< Modbus exception 1
  illegal_address,        ///< Modbus exception 2
  illegal_value,          ///< Modbus exception 3
  device_failure,         ///< Modbus exception 4
  out_of_travel,          ///< the driver refused a setpoint outside the configured travel
  device_fault,           ///< the table latched a fault (see its fault code)
  invalid_reading,        ///< the encoder reports its position as not valid
  identity_mismatch,      ///< the unit on the port is not the one expected
  verify_failed,          ///< a written calibration did not read back identically
  rejected,               ///< the device answered with an error (e.g. $CMERR)
  open_failed,            ///< the port or host could not be opened at all
  cancelled,              ///< the operation was abandoned (shutdown)
};

const std::error_category& driver_category() noexcept;

std::error_code make_error_code(Errc e) noexcept;

/// True when the same operation may succeed later (after a backoff or a reconnect).
bool is_retryable(const std::error_code& ec) noexcept;

}  // namespace compass::drivers

template <>
struct std::is_error_code_enum<compass::drivers::Errc> : std::true_type {};
