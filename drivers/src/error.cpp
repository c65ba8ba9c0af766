#include "compass/drivers/error.hpp"

namespace compass::drivers {

namespace {

class DriverCategory final : public std::error_category {
 public:
  const char* name() const noexcept override { return "compass.drivers"; }

  std::string message(int value) const override {
    switch (static_cast<Errc>(value)) {
      case Errc::timeout: return "no reply within the response timeout";
      case Errc::busy: return "device busy";
      case Errc::connection_lost: return "connection lost";
      case Errc::not_connected: return "not connected";
      case Errc::protocol_error: return "protocol error (garbled or unexpected reply)";
      case Errc::gateway_failure: return "gateway target did not respond";
      case Errc::illegal_function: return "illegal function";
      case Errc::illegal_address: return "illegal data address";
      case Errc::illegal_value: return "illegal data value";
      case Errc::device_failure: return "device failure";
      case Errc::out_of_travel: return "setpoint outside the configured travel";
      case Errc::device_fault: return "device reports a fault";
      case Errc::invalid_reading: return "reading flagged not valid";
      case Errc::identity_mismatch: return "device identity differs from the expected one";
      case Errc::verify_failed: return "written data did not read back identically";
      case Errc::rejected: return "device rejected the command";
      case Errc::open_failed: return "could not open the device";
      case Errc::cancelled: return "operation cancelled";
    }
    return "unknown driver error";
  }
};

}  // namespace

const std::error_category& driver_category() noexcept {
  static const DriverCategory category;
  return category;
}

std::error_code make_error_code(Errc e) noexcept { return {static_cast<int>(e), driver_category()}; }

bool is_retryable(const std::error_code& ec) noexcept {
  if (ec.category() != driver_category()) return false;
  switch (static_cast<Errc>(ec.value())) {
    case Errc::timeout:
    case Errc::busy:
    case Errc::connection_lost:
    case Errc::not_connected:
    case Errc::protocol_error:
    case Errc::gateway_failure:
      return true;
    default:
      return false;
  }
}

}  // namespace compass::drivers
