// A simulated station: world, Modbus server and compass, started and stopped together.
#include "compass/drivers/sim/sim_rig.hpp"

#include <algorithm>
#include <random>
#include <stdexcept>

namespace compass::drivers::sim {

calib::SensorErrorModel default_unit_errors() {
  std::mt19937_64 rng(2024);
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.001;
  bounds.accel_noise_sigma_mps2 = 0.003;
  return calib::random_error_model(rng, bounds);
}

SimRigConfig::SimRigConfig() { compass.errors = default_unit_errors(); }

SimRig::SimRig(SimRigConfig config) : config_(std::move(config)) {
  config_.compass.time_scale = config_.world.time_scale;
  if (config_.enable_compass && config_.compass.latency_ms > 0) {  // the compass looks back that far
    config_.world.history_s = std::max(config_.world.history_s, config_.compass.latency_ms / 1000.0 + 0.1);
  }
  world_ = std::make_unique<SimWorld>(config_.world);
  server_ = std::make_unique<SimModbusServer>(config_.server, *world_);
}

SimRig::~SimRig() { stop(); }

void SimRig::start() {
  if (running_) return;
  server_->start();
  if (config_.enable_compass) {
    try {
      SimWorld* world = world_.get();
      compass_ = std::make_unique<SimCompass>(
          config_.compass, TrueAnglesAgo([world](std::chrono::duration<double> age) { return world->true_angles_ago(age); }));
      compass_->start();
    } catch (...) {
      compass_.reset();
      server_->stop();
      throw;
    }
  }
  running_ = true;
}

void SimRig::stop() {
  if (compass_) compass_->stop();
  server_->stop();
  running_ = false;
}

bool SimRig::running() const noexcept { return running_; }
std::string SimRig::modbus_host() const { return server_->host(); }
std::uint16_t SimRig::modbus_port() const { return server_->port(); }
std::string SimRig::modbus_rtu_path() const { return server_->rtu_path(); }
std::string SimRig::compass_pty_path() const { return compass_ ? compass_->port_path() : std::string(); }
std::string SimRig::compass_serial() const { return config_.compass.serial; }
const SimRigConfig& SimRig::config() const noexcept { return config_; }
SimWorld& SimRig::world() noexcept { return *world_; }
SimModbusServer& SimRig::modbus_server() noexcept { return *server_; }

SimCompass& SimRig::compass() {
  if (!compass_) throw std::logic_error("this simulated rig has no compass (enable_compass = false or not started)");
  return *compass_;
}

}  // namespace compass::drivers::sim
