// What a run tells the operator while it goes: log lines, a live progress line, a summary.
//
// Modes: `progress` (a terminal: one status line redrawn with \r, log lines printed above
// it), `plain` (not a terminal: one timestamped line per event and per committed position),
// `quiet` (warnings, errors and the summary only) and `json` (one JSON object per line:
// {"type": "event" | "position" | "phase" | "summary", ...}). Everything goes to one stream
// (stdout by default); the one-line error reason of a failed command goes to stderr (run_cli).
//
// Thread safety: none; used from the run's io_context thread only.
#pragma once

#include <chrono>
#include <cstdint>
#include <iosfwd>
#include <optional>
#include <string>
#include <string_view>

#include "compass/db/run_store.hpp"

namespace compass::rig {

enum class OutputMode { automatic, progress, plain, quiet, json };

/// Where a run stands, for the progress line.
struct ProgressState {
  std::string phase;  ///< "connect", "calibration", "verification", "certify", ...
  int position = 0;   ///< positions done in this phase
  int positions = 0;  ///< positions in this phase
  int remaining_total = 0;  ///< positions left over both phases (for the ETA)
  std::optional<double> last_heading_error_deg;  ///< verification: of the last position
  std::string activity;  ///< "moving", "settling", "sampling", "fault: e-stop", ...
};

class RunOutput {
 public:
  /// `automatic` picks progress on a terminal, plain otherwise.
  explicit RunOutput(OutputMode mode, std::ostream& out);
  ~RunOutput();

  OutputMode mode() const noexcept { return mode_; }
  std::ostream& stream() noexcept { return out_; }

  /// A log line (and in json mode an "event" object).
  void event(db::EventLevel level, std::string_view kind, std::string_view detail);
  /// A committed position.
  void position(std::string_view phase, int index, int count, double truth_heading_deg, double truth_pitch_deg,
                double truth_roll_deg, std::size_t samples, std::optional<double> heading_error_deg);
  /// Redraws the progress line (progress mode only; rate-limited).
  void progress(const ProgressState& state);
  /// A block of text (the summary) or, in json mode, the given JSON object line.
  void summary(std::string_view text, std::string_view json_line);
  /// Clears the progress line, if one is drawn.
  void clear_line();

 private:
  void print_line(std::string_view line);

  OutputMode mode_;
  std::ostream& out_;
  bool line_drawn_ = false;
  std::chrono::steady_clock::time_point started_;
  std::chrono::steady_clock::time_point last_draw_{};
  std::chrono::steady_clock::time_point last_position_time_{};
  double seconds_per_position_ = 0.0;  ///< smoothed, for the ETA
  int positions_done_ = 0;
  ProgressState last_state_;
};

}  // namespace compass::rig
