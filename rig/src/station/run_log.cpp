// Events and progress of a run (run_log.hpp).
#include "compass/rig/station/run_log.hpp"

#include <fmt/format.h>

namespace compass::rig {

void RunLog::event(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level,
                   EventRole role) {
  if (level == db::EventLevel::warning) ++warnings_;
  if (level == db::EventLevel::error) ++errors_;
  Rate& r = rates_[kind];
  const auto now = std::chrono::steady_clock::now();
  if (now - r.window_start >= kEventWindow) {
    r.window_start = now;
    r.in_window = 0;
  }
  if (r.in_window >= kEventBurst && role == EventRole::log) {
    ++r.coalesced;
    r.level = level;
    r.station_level = station_level;
    return;
  }
  ++r.in_window;
  if (r.coalesced > 0) {
    emit(level, kind, fmt::format("{} (+{} more {} events)", detail, r.coalesced, kind), station_level, role);
    r.coalesced = 0;
    return;
  }
  emit(level, kind, detail, station_level, role);
}

void RunLog::flush() {
  for (auto& [kind, r] : rates_) {
    if (r.coalesced == 0) continue;
    emit(r.level, kind, fmt::format("{} more {} events", r.coalesced, kind), r.station_level, EventRole::log);
    r.coalesced = 0;
  }
}

void RunLog::emit(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level,
                  EventRole role) {
  observer_.event(level, kind, detail, role);
  db::Event e;
  if (run_id_ != 0 && !station_level) e.run_id = run_id_;
  e.level = level;
  e.kind = kind;
  e.detail = detail;
  recorder_.event(std::move(e));
}

void RunLog::position_done(std::optional<double> heading_error_deg) {
  if (heading_error_deg) last_error_deg_ = heading_error_deg;
  ++done_;
  if (remaining_ > 0) --remaining_;
}

void RunLog::progress(std::string activity) {
  ProgressState s;
  s.phase = phase_;
  s.position = done_;
  s.positions = count_;
  s.remaining_total = remaining_;
  s.total = total_;
  s.last_heading_error_deg = last_error_deg_;
  s.activity = std::move(activity);
  observer_.progress(s);
}

}  // namespace compass::rig
