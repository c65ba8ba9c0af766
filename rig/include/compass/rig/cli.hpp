// The command-line app: one executable, one subcommand per job (docs/cli.md).
//
// Every subcommand registers itself on the app in its own file under src/cli/. A subcommand
// that fails throws; run_cli() turns any exception into one line on stderr and a non-zero
// exit code, so no bad input ever crashes the program.
#pragma once

namespace compass::rig {

/// Parses argv, runs the chosen subcommand and returns the process exit code.
int run_cli(int argc, char** argv);

}  // namespace compass::rig
