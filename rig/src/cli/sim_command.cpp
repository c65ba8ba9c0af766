// `compass-rig sim`: the simulated turntable + encoder (Modbus TCP, and RTU on a pty with --rtu
// or `[server] transport = "rtu"`) and compass unit (pty),
// running until SIGINT or SIGTERM. With --print-json, one line on stdout says where they are.
#include <csignal>
#include <iostream>
#include <optional>
#include <string>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "cli/commands.hpp"
#include "compass/drivers/sim/sim_rig.hpp"
#include "sim_config.hpp"

namespace compass::rig::cli {

namespace {

struct SimOptions {
  std::string config_file;
  std::optional<int> port;
  std::optional<double> time_scale;
  bool print_json = false;
  bool rtu = false;
};

/// Blocks SIGINT/SIGTERM in every thread started after it (they are taken by sigwait) and
/// restores the previous mask when it goes.
class BlockedStopSignals {
 public:
  BlockedStopSignals() {
    sigemptyset(&set_);
    sigaddset(&set_, SIGINT);
    sigaddset(&set_, SIGTERM);
    pthread_sigmask(SIG_BLOCK, &set_, &previous_);
  }
  ~BlockedStopSignals() { pthread_sigmask(SIG_SETMASK, &previous_, nullptr); }
  BlockedStopSignals(const BlockedStopSignals&) = delete;
  BlockedStopSignals& operator=(const BlockedStopSignals&) = delete;

  int wait() const {
    int signal = 0;
    sigwait(&set_, &signal);
    return signal;
  }

 private:
  sigset_t set_{};
  sigset_t previous_{};
};

std::string json_string(const std::string& s) { return nlohmann::json(s).dump(); }

void run_sim(const SimOptions& o) {
  drivers::sim::SimRigConfig config = o.config_file.empty() ? default_sim_config() : load_sim_config(o.config_file);
  if (o.port) config.server.port = static_cast<std::uint16_t>(*o.port);
  if (o.time_scale) config.world.time_scale = *o.time_scale;
  if (o.rtu) config.server.rtu.enabled = true;

  BlockedStopSignals signals;  // before any simulator thread exists
  drivers::sim::SimRig rig(config);
  rig.start();

  const std::string pty = rig.compass_pty_path();
  const std::string rtu = rig.modbus_rtu_path();
  if (o.print_json) {
    const std::string rtu_key = rtu.empty() ? std::string() : fmt::format(R"(, "modbus_rtu": {})", json_string(rtu));
    std::cout << fmt::format(R"({{"modbus": {{"host": {}, "port": {}}}, "compass_pty": {}, "compass_serial": {}{}}})",
                             json_string(rig.modbus_host()), rig.modbus_port(),
                             pty.empty() ? std::string("null") : json_string(pty), json_string(rig.compass_serial()),
                             rtu_key)
              << std::endl;
  } else {
    const auto& s = rig.config().server;
    std::cout << fmt::format("turntable (unit {}) and encoder (unit {}): modbus tcp://{}:{}\n", s.turntable_unit_id,
                             s.encoder_unit_id, rig.modbus_host(), rig.modbus_port());
    if (!rtu.empty()) {
      std::cout << fmt::format("turntable (unit {}) and encoder (unit {}): modbus rtu {} ({} baud, parity {}, 8 data, 1 stop)\n",
                               s.turntable_unit_id, s.encoder_unit_id, rtu, s.rtu.baud, s.rtu.parity);
    }
    if (pty.empty()) {
      std::cout << "compass unit: disabled\n";
    } else {
      std::cout << fmt::format("compass unit {}: {}\n", rig.compass_serial(), pty);
    }
    std::cout << fmt::format("time scale {}; stop with Ctrl-C (SIGINT) or SIGTERM", config.world.time_scale)
              << std::endl;
  }
  signals.wait();
  rig.stop();
}

}  // namespace

void add_sim_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<SimOptions>();
  auto* sub = app.add_subcommand(
      "sim",
      "Run the simulated turntable + encoder (Modbus TCP server; with --rtu also Modbus RTU on a pty) and compass "
      "unit (pty) until SIGINT/SIGTERM");
  sub->add_option("--config", options->config_file, "Simulator configuration (TOML, see docs/simulator.md)")
      ->check(CLI::ExistingFile);
  sub->add_option("--port", options->port, "Modbus TCP port on 127.0.0.1 (default 1502, 0 = any free port)")
      ->check(CLI::Range(0, 65535));
  sub->add_option("--time-scale", options->time_scale, "Sim seconds per wall second (default 1)")
      ->check(at_least(0.0, false));
  sub->add_flag("--rtu", options->rtu,
                "Also serve table and encoder over Modbus RTU on a pty (path printed; see [server] rtu_link)");
  sub->add_flag("--print-json", options->print_json, "When ready, print one JSON line saying where the devices are");
  sub->callback([options, &exit_code] {
    run_sim(*options);
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
