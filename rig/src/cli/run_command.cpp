// Placeholder until the subcommand lands: it reports so instead of pretending to work.
#include "cli/commands.hpp"

namespace compass::rig::cli {

void add_run_command(CLI::App& app, int& exit_code) {
  auto* sub = app.add_subcommand("run", "(not available yet)");
  sub->callback([&exit_code] {
    exit_code = 1;
    throw UsageError("'run' is not available in this build yet");
  });
}

}  // namespace compass::rig::cli
