#include "compass/rig/run_output.hpp"

#include <sys/ioctl.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <iostream>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

namespace compass::rig {

namespace {

std::string utc_timestamp() {
  const auto now = std::chrono::system_clock::now();
  const std::time_t t = std::chrono::system_clock::to_time_t(now);
  const auto ms = std::chrono::duration_cast<std::chrono::milliseconds>(now.time_since_epoch()).count() % 1000;
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%S", &tm);
  return fmt::format("{}.{:03d}Z", buf, static_cast<int>(ms));
}

std::string format_eta(double seconds) {
  if (seconds < 0 || seconds > 1e7) return "--:--";
  const int s = static_cast<int>(seconds + 0.5);
  if (s >= 3600) return fmt::format("{}:{:02d}:{:02d}", s / 3600, (s / 60) % 60, s % 60);
  return fmt::format("{:02d}:{:02d}", s / 60, s % 60);
}

/// Columns of the terminal on stdout (80 when it does not say).
std::size_t terminal_columns() {
  winsize w{};
  if (::ioctl(STDOUT_FILENO, TIOCGWINSZ, &w) == 0 && w.ws_col > 0) return w.ws_col;
  return 80;
}

bool no_color_set() {
  const char* v = std::getenv("NO_COLOR");
  return v != nullptr && v[0] != '\0';
}

}  // namespace

RunOutput::RunOutput(OutputMode mode, std::ostream& out) : mode_(mode), out_(out), started_(std::chrono::steady_clock::now()) {
  if (mode_ == OutputMode::automatic) {
    mode_ = (&out == &std::cout && ::isatty(STDOUT_FILENO)) ? OutputMode::progress : OutputMode::plain;
  }
  // --plain promises no escape code at all, --json is data.
  colour_ = mode_ != OutputMode::json && mode_ != OutputMode::plain && &out == &std::cout && ::isatty(STDOUT_FILENO) &&
            !no_color_set();
  last_position_time_ = started_;
}

RunOutput::~RunOutput() { clear_line(); }

void RunOutput::check_stream() {
  if (!out_) closed_ = true;
}

void RunOutput::clear_line() {
  if (line_drawn_ && !closed_) {
    out_ << "\r\033[K" << std::flush;
    check_stream();
  }
  line_drawn_ = false;
}

void RunOutput::print_line(std::string_view line) {
  clear_line();
  if (closed_) return;
  out_ << line << '\n';
  if (mode_ == OutputMode::progress) progress(last_state_);
  out_ << std::flush;
  check_stream();
}

void RunOutput::event(db::EventLevel level, std::string_view kind, std::string_view detail, EventRole role) {
  if (closed_) return;
  // The command prints the reason the run ends as its one-line error: a person reads it once.
  if (role == EventRole::ending_reason && mode_ != OutputMode::json) return;
  switch (mode_) {
    case OutputMode::json: {
      nlohmann::json j{{"type", "event"}, {"time", utc_timestamp()}, {"level", db::to_string(level)},
                       {"kind", std::string(kind)}, {"detail", std::string(detail)}};
      out_ << j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) << '\n' << std::flush;
      check_stream();
      return;
    }
    case OutputMode::quiet:
      if (level != db::EventLevel::warning && level != db::EventLevel::error) return;
      break;
    default:
      if (level == db::EventLevel::debug) return;
      break;
  }
  print_line(fmt::format("{} {:<7} {}: {}", utc_timestamp(), db::to_string(level), kind, detail));
}

void RunOutput::position(const PositionReport& p) {
  const auto now = std::chrono::steady_clock::now();
  const double dt = std::chrono::duration<double>(now - last_position_time_).count();
  last_position_time_ = now;
  ++positions_done_;
  seconds_per_position_ = positions_done_ == 1 ? dt : 0.8 * seconds_per_position_ + 0.2 * dt;

  if (closed_) return;
  if (mode_ == OutputMode::json) {
    nlohmann::json j{{"type", "position"},      {"time", utc_timestamp()},
                     {"phase", p.phase},        {"index", p.index},
                     {"count", p.count},        {"truth_heading_deg", p.truth_heading_deg},
                     {"truth_pitch_deg", p.truth_pitch_deg}, {"truth_roll_deg", p.truth_roll_deg},
                     {"samples", p.samples}};
    if (p.heading_error_deg) j["heading_error_deg"] = *p.heading_error_deg;
    out_ << j.dump() << '\n' << std::flush;
    check_stream();
    return;
  }
  if (mode_ != OutputMode::plain) return;
  std::string line = fmt::format("{} info    position: {} {}/{} heading {:.3f} pitch {:.3f} roll {:.3f}, {} samples",
                                 utc_timestamp(), p.phase, p.index + 1, p.count, p.truth_heading_deg, p.truth_pitch_deg,
                                 p.truth_roll_deg, p.samples);
  if (p.heading_error_deg) line += fmt::format(", heading error {:+.3f} deg", *p.heading_error_deg);
  print_line(line);
}

void RunOutput::progress(const ProgressState& state) {
  last_state_ = state;
  if (mode_ != OutputMode::progress || closed_) return;
  const auto now = std::chrono::steady_clock::now();
  if (line_drawn_ && now - last_draw_ < std::chrono::milliseconds(100)) return;
  last_draw_ = now;
  // The bar: the share of the run's positions (both phases) done; full while fitting and certifying.
  constexpr int kBarWidth = 20;
  const int total = std::max(state.total, 0);
  const int done = total > 0 ? std::clamp(total - state.remaining_total, 0, total) : 0;
  const double fraction = total > 0 ? static_cast<double>(done) / total : 0.0;
  const int filled = static_cast<int>(fraction * kBarWidth + 1e-9);
  std::string line = fmt::format("[{}{}] {:3d}% ", std::string(static_cast<std::size_t>(filled), '#'),
                                 std::string(static_cast<std::size_t>(kBarWidth - filled), '-'),
                                 static_cast<int>(fraction * 100.0 + 1e-9));
  line += state.phase;
  if (state.positions > 0) line += fmt::format(" {}/{}", state.position, state.positions);
  if (!state.activity.empty()) line += " " + state.activity;
  line += " ETA " + (state.remaining_total == 0 && total > 0 ? std::string("00:00")
                     : positions_done_ > 0 ? format_eta(state.remaining_total * seconds_per_position_)
                                           : std::string("--:--"));
  line += " elapsed " + format_eta(std::chrono::duration<double>(now - started_).count());
  if (state.last_heading_error_deg) line += fmt::format(" last error {:+.3f} deg", *state.last_heading_error_deg);
  // Never wider than the terminal: a wrapped line cannot be redrawn with \r.
  const std::size_t width = std::clamp<std::size_t>(terminal_columns(), 20, 400) - 1;
  if (line.size() > width) line.resize(width);
  out_ << "\r\033[K" << line << std::flush;
  line_drawn_ = true;
  check_stream();
}

void RunOutput::summary(const RunSummary& s) {
  clear_line();
  if (closed_) return;
  if (mode_ == OutputMode::json) {
    out_ << summary_json(s).dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) << '\n' << std::flush;
  } else {
    out_ << summary_text(s, colour_) << std::flush;
  }
  check_stream();
}

}  // namespace compass::rig
