// Registration of each subcommand on the top-level app (one file per subcommand).
#pragma once

#include <stdexcept>
#include <string>
#include <string_view>

#include <CLI/CLI.hpp>

#include "compass/rig/run_output.hpp"

namespace compass::rig::cli {

/// A failure the user can act on; main prints what() as the one-line reason.
class UsageError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// The output flags of `run` and `demo`: --quiet/-q (excludes --json), --json, --plain.
struct OutputFlags {
  bool quiet = false;
  bool json = false;
  bool plain = false;
};
void add_output_flags(CLI::App& sub, OutputFlags& flags);
/// json, else quiet, else plain, else automatic.
OutputMode output_mode(const OutputFlags& flags);

/// A numeric option that must be >= `min` (> `min` when not `inclusive`), with a short
/// one-line message (CLI11's own PositiveNumber prints the whole double range).
CLI::Validator at_least(double min, bool inclusive = true);

/// Text from the store or a device made safe for a terminal, on one line: control characters
/// (C0, DEL, C1), bytes that are not UTF-8 and the backslash are written as \xHH (backslash as
/// \\); printable UTF-8 is kept. Without `escape_backslash` a backslash stays as it is: for a
/// message, whose quoted text is escaped already ("a\nb"), as the last guard of its one line.
std::string terminal_safe(std::string_view text, bool escape_backslash = true);

/// Flushes stdout and throws UsageError ("cannot write to standard output (reason)") if any
/// write to it failed: a command whose output is its result ends with this, so that a full disk
/// or a closed pipe is an error, not a truncated success.
void finish_stdout();

/// Each add_* installs a subcommand whose callback sets `exit_code` (0 on success) or throws.
void add_calibrate_command(CLI::App& app, int& exit_code);
void add_sim_command(CLI::App& app, int& exit_code);
void add_run_command(CLI::App& app, int& exit_code);
void add_demo_command(CLI::App& app, int& exit_code);
void add_ports_command(CLI::App& app, int& exit_code);
void add_replay_command(CLI::App& app, int& exit_code);
void add_export_command(CLI::App& app, int& exit_code);
void add_verify_command(CLI::App& app, int& exit_code);
void add_report_command(CLI::App& app, int& exit_code);
void add_keygen_command(CLI::App& app, int& exit_code);
void add_sync_command(CLI::App& app, int& exit_code);
void add_serve_command(CLI::App& app, int& exit_code);

}  // namespace compass::rig::cli
