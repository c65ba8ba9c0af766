// The unit serial rule (unit_serial.hpp).
#include "compass/rig/station/unit_serial.hpp"

#include <stdexcept>

#include <fmt/format.h>

namespace compass::rig {

namespace {

bool allowed(char c) {
  return (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '.' || c == '_' || c == '-';
}

/// The serial for a message: printable ASCII as is, anything else as \xNN, cut after 40.
std::string shown(std::string_view serial) {
  std::string out;
  for (std::size_t i = 0; i < serial.size() && i < 40; ++i) {
    const auto c = static_cast<unsigned char>(serial[i]);
    if (c >= 0x20 && c < 0x7f && c != '\'' && c != '\\') {
      out += static_cast<char>(c);
    } else {
      out += fmt::format("\\x{:02x}", c);
    }
  }
  if (serial.size() > 40) out += "...";
  return out;
}

}  // namespace

std::string unit_serial_problem(std::string_view serial) {
  if (serial.empty()) return "the serial number of the unit must not be empty";
  if (serial.size() > kMaxUnitSerialLength) {
    return fmt::format("the serial number '{}' is {} characters long (at most {})", shown(serial), serial.size(),
                       kMaxUnitSerialLength);
  }
  for (std::size_t i = 0; i < serial.size(); ++i) {
    if (!allowed(serial[i])) {
      return fmt::format(
          "the serial number '{}' has '{}' at position {}: a serial holds only letters, digits, '.', '_' and '-'",
          shown(serial), shown(serial.substr(i, 1)), i + 1);
    }
  }
  if (serial.front() == '.') return fmt::format("the serial number '{}' must not start with '.'", shown(serial));
  return {};
}

void check_unit_serial(std::string_view serial, std::string_view option) {
  const std::string problem = unit_serial_problem(serial);
  if (!problem.empty()) throw std::invalid_argument(fmt::format("{}: {}", option, problem));
}

}  // namespace compass::rig
