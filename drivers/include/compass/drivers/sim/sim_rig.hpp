// A whole simulated station in one object: the world (turntable + encoder), the Modbus TCP
// server that serves it (and, optionally, its RTU line on a pty), and the simulated compass unit on a pty that sits on the table.
//
// In: a SimRigConfig (a default-constructed one is a good rig: a realistic unit "SIM-0001"
// with a fixed error model, a two-axis table, Modbus on any free port of 127.0.0.1). Out: where
// to connect (modbus_port(), compass_pty_path()) and the fault knobs of each part. The compass
// sees the table's true attitude through SimWorld::true_angles_ago(its latency_ms; the world
// keeps that much history). The compass's sim clock runs at
// the world's configured time scale; SimWorld::set_time_scale() later changes the world's only.
//
// Thread safety: start()/stop() from the owning thread; the accessors and the knobs of the
// parts may be used from any thread while the rig runs.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "compass/drivers/sim/modbus_server.hpp"
#include "compass/drivers/sim/sim_compass.hpp"
#include "compass/drivers/sim/sim_world.hpp"

namespace compass::drivers::sim {

struct SimRigConfig {
  SimWorldConfig world;
  SimServerConfig server;    ///< port 0 (any free port) by default; `compass-rig sim` uses 1502
  SimCompassConfig compass;  ///< serial "SIM-0001", errors from default_unit_errors()
  bool enable_compass = true;  ///< false: table and encoder only

  /// The default rig: the compass's error model is default_unit_errors(), its time scale
  /// follows the world's.
  SimRigConfig();
};

/// A realistic, fixed error model of a production unit (calib::random_error_model, seed 2024).
calib::SensorErrorModel default_unit_errors();

class SimRig {
 public:
  explicit SimRig(SimRigConfig config = {});
  ~SimRig();  ///< stops
  SimRig(const SimRig&) = delete;
  SimRig& operator=(const SimRig&) = delete;

  /// Starts the server (listening when this returns) and the compass (pty open). Throws
  /// std::runtime_error when a part cannot start; nothing is left running then.
  void start();
  /// Stops everything. Idempotent.
  void stop();
  bool running() const noexcept;

  std::string modbus_host() const;
  std::uint16_t modbus_port() const;
  /// The Modbus RTU device of table and encoder (SimServerConfig::rtu); empty without RTU.
  std::string modbus_rtu_path() const;
  /// The compass's port path (link_path when configured, else the pty); empty without compass.
  std::string compass_pty_path() const;
  std::string compass_serial() const;

  const SimRigConfig& config() const noexcept;
  SimWorld& world() noexcept;               ///< table and encoder faults, true angles, sim clock
  SimModbusServer& modbus_server() noexcept;  ///< Modbus faults, counters
  /// The simulated compass; throws std::logic_error when the rig has none.
  SimCompass& compass();

 private:
  SimRigConfig config_;
  std::unique_ptr<SimWorld> world_;
  std::unique_ptr<SimModbusServer> server_;
  std::unique_ptr<SimCompass> compass_;
  bool running_ = false;
};

}  // namespace compass::drivers::sim
