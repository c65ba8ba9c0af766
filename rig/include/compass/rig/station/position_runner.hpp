// One phase of a run: every scheduled position not yet committed, each moved to, settled,
// sampled and committed with its encoder truth, in the phase's visiting order.
//
// The order: the one recorded with the run when it is resumed, else planned (visit_order.hpp;
// `[schedule] order`, from the home pose for calibration and from the last calibration position
// for verification) and recorded as a `visit_order` event before the phase's first position.
//
// A position: move and settle (TableLink), read the encoder, collect the samples (UnitLink),
// check the table and read the encoder again; a table that moved beyond the in-position window
// or a link re-established meanwhile takes the position again. The truth is the mean of the
// encoder readings before and after sampling. The position and its samples are committed as
// one record (Recorder); only then does it count as done. A table fault stops the table and
// waits for it to be cleared, then repeats the position, up to PositionRules::fault_attempts
// faults of the table's own (an e-stop is the operator's and is not counted); a settle timeout
// stops the table and repeats it, up to PositionRules::settle_attempts; RestartPosition (moved
// table, reconnect, reopened port) repeats it up to PositionRules::restarts times. What the
// unit's link dropped during a phase (garbage, bad checksums, implausible values) is recorded
// as one `dropped_sentences` event at its end.
//
// Thread safety: none; used by one run on the engine's executor.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/awaitable.hpp>

#include "compass/calib/calibration.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/recorder.hpp"
#include "compass/rig/station/run_ledger.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station/table_link.hpp"
#include "compass/rig/station/unit_link.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

struct PositionRules {
  int settle_attempts = 3;  ///< settle timeouts of one position before the run aborts
  /// Table faults at one position (e-stops aside) before the run aborts: a table that is
  /// cleared but faults again on every move (a stalled axis) must not be retried for ever.
  int fault_attempts = 3;
  int restarts = 20;        ///< restarts of one position before the run aborts
};

class PositionRunner {
 public:
  PositionRunner(const StationConfig& config, TableLink& table, UnitLink& unit, Recorder& recorder, RunLedger& ledger,
                 RunLog& log, const StopToken& stop, PositionRules rules = {})
      : config_(config), table_(table), unit_(unit), recorder_(recorder), ledger_(ledger), log_(log), stop_(stop),
        rules_(rules) {}

  /// The calibration the verification positions' errors are shown with.
  void set_calibration(const calib::Calibration& calibration) { calibration_ = calibration; }

  boost::asio::awaitable<void> run_phase(db::Phase phase, const ScheduleConfig& schedule);

 private:
  /// The phase's order: recorded, or planned now and recorded.
  std::vector<int> visiting_order(db::Phase phase, const ScheduleConfig& schedule);
  boost::asio::awaitable<void> take_position(db::Phase phase, int index, const drivers::AxisAngles& setpoint, int count);
  /// One `dropped_sentences` event for what the unit's link dropped since `before`, if anything.
  void record_dropped(const std::string& phase, const drivers::DropCounters& before);

  const StationConfig& config_;
  TableLink& table_;
  UnitLink& unit_;
  Recorder& recorder_;
  RunLedger& ledger_;
  RunLog& log_;
  StopToken stop_;
  PositionRules rules_;
  std::optional<calib::Calibration> calibration_;
};

}  // namespace compass::rig
