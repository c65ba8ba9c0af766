// Beginning and ending a run in the store (run_ledger.hpp).
#include "compass/rig/station/run_ledger.hpp"

#include <algorithm>
#include <cmath>
#include <optional>
#include <stdexcept>

#include <fmt/format.h>

#include "compass/calib/attitude.hpp"
#include "compass/rig/station/visit_order.hpp"
#include "compass/rig/version.hpp"

namespace compass::rig {

namespace asio = boost::asio;

namespace {

/// What begin() found and did in the store.
struct Opened {
  db::RunId run_id = 0;
  bool resumed = false;
  double north_offset_deg = 0.0;
  double limit_deg = 0.5;
  db::ResumePoint resume;
  std::string schedule_mismatch;              ///< resuming: why the schedule is not the run's
  std::optional<db::RunId> superseded;        ///< an unfinished run marked aborted
  std::vector<db::Event> order_events;        ///< resuming: the run's visit_order events
};

bool same_setpoint(const drivers::AxisAngles& a, const db::Position& p) {
  return std::max({std::abs(calib::wrap_deg_180(a.heading_deg - p.commanded_heading_deg)),
                   std::abs(a.pitch_deg - p.commanded_pitch_deg), std::abs(a.roll_deg - p.commanded_roll_deg)}) <= 1e-6;
}

}  // namespace

RecordedOrder parse_visit_order_event(std::string_view detail) {
  RecordedOrder r;
  for (db::Phase phase : {db::Phase::calibration, db::Phase::verification}) {
    const std::string prefix = std::string(db::to_string(phase)) + " order ";
    if (detail.substr(0, prefix.size()) == prefix) r.phase = phase;
  }
  const std::size_t colon = detail.rfind(": ");
  if (!r.phase || colon == std::string_view::npos) return {};
  r.order_text = std::string(detail.substr(colon + 2));
  return r;
}

asio::awaitable<void> RunLedger::begin(const drivers::UnitIdentity& identity, const UnitRequest& request) {
  const StationConfig& config = config_;
  const Opened o = co_await recorder_.query([&](db::RunStore& store) {
    Opened out;
    store.upsert_station({config.station_id, config.station_description});
    store.upsert_unit({identity.serial, identity.model, identity.firmware, 0, 0});
    store.mark_running_interrupted(request.unit_serial);
    std::optional<db::Run> unfinished = store.find_unfinished_run(request.unit_serial);
    if (request.resume && unfinished) {
      out.resumed = true;
      out.run_id = unfinished->id;
      out.north_offset_deg = unfinished->north_offset_deg;
      out.limit_deg = unfinished->max_heading_error_deg;
      out.resume = store.resume_point(out.run_id);
      // The schedule must be the one the run was started with. A sweep's calibration positions
      // are its rings, each stored at its start (heading 0, the ring's pitch).
      std::vector<drivers::AxisAngles> rings;
      if (config.schedule.sweep()) {
        for (double pitch_deg : config.schedule.sweep_pitches_deg) rings.push_back({0.0, pitch_deg, 0.0});
      }
      for (const db::Position& p : store.positions(out.run_id)) {
        const auto& list = p.phase == db::Phase::verification ? config.verify.positions
                           : config.schedule.sweep()          ? rings
                                                              : config.schedule.positions;
        if (p.index < 0 || static_cast<std::size_t>(p.index) >= list.size() ||
            !same_setpoint(list[static_cast<std::size_t>(p.index)], p)) {
          out.schedule_mismatch = fmt::format(
              "cannot resume run {} of unit {}: its {} position {} was (heading {:g}, pitch {:g}) but the configured "
              "schedule differs; resume with the configuration the run was started with, or start a new run without "
              "--resume",
              out.run_id, request.unit_serial, db::to_string(p.phase), p.index + 1, p.commanded_heading_deg,
              p.commanded_pitch_deg);
          return out;
        }
      }
      for (db::Event& e : store.events(out.run_id)) {
        if (e.kind == kVisitOrderEvent) out.order_events.push_back(std::move(e));
      }
      if (unfinished->state != db::RunState::running) store.set_run_state(out.run_id, db::RunState::running);
      return out;
    }
    if (unfinished) {
      store.set_run_state(unfinished->id, db::RunState::aborted, "superseded: a new run was started without --resume");
      out.superseded = unfinished->id;
    }
    db::NewRun nr;
    nr.unit_serial = request.unit_serial;
    nr.station_id = config.station_id;
    nr.software_version = kVersion;
    nr.git_revision = git_revision();
    nr.config_text = request.config_text.empty() ? to_toml(config) : request.config_text;
    nr.operator_name = config.operator_name;
    nr.method = config.method;
    nr.north_offset_deg = config.north_offset_deg;
    nr.max_heading_error_deg = config.max_heading_error_deg;
    out.run_id = store.begin_run(nr);
    out.north_offset_deg = config.north_offset_deg;
    out.limit_deg = config.max_heading_error_deg;
    return out;
  });

  run_id_ = o.run_id;
  north_offset_deg_ = o.north_offset_deg;
  limit_deg_ = o.limit_deg;
  resume_ = o.resume;
  if (o.resumed) {
    log_.set_run(run_id_);
    if (!o.schedule_mismatch.empty()) throw std::invalid_argument(o.schedule_mismatch);
    for (const db::Event& e : o.order_events) {
      const RecordedOrder r = parse_visit_order_event(e.detail);
      if (!r.phase) continue;
      const auto& list = *r.phase == db::Phase::calibration ? config_.schedule.positions : config_.verify.positions;
      if (auto order = parse_order(r.order_text, static_cast<int>(list.size()))) {
        set_order(*r.phase, std::move(*order));
      } else {
        log_.event(db::EventLevel::warning, "visit_order",
                   fmt::format("the recorded {} order does not fit the schedule; the rest is planned again",
                               db::to_string(*r.phase)));
      }
    }
    log_.event(db::EventLevel::info, "resume",
               fmt::format("resuming run {} ({} calibration and {} verification positions recorded)", run_id_,
                           resume_.calibration_indices.size(), resume_.verification_indices.size()));
  } else {
    if (o.superseded) {
      log_.event(db::EventLevel::warning, "superseded",
                 fmt::format("unfinished run {} of unit {} marked aborted{}", *o.superseded, request.unit_serial,
                             request.can_resume ? " (use --resume to continue a run)" : ""),
                 true);
    } else if (request.resume) {
      log_.event(db::EventLevel::info, "resume",
                 fmt::format("no unfinished run of unit {}: starting a new run", request.unit_serial), true);
    }
    log_.set_run(run_id_);
    log_.event(db::EventLevel::info, "run",
               fmt::format("run {} started: unit {} (model {}, firmware {}), {} calibration + {} verification positions",
                           run_id_, identity.serial, identity.model, identity.firmware, config_.schedule.positions.size(),
                           config_.verify.positions.size()));
  }
  log_.set_remaining(remaining());
}

asio::awaitable<void> RunLedger::finish(db::RunState state, const std::string& detail) {
  const db::RunId run = run_id_;
  (void)co_await recorder_.query([&](db::RunStore& store) { store.set_run_state(run, state, detail); });
  if (state == db::RunState::completed) completed_ = true;
}

asio::awaitable<void> RunLedger::end_unfinished(bool resumable, const std::string& why) {
  if (run_id_ == 0) co_return;
  const db::RunId run = run_id_;
  (void)co_await recorder_.query([&](db::RunStore& store) {
    const auto r = store.run(run);
    if (r && r->state == db::RunState::running) {
      store.set_run_state(run, resumable ? db::RunState::interrupted : db::RunState::failed, why);
    }
  });
}

bool RunLedger::is_committed(db::Phase phase, int index) const {
  const auto& done = committed(phase);
  return std::find(done.begin(), done.end(), index) != done.end();
}

void RunLedger::mark_committed(db::Phase phase, int index) {
  (phase == db::Phase::calibration ? resume_.calibration_indices : resume_.verification_indices).push_back(index);
}

int RunLedger::remaining() const {
  const std::size_t cal_count =
      config_.schedule.sweep() ? config_.schedule.sweep_pitches_deg.size() : config_.schedule.positions.size();
  const int cal_left = static_cast<int>(cal_count) - static_cast<int>(resume_.calibration_indices.size());
  const int ver_left = static_cast<int>(config_.verify.positions.size() - resume_.verification_indices.size());
  return std::max(0, cal_left) + std::max(0, ver_left);
}

}  // namespace compass::rig
