#include <exception>
#include <iostream>

#include "cli/commands.hpp"
#include "compass/rig/cli.hpp"
#include "compass/rig/version.hpp"

namespace compass::rig {

namespace cli {

void add_output_flags(CLI::App& sub, OutputFlags& flags) {
  auto* quiet = sub.add_flag("--quiet,-q", flags.quiet, "print warnings, errors and the summary only");
  auto* json = sub.add_flag("--json", flags.json, "one JSON object per line (events, positions, summary)");
  sub.add_flag("--plain", flags.plain, "plain log lines even on a terminal");
  quiet->excludes(json);
}

OutputMode output_mode(const OutputFlags& flags) {
  return flags.json ? OutputMode::json
         : flags.quiet ? OutputMode::quiet
         : flags.plain ? OutputMode::plain
                       : OutputMode::automatic;
}

}  // namespace cli

int run_cli(int argc, char** argv) {
  CLI::App app{"compass-rig: calibrate and certify magnetic compass units on a turntable rig"};
  app.set_version_flag("--version", std::string(kVersion) + " (" + git_revision() + ")");
  app.require_subcommand(1);

  int exit_code = 0;
  cli::add_calibrate_command(app, exit_code);
  cli::add_sim_command(app, exit_code);
  cli::add_run_command(app, exit_code);
  cli::add_demo_command(app, exit_code);
  cli::add_ports_command(app, exit_code);
  cli::add_replay_command(app, exit_code);
  cli::add_export_command(app, exit_code);
  cli::add_verify_command(app, exit_code);
  cli::add_report_command(app, exit_code);

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const std::exception& e) {
    std::cerr << "compass-rig: " << e.what() << '\n';
    return 1;
  }
  return exit_code;
}

}  // namespace compass::rig
