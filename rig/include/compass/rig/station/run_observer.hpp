// What a run tells whoever watches it: events, the progress state, each committed position and
// the summary. RunOutput (run_output.hpp) is the terminal / log / JSON-lines implementation
// that `run` and `demo` use; a line service streams the same calls to its clients.
//
// Every call comes from the engine's executor, in the order things happen; an observer must not
// block for long (the table's heartbeat shares the thread) and must not throw.
#pragma once

#include <cstddef>
#include <optional>
#include <string>
#include <string_view>

#include "compass/db/run_store.hpp"
#include "compass/rig/station/run_summary.hpp"

namespace compass::rig {

/// Where a run stands, for a progress line.
struct ProgressState {
  std::string phase;  ///< "connect", "calibration", "verification", "calibrate", "certify"
  int position = 0;   ///< positions done in this phase
  int positions = 0;  ///< positions in this phase
  int remaining_total = 0;  ///< positions left over both phases (for the ETA)
  int total = 0;            ///< positions over both phases (remaining_total of it left)
  std::optional<double> last_heading_error_deg;  ///< verification: of the last position
  std::string activity;  ///< "moving", "settling", "sampling", "waiting: e-stop pressed", ...
};

/// A position committed to the store.
struct PositionReport {
  std::string phase;  ///< "calibration" or "verification"
  int index = 0;      ///< in its phase's schedule, from 0
  int count = 0;      ///< positions in the phase
  double truth_heading_deg = 0.0;  ///< encoder, from its zero
  double truth_pitch_deg = 0.0;
  double truth_roll_deg = 0.0;
  std::size_t samples = 0;
  std::optional<double> heading_error_deg;  ///< verification: the position's mean error
};

/// How an event is meant to be shown.
enum class EventRole {
  log,            ///< an ordinary event
  ending_reason,  ///< the reason the run ends, which the command also prints as its one-line error
};

class RunObserver {
 public:
  virtual ~RunObserver() = default;
  virtual void event(db::EventLevel level, std::string_view kind, std::string_view detail,
                     EventRole role = EventRole::log) = 0;
  virtual void progress(const ProgressState& state) = 0;
  virtual void position(const PositionReport& position) = 0;
  virtual void summary(const RunSummary& summary) = 0;
  /// The run has its id in the store (new or resumed); a line service answers its start with it.
  virtual void run_begun(db::RunId /*run_id*/) {}
};

}  // namespace compass::rig
