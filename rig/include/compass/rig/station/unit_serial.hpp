// Which unit serials a run accepts. A serial names files (`<serial>-run<id>.json` in
// [store] report_dir), the unit's claim and its record, so it must be safe as a file name
// everywhere: 1 to 64 characters from [A-Za-z0-9._-], not starting with '.'. `run`, `demo`
// and the line service check it before anything is touched.
#pragma once

#include <cstddef>
#include <string>
#include <string_view>

namespace compass::rig {

inline constexpr std::size_t kMaxUnitSerialLength = 64;

/// Empty when `serial` follows the rule; otherwise one line saying why (control characters
/// shown escaped).
std::string unit_serial_problem(std::string_view serial);

/// Throws std::invalid_argument("<option>: <problem>") when the serial does not follow the rule.
void check_unit_serial(std::string_view serial, std::string_view option = "--unit");

}  // namespace compass::rig
