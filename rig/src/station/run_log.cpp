// Events and progress of a run (run_log.hpp).
#include "compass/rig/station/run_log.hpp"

namespace compass::rig {

void RunLog::event(db::EventLevel level, const std::string& kind, const std::string& detail, bool station_level,
                   EventRole role) {
  if (level == db::EventLevel::warning) ++warnings_;
  if (level == db::EventLevel::error) ++errors_;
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
  s.last_heading_error_deg = last_error_deg_;
  s.activity = std::move(activity);
  observer_.progress(s);
}

}  // namespace compass::rig
