#include <cerrno>
#include <cmath>
#include <cstring>
#include <exception>
#include <iostream>
#include <mutex>
#include <optional>
#include <streambuf>
#include <string>

#include <unistd.h>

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

std::string terminal_safe(std::string_view text, bool escape_backslash) {
  std::string out;
  out.reserve(text.size());
  const auto hex = [&out](unsigned char b) { out += fmt::format("\\x{:02x}", b); };
  for (std::size_t i = 0; i < text.size();) {
    const auto c = static_cast<unsigned char>(text[i]);
    if (c == '\\' && escape_backslash) {
      out += "\\\\";
      ++i;
      continue;
    }
    if (c < 0x20 || c == 0x7f) {
      hex(c);
      ++i;
      continue;
    }
    if (c < 0x80) {
      out += static_cast<char>(c);
      ++i;
      continue;
    }
    // A well-formed UTF-8 sequence (no overlong forms, no surrogates, <= U+10FFFF) is kept,
    // except the C1 controls U+0080..U+009F (a terminal takes U+009B as CSI).
    const std::size_t length = c >= 0xf0 ? 4 : c >= 0xe0 ? 3 : c >= 0xc2 ? 2 : 0;
    bool ok = length > 0 && c <= 0xf4 && i + length <= text.size();
    char32_t cp = ok ? c & (0x7f >> length) : 0;
    for (std::size_t k = 1; ok && k < length; ++k) {
      const auto cc = static_cast<unsigned char>(text[i + k]);
      ok = (cc & 0xc0) == 0x80;
      cp = (cp << 6) | (cc & 0x3f);
    }
    if (ok) {
      ok = !(length == 3 && cp < 0x800) && !(length == 4 && (cp < 0x10000 || cp > 0x10ffff)) &&
           !(cp >= 0xd800 && cp <= 0xdfff) && !(cp >= 0x80 && cp <= 0x9f);
    }
    if (!ok) {
      hex(c);
      ++i;
      continue;
    }
    out.append(text.substr(i, length));
    i += length;
  }
  return out;
}

namespace {

/// std::cout's buffer while run_cli() runs: writes to fd 1 and keeps the errno of the first
/// failed write (stdio's buffer forgets it), so that finish_stdout() can say why. Thread-safe:
/// every character goes through the virtual functions, under one mutex.
class StdoutBuffer final : public std::streambuf {
 public:
  ~StdoutBuffer() override { sync(); }
  int error() {
    std::lock_guard lock(mutex_);
    return error_;
  }

 protected:
  std::streamsize xsputn(const char* s, std::streamsize n) override {
    std::lock_guard lock(mutex_);
    if (error_ != 0) return 0;
    pending_.append(s, static_cast<std::size_t>(n));
    if (pending_.size() >= kFlushAt) drain();
    return error_ != 0 ? 0 : n;
  }
  int_type overflow(int_type ch) override {
    if (traits_type::eq_int_type(ch, traits_type::eof())) return sync() == 0 ? traits_type::not_eof(ch) : ch;
    const char c = traits_type::to_char_type(ch);
    return xsputn(&c, 1) == 1 ? ch : traits_type::eof();
  }
  int sync() override {
    std::lock_guard lock(mutex_);
    drain();
    return error_ != 0 ? -1 : 0;
  }

 private:
  static constexpr std::size_t kFlushAt = 1 << 16;
  void drain() {
    std::size_t done = 0;
    while (error_ == 0 && done < pending_.size()) {
      const ssize_t n = ::write(STDOUT_FILENO, pending_.data() + done, pending_.size() - done);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) {
        error_ = n < 0 ? errno : EIO;
        break;
      }
      done += static_cast<std::size_t>(n);
    }
    pending_.clear();
  }
  std::mutex mutex_;
  std::string pending_;
  int error_ = 0;
};

// Static initialisation of this file runs after <iostream>'s: the buffer std::cout starts
// with (an in-process caller may have swapped in its own since).
std::streambuf* const initial_cout_buffer = std::cout.rdbuf();
StdoutBuffer* active_stdout = nullptr;

/// Puts a StdoutBuffer under std::cout for its lifetime, unless a caller redirected std::cout.
class ScopedStdout {
 public:
  ScopedStdout() {
    if (std::cout.rdbuf() != initial_cout_buffer) return;
    std::cout.flush();
    buffer_.emplace();
    previous_ = std::cout.rdbuf(&*buffer_);
    active_stdout = &*buffer_;
  }
  ~ScopedStdout() {
    if (!buffer_) return;
    std::cout.flush();
    std::cout.rdbuf(previous_);
    active_stdout = nullptr;
  }
  ScopedStdout(const ScopedStdout&) = delete;
  ScopedStdout& operator=(const ScopedStdout&) = delete;

 private:
  std::optional<StdoutBuffer> buffer_;
  std::streambuf* previous_ = nullptr;
};

}  // namespace

void finish_stdout() {
  std::cout.flush();
  const int err = active_stdout != nullptr ? active_stdout->error() : 0;
  if (err == 0 && std::cout.good()) return;
  std::cout.clear();
  throw UsageError(fmt::format("cannot write to standard output ({})",
                               err != 0 ? std::strerror(err) : "write error"));
}

OutputMode output_mode(const OutputFlags& flags) {
  return flags.json ? OutputMode::json
         : flags.quiet ? OutputMode::quiet
         : flags.plain ? OutputMode::plain
                       : OutputMode::automatic;
}

}  // namespace cli

int run_cli(int argc, char** argv) {
  const cli::ScopedStdout stdout_buffer;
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
  cli::add_keygen_command(app, exit_code);
  cli::add_sync_command(app, exit_code);
  cli::add_serve_command(app, exit_code);

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    if (e.get_exit_code() == 0) return app.exit(e);  // --help, --version
    // A usage error is one line, like every other error (CLI11 would add a second line and
    // exit with its own codes): exit 1, "bad input". CLI11 quotes the arguments as given.
    std::string where = "compass-rig";
    for (const CLI::App* sub : app.get_subcommands()) where += " " + sub->get_name();
    if (app.get_subcommands().empty() && argc > 1 && argv[1][0] != '-') {
      std::cerr << where << ": unknown subcommand '" << cli::terminal_safe(argv[1], false) << "' (see " << where
                << " --help)\n";
      return 1;
    }
    std::cerr << where << ": " << cli::terminal_safe(e.what(), false) << " (see " << where << " --help)\n";
    return 1;
  } catch (const std::exception& e) {
    // Messages may quote stored or device text: one line, no terminal controls. What they
    // quote is escaped already ("a\nb"): a backslash stays one.
    std::cerr << "compass-rig: " << cli::terminal_safe(e.what(), false) << '\n';
    return 1;
  }
  return exit_code;
}

}  // namespace compass::rig
