// `compass-rig run`: one unit through calibration and certification on the configured station.
// A run that stays resumable (a stop, a signal, a fault: exit 4, 130, 143) ends with the command
// that continues it (station.md, "Resuming"): this binary with the arguments it was given plus
// --resume, shell-quoted, on stdout after the one-line reason on stderr.
#include <algorithm>
#include <filesystem>
#include <iostream>
#include <memory>
#include <string>
#include <system_error>
#include <vector>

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

/// `word` as one shell word: as it is when it holds only safe characters, else in single quotes.
std::string shell_quote(const std::string& word) {
  const bool safe = !word.empty() && word.find_first_not_of("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"
                                                           "0123456789_./=:,+@%-") == std::string::npos;
  if (safe) return word;
  std::string out = "'";
  for (char c : word) out += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return out + "'";
}

/// This very binary (the running executable), so that the command runs what just ran.
std::string this_binary() {
  std::error_code ec;
  const std::filesystem::path self = std::filesystem::read_symlink("/proc/self/exe", ec);
  if (ec || !std::filesystem::exists(self, ec)) return "compass-rig";
  return self.string();
}

/// `path` made absolute, so that the printed command runs from any directory.
std::string absolute_path(const std::string& path) {
  std::error_code ec;
  const std::filesystem::path p = std::filesystem::absolute(path, ec);
  return ec ? path : p.lexically_normal().string();
}

/// The command that continues the run: the same arguments (paths made absolute), --resume
/// added; empty when a word holds a control character, which no quoting shows faithfully.
std::string resume_command(const RunArgs& a) {
  std::vector<std::string> words{this_binary(), "run", "--config", absolute_path(a.config_path), "--unit", a.unit};
  if (!a.db.empty()) words.insert(words.end(), {"--db", absolute_path(a.db)});
  if (a.output.json) words.emplace_back("--json");
  if (a.output.quiet) words.emplace_back("--quiet");
  if (a.output.plain) words.emplace_back("--plain");
  words.emplace_back("--resume");
  std::string line;
  for (const std::string& w : words) {
    if (std::any_of(w.begin(), w.end(), [](char c) { return static_cast<unsigned char>(c) < 0x20 || c == 0x7f; }))
      return {};
    line += (line.empty() ? "" : " ") + shell_quote(w);
  }
  return line;
}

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
    // Not in --json: its standard output is JSON lines only.
    if (result.resumable && !args->output.json) {
      std::cerr << std::flush;
      const std::string command = resume_command(*args);
      std::cout << "to continue the run: "
                << (command.empty() ? "the same command with --resume (an argument holds a control character)" : command)
                << '\n'
                << std::flush;
    }
    exit_code = result.exit_code;
  });
}

}  // namespace compass::rig::cli
