#include "compass/rig/demo.hpp"

#include <algorithm>
#include <cmath>

namespace compass::rig {

drivers::sim::SimRigConfig demo_sim_config(const std::string& serial, double time_scale) {
  drivers::sim::SimRigConfig c;
  c.world.time_scale = time_scale;
  c.compass.time_scale = time_scale;
  c.compass.serial = serial;
  return c;
}

StationConfig demo_station_config(std::uint16_t modbus_port, const std::string& compass_port, double time_scale) {
  StationConfig c = default_station_config();
  c.source_name = "(demo defaults)";
  c.station_id = "demo";
  c.station_description = "simulated rig (compass-rig demo)";
  c.turntable.link.host = "127.0.0.1";
  c.turntable.link.port = modbus_port;
  c.encoder.link.host = "127.0.0.1";
  c.encoder.link.port = modbus_port;
  c.compass.port = compass_port;
  // A real rig settles for ~0.5 s and samples at 10 Hz; the simulator runs time_scale faster.
  const double scale = std::max(1.0, time_scale);
  c.turntable.settle_time_ms = std::max(5, static_cast<int>(std::lround(500.0 / scale)));
  c.turntable.poll_period_ms = std::max(2, static_cast<int>(std::lround(100.0 / scale)));
  c.turntable.settle_timeout_ms = std::max(2000, static_cast<int>(std::lround(60000.0 / scale)));
  c.turntable.home_timeout_ms = std::max(5000, static_cast<int>(std::lround(120000.0 / scale)));
  c.compass.sample_timeout_ms = 1000;
  c.compass.reply_timeout_ms = 500;
  return c;
}

}  // namespace compass::rig
