// Placeholder until the subcommand lands: it reports so instead of pretending to work.
#include "cli/commands.hpp"

namespace compass::rig::cli {

void add_export_command(CLI::App& app, int& exit_code) {
  auto* sub = app.add_subcommand("export", "(not available yet)");
  sub->callback([&exit_code] {
    exit_code = 1;
    throw UsageError("'export' is not available in this build yet");
  });
}

}  // namespace compass::rig::cli
