// What a run tells the operator while it goes: log lines, a live progress line, a summary.
//
// Modes: `progress` (a terminal: one status line redrawn with \r, log lines printed above
// it: a bar with the percentage of the run's positions done, the phase, the activity and the
// ETA), `plain` (not a terminal: one timestamped line per event and per committed position),
// `quiet` (warnings, errors and the summary only) and `json` (one JSON object per line:
// {"type": "event" | "position" | "phase" | "summary", ...}). Everything goes to one stream
// (stdout by default); the one-line error reason of a failed command goes to stderr (run_cli),
// so an event that is that reason (EventRole::ending_reason) is not printed again, except as
// a json record. An output that cannot be written any more (a closed pipe, a full disk) ends
// the output, not the run: RunOutput stops writing and the run goes on.
//
// Colour: when the stream is std::cout on a terminal and NO_COLOR is unset or empty
// (https://no-color.org), the summary's PASS, MARGINAL and FAIL are coloured (in every mode but
// json); otherwise no escape code is ever written, so logs and pipes read as plain text.
//
// RunOutput is the RunObserver of `run` and `demo`.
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
#include "compass/rig/station/run_observer.hpp"

namespace compass::rig {

enum class OutputMode { automatic, progress, plain, quiet, json };

class RunOutput final : public RunObserver {
 public:
  /// `automatic` picks progress on a terminal, plain otherwise.
  explicit RunOutput(OutputMode mode, std::ostream& out);
  ~RunOutput() override;

  OutputMode mode() const noexcept { return mode_; }
  /// True when the summary is written in colour (see above).
  bool colour() const noexcept { return colour_; }
  /// True once a write failed (the reader went away); nothing more is written.
  bool closed() const noexcept { return closed_; }
  std::ostream& stream() noexcept { return out_; }

  /// A log line (and in json mode an "event" object).
  void event(db::EventLevel level, std::string_view kind, std::string_view detail,
             EventRole role = EventRole::log) override;
  /// A committed position.
  void position(const PositionReport& position) override;
  /// Redraws the progress line (progress mode only; rate-limited).
  void progress(const ProgressState& state) override;
  /// The summary block or, in json mode, its JSON object line.
  void summary(const RunSummary& summary) override;
  /// Clears the progress line, if one is drawn.
  void clear_line();

 private:
  void print_line(std::string_view line);
  /// After a write: a failed stream stays closed.
  void check_stream();

  OutputMode mode_;
  std::ostream& out_;
  bool colour_ = false;
  bool line_drawn_ = false;
  bool closed_ = false;
  std::chrono::steady_clock::time_point started_;
  std::chrono::steady_clock::time_point last_draw_{};
  std::chrono::steady_clock::time_point last_position_time_{};
  double seconds_per_position_ = 0.0;  ///< smoothed, for the ETA
  int positions_done_ = 0;
  ProgressState last_state_;
};

}  // namespace compass::rig
