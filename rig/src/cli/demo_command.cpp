// `compass-rig demo`: the whole station in one process. Starts the simulated rig (a Modbus TCP
// server on a free loopback port and a compass unit on a pty), then runs the unit through the
// real drivers with the built-in defaults, faster than real time, and prints the summary.
#include <cmath>
#include <iostream>
#include <memory>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/drivers/sim/sim_rig.hpp"
#include "compass/rig/demo.hpp"
#include "compass/rig/station/unit_serial.hpp"
#include "compass/rig/station.hpp"
#include "compass/db/signing.hpp"

namespace compass::rig::cli {

namespace {

struct DemoArgs {
  std::string db = "compass-rig-demo.db";
  std::string unit = "SIM-0001";
  double time_scale = kDemoTimeScale;
  std::string signing_key;
  OutputFlags output;
};

}  // namespace

void add_demo_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<DemoArgs>();
  auto* sub = app.add_subcommand(
      "demo", "Start the simulated rig in-process and run a simulated unit through calibration and certification");
  sub->add_option("--db", args->db, "run store (SQLite) to record into")->capture_default_str();
  sub->add_option("--unit", args->unit, "serial number of the simulated unit")->capture_default_str();
  sub->add_option("--time-scale", args->time_scale, "simulated seconds per wall second")
      ->check(CLI::Range(1.0, 200.0))
      ->capture_default_str();
  sub->add_option("--signing-key", args->signing_key,
                  "station private key (compass-rig keygen) to sign the certificate with (default: unsigned)");
  add_output_flags(*sub, args->output);
  sub->callback([args, &exit_code] {
    if (args->unit.empty()) throw UsageError("--unit: the serial number must not be empty");
    check_unit_serial(args->unit);  // before the simulated unit is made with it
    if (!args->signing_key.empty()) {  // refused before the simulators start
      try {
        (void)db::SigningKey::load(args->signing_key);
      } catch (const db::KeyError& e) {
        throw UsageError(fmt::format("--signing-key: {}", e.what()));
      }
    }
    drivers::sim::SimRigConfig sim_config = demo_sim_config(args->unit, args->time_scale);
    drivers::sim::SimRig rig(sim_config);
    rig.start();
    StationConfig config = demo_station_config(rig.modbus_port(), rig.compass_pty_path(), args->time_scale);
    config.db_path = args->db;
    config.signing_key = args->signing_key;
    RunOptions options;
    options.unit_serial = args->unit;
    options.output = output_mode(args->output);
    options.can_resume = false;  // demo has no --resume: its messages say what fits
    if (options.output != OutputMode::json && options.output != OutputMode::quiet) {
      std::cout << fmt::format("simulated rig: Modbus on {}:{}, unit {} on {}, time x{:g}\n", rig.modbus_host(),
                               rig.modbus_port(), args->unit, rig.compass_pty_path(), args->time_scale)
                << std::flush;
    }
    const RunResult result = run_station(config, options);
    rig.stop();
    if (!result.message.empty()) std::cerr << "compass-rig: " << result.message << '\n';
    exit_code = result.exit_code;
  });
}

}  // namespace compass::rig::cli
