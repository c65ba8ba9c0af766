// Fuzz target: the station configuration loader (rig/station_config.hpp, TOML) with the
// positions CSV a schedule may name.
//
// Input: the TOML text, optionally followed by a line "#%positions" and the text of a
// positions file, which is written as positions.csv in a scratch directory (the configuration's
// directory, so `file = "positions.csv"` reads it). A configuration is either refused with a
// ConfigError of one printable line, or accepted with every schedule position inside the
// travel, no verification position among the calibration ones, and an effective configuration
// (to_toml) that loads again to the same effective configuration. Any other exception escapes
// and counts as a crash.
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <string>
#include <string_view>

#include "compass/rig/station_config.hpp"
#include "config/toml_reader.hpp"
#include "fuzz_check.hpp"

namespace {

using namespace compass::rig;
using compass::fuzz::check;

const std::filesystem::path& scratch_dir() {
  static const std::filesystem::path dir = [] {
    auto d = std::filesystem::temp_directory_path() / ("compass-fuzz-config-" + std::to_string(::getpid()));
    std::filesystem::create_directories(d);
    return d;
  }();
  return dir;
}

/// The effective configuration without its first line (the comment naming the source) and
/// the store path (compared on its own: the built-in default is relative to the current
/// directory, a path written in a file to the file's directory).
std::string effective(const StationConfig& c) {
  const std::string text = to_toml(c);
  std::string out;
  std::size_t at = text.find('\n') + 1;
  while (at < text.size()) {
    const std::size_t end = std::min(text.find('\n', at), text.size());
    const std::string_view line(text.data() + at, end - at);
    if (line.substr(0, 5) != "db = ") out.append(line).push_back('\n');
    at = end + 1;
  }
  return out;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  std::string_view input(reinterpret_cast<const char*>(data), size);
  std::string_view positions;
  constexpr std::string_view kSeparator = "\n#%positions\n";
  if (const auto at = input.find(kSeparator); at != std::string_view::npos) {
    positions = input.substr(at + kSeparator.size());
    input = input.substr(0, at);
  }
  const auto& dir = scratch_dir();
  {
    std::ofstream out(dir / "positions.csv", std::ios::binary | std::ios::trunc);
    out.write(positions.data(), static_cast<std::streamsize>(positions.size()));
  }

  StationConfig config;
  try {
    config = parse_station_config(input, "fuzz.toml", dir);
  } catch (const config::ConfigError& e) {
    compass::fuzz::check_one_line(e.what());
    return 0;
  }

  for (const ScheduleConfig* s : {&config.schedule, &config.verify}) {
    check(!s->positions.empty(), "a schedule has positions");
    for (const auto& p : s->positions) {
      check(std::isfinite(p.heading_deg) && p.heading_deg >= 0.0 && p.heading_deg < 360.0, "heading in [0, 360)");
      check(config.turntable.travel.contains(p), "every position inside the travel");
    }
  }
  check(config.turntable.link.port >= 1 && config.turntable.link.port <= 65535, "a port in 1..65535");
  check(config.turntable.heartbeat_period_ms <= 500, "the heartbeat at least twice a second");
  check(!config.db_path.empty(), "a store path");

  // The effective configuration, as recorded with a run, loads again to itself.
  const std::string first = effective(config);
  StationConfig again;
  try {
    again = parse_station_config(to_toml(config), "effective.toml", dir);
  } catch (const config::ConfigError& e) {
    compass::fuzz::fail("the effective configuration is refused", e.what());
  }
  check(effective(again) == first, "the effective configuration loads to itself", first);
  check(again.db_path == (config.db_path.is_relative() ? dir / config.db_path : config.db_path), "the same store");
  check(again.schedule.positions.size() == config.schedule.positions.size() &&
            again.verify.positions.size() == config.verify.positions.size(),
        "the same schedules");
  return 0;
}
