// The run's record in the store: where it begins and how it ends.
//
// begin(): registers the station and the unit, marks runs a killed process left `running` as
// `interrupted`, then either resumes the unit's unfinished run (--resume; its north offset,
// limit and committed positions, after checking that the configured schedule is the one it was
// started with) or marks it `aborted` (superseded) and begins a new run with the effective
// configuration. The ledger then knows which positions of each phase are committed, so the
// runner skips them and the progress counts what is left, and the visiting order each phase was
// recorded with (a `visit_order` event), which a resumed run keeps. finish()/end_unfinished() set the
// run's final state. Every store call is a Recorder query, off the I/O thread.
//
// Thread safety: none; used by one run on the engine's executor.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/awaitable.hpp>

#include "compass/db/run_store.hpp"
#include "compass/drivers/compass_unit.hpp"
#include "compass/rig/station/recorder.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// What the operator asked for.
struct UnitRequest {
  std::string unit_serial;  ///< the unit the operator says is on the table
  bool resume = false;      ///< continue the unit's unfinished run
  std::string config_text;  ///< recorded with the run; empty: to_toml(config)
  /// The command can continue a run (`run --resume`); false for `demo`, whose messages then
  /// give the advice that fits it.
  bool can_resume = true;
};

/// The event a phase's visiting order is recorded with: "<phase> order <how>: ...: 3,1,2"
/// (1-based schedule indices after the last ": ").
inline constexpr const char* kVisitOrderEvent = "visit_order";

struct RecordedOrder {
  std::optional<db::Phase> phase;  ///< none: not a visiting order's event
  std::string order_text;
};
RecordedOrder parse_visit_order_event(std::string_view detail);

class RunLedger {
 public:
  RunLedger(const StationConfig& config, Recorder& recorder, RunLog& log) : config_(config), recorder_(recorder), log_(log) {}

  boost::asio::awaitable<void> begin(const drivers::UnitIdentity& identity, const UnitRequest& request);
  /// Sets the state of the run (completed with its verdict, ...).
  boost::asio::awaitable<void> finish(db::RunState state, const std::string& detail);
  /// After a failure: a run still `running` becomes `interrupted` (resumable) or `failed`.
  boost::asio::awaitable<void> end_unfinished(bool resumable, const std::string& why);

  db::RunId run_id() const { return run_id_; }
  double north_offset_deg() const { return north_offset_deg_; }
  double limit_deg() const { return limit_deg_; }
  bool completed() const { return completed_; }

  const std::vector<std::int32_t>& committed(db::Phase phase) const {
    return phase == db::Phase::calibration ? resume_.calibration_indices : resume_.verification_indices;
  }
  bool is_committed(db::Phase phase, int index) const;

  /// The visiting order of a phase: the one recorded with the run (a resumed run keeps it), or
  /// the one set_order() was given; none before either.
  const std::optional<std::vector<int>>& order(db::Phase phase) const {
    return phase == db::Phase::calibration ? calibration_order_ : verification_order_;
  }
  void set_order(db::Phase phase, std::vector<int> order) {
    (phase == db::Phase::calibration ? calibration_order_ : verification_order_) = std::move(order);
  }
  void mark_committed(db::Phase phase, int index);
  /// Positions of both phases not yet committed.
  int remaining() const;

 private:
  const StationConfig& config_;
  Recorder& recorder_;
  RunLog& log_;
  db::RunId run_id_ = 0;
  double north_offset_deg_ = 0.0;
  double limit_deg_ = 0.5;
  db::ResumePoint resume_;
  std::optional<std::vector<int>> calibration_order_;
  std::optional<std::vector<int>> verification_order_;
  bool completed_ = false;
};

}  // namespace compass::rig
