// `compass-rig run`: one unit through calibration and certification on the configured station.
#include <iostream>
#include <memory>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/rig/station.hpp"

namespace compass::rig::cli {

namespace {

struct RunArgs {
  std::string config_path;
  std::string unit;
  std::string db;
  bool resume = false;
  OutputFlags output;
};

}  // namespace

void add_run_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<RunArgs>();
  auto* sub = app.add_subcommand(
      "run",
      "Drive the station through calibration and verification of one unit, record everything, certify.\n"
      "Exit codes: 0 PASS, 3 FAIL, 1 error, 4 aborted (fault not cleared; resumable), 130/143 interrupted (resumable).");
  sub->add_option("--config", args->config_path, "station configuration (TOML)")->required();
  sub->add_option("--unit", args->unit, "serial number of the unit on the table (checked against the unit)")->required();
  sub->add_option("--db", args->db, "run store (SQLite); default: [store] db of the configuration");
  sub->add_flag("--resume", args->resume, "continue the unit's unfinished run from its last committed position");
  add_output_flags(*sub, args->output);
  sub->callback([args, &exit_code] {
    StationConfig config = load_station_config(args->config_path);
    if (!args->db.empty()) config.db_path = args->db;
    RunOptions options;
    options.unit_serial = args->unit;
    options.resume = args->resume;
    options.output = output_mode(args->output);
    const RunResult result = run_station(config, options);
    if (!result.message.empty()) std::cerr << "compass-rig: " << terminal_safe(result.message, false) << '\n';
    exit_code = result.exit_code;
  });
}

}  // namespace compass::rig::cli
