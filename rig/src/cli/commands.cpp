#include <cmath>
#include <exception>
#include <iostream>
#include <string>

#include <fmt/format.h>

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

CLI::Validator at_least(double min, bool inclusive) {
  return CLI::Validator(
      [min, inclusive](std::string& input) -> std::string {
        std::size_t used = 0;
        double value = 0.0;
        try {
          value = std::stod(input, &used);
        } catch (const std::exception&) {
          used = 0;
        }
        if (used == 0 || used != input.size() || !std::isfinite(value)) return "'" + input + "' is not a number";
        if (inclusive ? value < min : value <= min)
          return input + fmt::format(" is not {} {:g}", inclusive ? "at least" : "above", min);
        return {};
      },
      fmt::format("NUMBER {} {:g}", inclusive ? ">=" : ">", min));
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
    if (e.get_exit_code() == 0) return app.exit(e);  // --help, --version
    // A usage error is one line, like every other error (CLI11 would add a second line and
    // exit with its own codes): exit 1, "bad input".
    std::string where = "compass-rig";
    for (const CLI::App* sub : app.get_subcommands()) where += " " + sub->get_name();
    std::cerr << where << ": " << e.what() << " (see " << where << " --help)\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "compass-rig: " << e.what() << '\n';
    return 1;
  }
  return exit_code;
}

}  // namespace compass::rig
