// What a run says while it goes: every event is counted (warnings, errors), shown to the
// observer and queued to the store with the run (or as a station event before the run exists);
// the progress state (phase, positions done, positions left, last verification error) is kept
// here and shown with each activity.
//
// Repeated events are coalesced: beyond kEventBurst events of one kind within kEventWindow,
// further ones are only counted, and the next one shown and recorded says how many it stands
// for ("(+N more <kind> events)"); flush() records what is still counted when the run ends. A
// device that fails in a tight loop can neither flood the store nor the output.
//
// Thread safety: none; used from the engine's executor only.
#pragma once

#include <chrono>
#include <map>
#include <optional>
#include <string>

#include "compass/db/run_store.hpp"
#include "compass/rig/station/recorder.hpp"
#include "compass/rig/station/run_observer.hpp"

namespace compass::rig {

inline constexpr int kEventBurst = 10;
inline constexpr std::chrono::seconds kEventWindow{10};

class RunLog {
 public:
  RunLog(RunObserver& observer, Recorder& recorder) : observer_(observer), recorder_(recorder) {}

  /// From now on events belong to this run.
  void set_run(db::RunId run) { run_id_ = run; }
  db::RunId run_id() const { return run_id_; }

  /// Counted, shown and recorded; `station_level`: recorded without the run.
  void event(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level = false,
             EventRole role = EventRole::log);
  /// Records, for every kind, the events still only counted.
  void flush();
  /// Shown only (neither counted nor recorded).
  void show(db::EventLevel level, const std::string& kind, const std::string& detail) {
    observer_.event(level, kind, detail);
  }

  void set_phase(std::string name, int done, int count) {
    phase_ = std::move(name);
    done_ = done;
    count_ = count;
  }
  /// A position of the current phase was committed.
  void position_done(std::optional<double> heading_error_deg);
  void set_remaining(int positions) { remaining_ = positions; }
  void set_total(int positions) { total_ = positions; }
  /// Redraws the progress with `activity`.
  void progress(std::string activity);

  int phase_done() const { return done_; }
  int phase_count() const { return count_; }
  int warnings() const { return warnings_; }
  int errors() const { return errors_; }
  RunObserver& observer() { return observer_; }

 private:
  RunObserver& observer_;
  Recorder& recorder_;
  struct Rate {
    std::chrono::steady_clock::time_point window_start{};
    int in_window = 0;
    int coalesced = 0;  ///< counted, not yet shown
    db::EventLevel level = db::EventLevel::info;
    bool station_level = false;
  };
  void emit(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level,
            EventRole role);

  db::RunId run_id_ = 0;
  std::map<std::string, Rate> rates_;
  std::string phase_ = "connect";
  int done_ = 0;
  int count_ = 0;
  int remaining_ = 0;
  int total_ = 0;
  std::optional<double> last_error_deg_;
  int warnings_ = 0;
  int errors_ = 0;
};

}  // namespace compass::rig
