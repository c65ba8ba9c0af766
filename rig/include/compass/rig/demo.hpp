// The built-in demo station: the simulated rig and the station configuration that drives it.
//
// Used by `compass-rig demo` and by the end-to-end tests, so that both exercise exactly the
// same sequence. Times in the station configuration are wall time; the simulator runs
// `time_scale` times faster, so settle times and sample rates are scaled to match a real rig.
#pragma once

#include <cstdint>
#include <string>

#include "compass/drivers/sim/sim_rig.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

inline constexpr double kDemoTimeScale = 40.0;

/// A good simulated unit `serial` on a two-axis table, simulator `time_scale` x real time.
drivers::sim::SimRigConfig demo_sim_config(const std::string& serial, double time_scale = kDemoTimeScale);

/// The built-in defaults pointed at a simulated rig (Modbus on 127.0.0.1:`modbus_port`, the unit
/// on `compass_port`), with settle time and polling scaled for `time_scale`.
StationConfig demo_station_config(std::uint16_t modbus_port, const std::string& compass_port,
                                  double time_scale = kDemoTimeScale);

}  // namespace compass::rig
