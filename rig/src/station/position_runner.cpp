// One phase of a run, position by position (position_runner.hpp).
#include "compass/rig/station/position_runner.hpp"

#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/heading.hpp"
#include "compass/rig/station/run_errors.hpp"
#include "compass/rig/station/visit_order.hpp"
#include "records.hpp"

namespace compass::rig {

namespace asio = boost::asio;
using drivers::AxisAngles;

namespace {

double angle_gap_deg(const AxisAngles& a, const AxisAngles& b) {
  return std::max({std::abs(calib::wrap_deg_180(a.heading_deg - b.heading_deg)), std::abs(a.pitch_deg - b.pitch_deg),
                   std::abs(a.roll_deg - b.roll_deg)});
}

AxisAngles mean_angles(const AxisAngles& a, const AxisAngles& b) {
  AxisAngles m;
  m.heading_deg = calib::wrap_deg_360(a.heading_deg + 0.5 * calib::wrap_deg_180(b.heading_deg - a.heading_deg));
  m.pitch_deg = 0.5 * (a.pitch_deg + b.pitch_deg);
  m.roll_deg = 0.5 * (a.roll_deg + b.roll_deg);
  return m;
}

}  // namespace

std::vector<int> PositionRunner::visiting_order(db::Phase phase, const ScheduleConfig& schedule) {
  const int count = static_cast<int>(schedule.positions.size());
  if (const auto& recorded = ledger_.order(phase); recorded && is_permutation_of(*recorded, count)) return *recorded;
  const MotionLimits limits = motion_limits(config_.turntable);
  // From the home pose, and verification from where the calibration order ends: the order is
  // a function of the configuration alone.
  TablePose start;
  if (phase == db::Phase::verification) {
    const auto& cal = ledger_.order(db::Phase::calibration);
    const std::vector<int> cal_order = cal ? *cal : listed_order(static_cast<int>(config_.schedule.positions.size()));
    for (int k : cal_order) start = table_move(start, config_.schedule.positions.at(static_cast<std::size_t>(k)), limits).end;
  }
  const std::vector<int> listed = listed_order(count);
  const bool optimise = schedule.order != "as-listed";
  std::vector<int> order = optimise ? optimised_order(start, schedule.positions, limits) : listed;
  const double listed_s = order_move_time_s(start, schedule.positions, listed, limits);
  const double planned_s = order_move_time_s(start, schedule.positions, order, limits);
  log_.event(db::EventLevel::info, kVisitOrderEvent,
             fmt::format("{} order {}: move time {:.1f} s (as listed {:.1f} s): {}", db::to_string(phase),
                         optimise ? "optimised" : "as-listed", planned_s, listed_s, format_order(order)));
  ledger_.set_order(phase, order);
  return order;
}

asio::awaitable<void> PositionRunner::run_phase(db::Phase phase, const ScheduleConfig& schedule) {
  const std::vector<AxisAngles>& positions = schedule.positions;
  const int samples_per_position = schedule.samples_per_position;
  const std::string name = db::to_string(phase);
  const int count = static_cast<int>(positions.size());
  const int done = static_cast<int>(ledger_.committed(phase).size());
  log_.set_phase(name, done, count);
  if (done > 0 && done < count) {
    log_.event(db::EventLevel::info, "resume", fmt::format("{}: {} of {} positions already recorded; continuing", name, done, count));
  }
  const drivers::DropCounters before = unit_.dropped();
  try {
    for (int k : visiting_order(phase, schedule)) {
      if (ledger_.is_committed(phase, k)) continue;
      co_await take_position(phase, k, positions[static_cast<std::size_t>(k)], samples_per_position);
    }
  } catch (...) {
    record_dropped(name, before);  // a phase that ends early says what it dropped too
    throw;
  }
  record_dropped(name, before);
}

void PositionRunner::record_dropped(const std::string& phase, const drivers::DropCounters& before) {
  const drivers::DropCounters now = unit_.dropped();
  const std::pair<const char*, std::uint64_t> reasons[] = {
      {"bad_checksum", now.bad_checksum - before.bad_checksum},
      {"bad_field_count", now.bad_field_count - before.bad_field_count},
      {"non_numeric", now.non_numeric - before.non_numeric},
      {"malformed", now.malformed - before.malformed},
      {"unexpected", now.unexpected - before.unexpected},
      {"overflow", now.overflow - before.overflow},
      {"implausible", now.implausible - before.implausible}};
  const std::uint64_t total = now.total() - before.total();
  if (total == 0) return;
  std::string detail;
  for (const auto& [reason, n] : reasons) {
    if (n > 0) detail += fmt::format("{}{} {}", detail.empty() ? "" : ", ", reason, n);
  }
  log_.event(db::EventLevel::warning, "dropped_sentences",
             fmt::format("{}: {} sentence{} from the unit dropped, never recorded ({})", phase, total,
                         total == 1 ? "" : "s", detail));
}

asio::awaitable<void> PositionRunner::take_position(db::Phase phase, int index, const AxisAngles& setpoint, int count) {
  const double window_deg = config_.turntable.in_position_window_deg;
  int settle_failures = 0;
  int restarts = 0;
  int faults = 0;
  for (;;) {
    std::optional<drivers::TableStatus> fault;
    try {
      const double settle_ms = co_await table_.move_and_settle(setpoint);
      const std::uint64_t epoch = table_.link_epoch();
      const drivers::EncoderReading before = co_await table_.read_encoder();
      std::vector<db::Sample> samples = co_await unit_.collect_samples(count);
      co_await table_.check_table();
      const drivers::EncoderReading after = co_await table_.read_encoder();
      if (table_.link_epoch() != epoch) throw RestartPosition{"Modbus link re-established while sampling"};
      const double moved = angle_gap_deg(before.angles, after.angles);
      if (moved > window_deg || angle_gap_deg(after.angles, setpoint) > window_deg) {
        throw RestartPosition{fmt::format("the encoder moved by {:.4f} deg while sampling", moved)};
      }
      const AxisAngles truth = mean_angles(before.angles, after.angles);
      db::Position p;
      p.phase = phase;
      p.index = index;
      p.commanded_heading_deg = setpoint.heading_deg;
      p.commanded_pitch_deg = setpoint.pitch_deg;
      p.commanded_roll_deg = setpoint.roll_deg;
      p.truth_heading_deg = calib::wrap_deg_360(truth.heading_deg);
      p.truth_pitch_deg = truth.pitch_deg;
      p.truth_roll_deg = truth.roll_deg;
      p.settle_time_ms = settle_ms;
      p.samples = std::move(samples);

      std::optional<double> error_deg;
      if (phase == db::Phase::verification && calibration_) {
        const auto cs = to_calib_samples({p}, ledger_.north_offset_deg());
        const auto stats = calib::heading_error_stats(calibration_->mag, calibration_->accel, cs, 0.0);
        if (!stats.per_position.empty()) error_deg = stats.per_position.front().mean_error_deg;
      }
      stop_.check();
      try {
        (void)co_await recorder_.record_position(ledger_.run_id(), p);
      } catch (const db::DbError& e) {
        if (e.kind() != db::DbErrorKind::duplicate_position) throw;
        log_.event(db::EventLevel::warning, "duplicate_position", e.what());
      }
      ledger_.mark_committed(phase, index);
      log_.position_done(error_deg);
      PositionReport report;
      report.phase = db::to_string(phase);
      report.index = index;
      report.count = log_.phase_count();
      report.truth_heading_deg = p.truth_heading_deg;
      report.truth_pitch_deg = p.truth_pitch_deg;
      report.truth_roll_deg = p.truth_roll_deg;
      report.samples = p.samples.size();
      report.heading_error_deg = error_deg;
      log_.observer().position(report);
      co_return;
    } catch (const TableFaulted& f) {
      fault = f.status;
      if (!f.status.estop && ++faults >= rules_.fault_attempts) {
        throw Aborted(fmt::format("{} position {}: table {} at each of {} attempts", db::to_string(phase), index + 1,
                                  describe_fault(f.status), faults));
      }
    } catch (const SettleTimeout& t) {
      ++settle_failures;
      log_.event(db::EventLevel::error, "settle_timeout",
                 fmt::format("{} position {}: not settled within the window ({:g} deg) after {:.1f} s (attempt {})",
                             db::to_string(phase), index + 1, window_deg, t.seconds, settle_failures));
      if (settle_failures >= rules_.settle_attempts) {
        throw Aborted(fmt::format("{} position {} did not settle in {} attempts", db::to_string(phase), index + 1,
                                  settle_failures));
      }
    } catch (const RestartPosition& r) {
      if (++restarts > rules_.restarts) {
        throw Aborted(fmt::format("{} position {} restarted too often: {}", db::to_string(phase), index + 1, r.reason));
      }
      log_.event(db::EventLevel::warning, "recollect",
                 fmt::format("{} position {}: {}; taking it again", db::to_string(phase), index + 1, r.reason));
    }
    if (fault) {
      co_await table_.handle_fault(*fault);
    } else if (settle_failures > 0) {
      (void)co_await table_.stop();
    }
  }
}

}  // namespace compass::rig
