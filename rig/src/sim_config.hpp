// The simulator's configuration file (TOML) -> SimRigConfig.
//
// Every key is optional (the defaults make a good rig) and every key present must be known:
// a misspelt key is an error naming it. docs/simulator.md lists the keys.
#pragma once

#include <filesystem>
#include <string_view>

#include "compass/drivers/sim/sim_rig.hpp"

namespace compass::rig {

/// The defaults of `compass-rig sim` (Modbus on port 1502).
drivers::sim::SimRigConfig default_sim_config();

/// Reads a sim config file over default_sim_config(); throws config::ConfigError with one line
/// naming the file, section and key.
drivers::sim::SimRigConfig load_sim_config(const std::filesystem::path& path);
drivers::sim::SimRigConfig parse_sim_config(std::string_view text, std::string_view source_name);

}  // namespace compass::rig
