// The sweep calibration, ring by ring (sweep_runner.hpp).
#include "compass/rig/station/sweep_runner.hpp"

#include <chrono>
#include <cmath>
#include <exception>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/redirect_error.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <fmt/format.h>

#include "compass/calib/attitude.hpp"
#include "compass/rig/station/encoder_track.hpp"
#include "compass/rig/station/run_errors.hpp"

namespace compass::rig {

namespace asio = boost::asio;
using drivers::AxisAngles;
using std::chrono::milliseconds;

namespace {

constexpr double kWaypointStepDeg = 90.0;  // < 180: the table takes the shorter way, forwards
constexpr double kWaypointLeadDeg = 45.0;  // the next waypoint goes out this far before the last

std::int64_t steady_ns(SteadyClock::time_point t) {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(t.time_since_epoch()).count();
}

SteadyClock::time_point from_steady_ns(std::int64_t ns) {
  return SteadyClock::time_point(std::chrono::duration_cast<SteadyClock::duration>(std::chrono::nanoseconds(ns)));
}

/// The unit's samples collected beside the ring's motion, on the same executor.
struct Sampling {
  bool done = false;      ///< set by the ring: stop at the next sample
  bool finished = false;  ///< the collection has ended
  std::exception_ptr error;
  std::vector<db::Sample> samples;
};

}  // namespace

std::vector<double> sweep_waypoints_deg(double start_deg, int direction) {
  std::vector<double> out;
  for (int k = 1; k * kWaypointStepDeg <= 360.0; ++k) {
    out.push_back(calib::wrap_deg_360(start_deg + direction * k * kWaypointStepDeg));
  }
  return out;
}

asio::awaitable<void> SweepRunner::run_calibration() {
  const int count = static_cast<int>(config_.schedule.sweep_pitches_deg.size());
  const int done = static_cast<int>(ledger_.committed(db::Phase::calibration).size());
  log_.set_phase("calibration", done, count);
  std::string pitches;
  for (double pitch : config_.schedule.sweep_pitches_deg) pitches += fmt::format("{}{:g}", pitches.empty() ? "" : ", ", pitch);
  log_.event(db::EventLevel::info, kSweepPlanEvent,
             fmt::format("calibration sweep: {} rings at pitch {} deg, {:g} deg/s, directions alternating", count,
                         pitches, config_.schedule.sweep_rate_deg_s));
  if (done > 0 && done < count) {
    log_.event(db::EventLevel::info, "resume",
               fmt::format("calibration: {} of {} sweep rings already recorded; continuing", done, count));
  }
  for (int k = 0; k < count; ++k) {
    if (ledger_.is_committed(db::Phase::calibration, k)) continue;
    co_await take_ring(k);
  }
}

asio::awaitable<void> SweepRunner::take_ring(int index) {
  int settle_failures = 0;
  int restarts = 0;
  int faults = 0;
  for (;;) {
    std::optional<drivers::TableStatus> fault;
    try {
      db::Position p = co_await turn_ring(index);
      stop_.check();
      try {
        (void)co_await recorder_.record_position(ledger_.run_id(), p);
      } catch (const db::DbError& e) {
        if (e.kind() != db::DbErrorKind::duplicate_position) throw;
        log_.event(db::EventLevel::warning, "duplicate_position", e.what());
      }
      ledger_.mark_committed(db::Phase::calibration, index);
      log_.position_done(std::nullopt);
      PositionReport report;
      report.phase = db::to_string(db::Phase::calibration);
      report.index = index;
      report.count = log_.phase_count();
      report.truth_heading_deg = p.truth_heading_deg;
      report.truth_pitch_deg = p.truth_pitch_deg;
      report.truth_roll_deg = p.truth_roll_deg;
      report.samples = p.samples.size();
      log_.observer().position(report);
      co_return;
    } catch (const TableFaulted& f) {
      fault = f.status;
      if (!f.status.estop && ++faults >= rules_.fault_attempts) {
        throw Aborted(fmt::format("calibration sweep ring {}: table {} at each of {} attempts", index + 1,
                                  describe_fault(f.status), faults));
      }
    } catch (const SettleTimeout& t) {
      ++settle_failures;
      log_.event(db::EventLevel::error, "settle_timeout",
                 fmt::format("calibration sweep ring {}: not at its start or end after {:.1f} s (attempt {})", index + 1,
                             t.seconds, settle_failures));
      if (settle_failures >= rules_.settle_attempts) {
        throw Aborted(fmt::format("calibration sweep ring {} did not complete in {} attempts", index + 1, settle_failures));
      }
    } catch (const RestartPosition& r) {
      if (++restarts > rules_.restarts) {
        throw Aborted(fmt::format("calibration sweep ring {} restarted too often: {}", index + 1, r.reason));
      }
      log_.event(db::EventLevel::warning, "recollect",
                 fmt::format("calibration sweep ring {}: {}; turning it again", index + 1, r.reason));
    }
    if (fault) {
      co_await table_.handle_fault(*fault);
    } else if (settle_failures > 0) {
      (void)co_await table_.stop();
    }
  }
}

asio::awaitable<db::Position> SweepRunner::turn_ring(int index) {
  const ScheduleConfig& schedule = config_.schedule;
  const double pitch_deg = schedule.sweep_pitches_deg.at(static_cast<std::size_t>(index));
  const int direction = index % 2 == 0 ? 1 : -1;
  const double rate_deg_s = schedule.sweep_rate_deg_s;
  const double window_deg = config_.turntable.in_position_window_deg;
  const std::chrono::duration<double> latency(config_.compass.latency_ms.value_or(0.0) / 1000.0);
  const AxisAngles start{0.0, pitch_deg, 0.0};

  // At the start at the table's own rate (a ring interrupted before may have left the sweep's).
  co_await table_.set_max_rate(config_.turntable.max_rate_deg_per_s);
  const double settle_ms = co_await table_.move_and_settle(start);
  const std::uint64_t epoch = table_.link_epoch();

  EncoderTrack track;
  std::vector<db::EncoderSample> readings;
  const auto keep = [&](const drivers::EncoderReading& r) {
    if (!track.add(r)) return;
    readings.push_back({steady_ns(r.host_time), r.angles.heading_deg, r.angles.pitch_deg, r.angles.roll_deg});
  };
  const drivers::EncoderReading first = co_await table_.read_encoder();
  keep(first);

  Sampling sampling;
  asio::steady_timer finished(executor_);
  asio::co_spawn(executor_, unit_.collect_until(sampling.done, sampling.samples),
                 [&sampling, &finished](std::exception_ptr e) {
                   sampling.error = e;
                   sampling.finished = true;
                   finished.cancel();
                 });
  log_.progress("sweeping");
  const auto t0 = SteadyClock::now();
  const auto limit = std::chrono::duration<double>(360.0 / rate_deg_s) + milliseconds{config_.turntable.settle_timeout_ms};
  std::exception_ptr failure;
  try {
    co_await table_.set_max_rate(rate_deg_s);
    const std::vector<double> waypoints = sweep_waypoints_deg(start.heading_deg, direction);
    std::size_t sent = 1;
    const AxisAngles first_waypoint{waypoints[0], pitch_deg, 0.0};
    co_await table_.command_move(first_waypoint);
    double turned_deg = 0.0;  // in the ring's direction, from the start
    double last_heading_deg = first.angles.heading_deg;
    for (;;) {
      co_await stop_.sleep_for(milliseconds{config_.turntable.poll_period_ms});
      const drivers::TableStatus status = co_await table_.check_table();
      const drivers::EncoderReading enc = co_await table_.read_encoder();
      if (table_.link_epoch() != epoch) throw RestartPosition{"Modbus link re-established while sweeping"};
      keep(enc);
      turned_deg += direction * calib::wrap_deg_180(enc.angles.heading_deg - last_heading_deg);
      last_heading_deg = enc.angles.heading_deg;
      if (sent < waypoints.size() && turned_deg >= kWaypointStepDeg * static_cast<double>(sent) - kWaypointLeadDeg) {
        const AxisAngles next_waypoint{waypoints[sent++], pitch_deg, 0.0};
        co_await table_.command_move(next_waypoint);
      }
      if (sent == waypoints.size() && turned_deg >= 360.0 - window_deg && !status.moving) break;
      const auto now = SteadyClock::now();
      if (now - t0 > limit) throw SettleTimeout{std::chrono::duration<double>(now - t0).count()};
    }
    keep(co_await table_.read_encoder());
    co_await table_.set_max_rate(config_.turntable.max_rate_deg_per_s);
  } catch (...) {
    failure = std::current_exception();
  }
  sampling.done = true;
  while (!sampling.finished) {  // the collection ends at its next sample (or its timeout)
    finished.expires_after(std::chrono::hours(1));
    boost::system::error_code ec;
    co_await finished.async_wait(asio::redirect_error(asio::use_awaitable, ec));
  }
  if (failure) std::rethrow_exception(failure);
  if (sampling.error) std::rethrow_exception(sampling.error);
  const double ring_s = std::chrono::duration<double>(SteadyClock::now() - t0).count();

  db::Position p;
  p.phase = db::Phase::calibration;
  p.index = index;
  p.commanded_heading_deg = start.heading_deg;
  p.commanded_pitch_deg = start.pitch_deg;
  p.commanded_roll_deg = start.roll_deg;
  p.truth_heading_deg = calib::wrap_deg_360(first.angles.heading_deg);
  p.truth_pitch_deg = first.angles.pitch_deg;
  p.truth_roll_deg = first.angles.roll_deg;
  p.settle_time_ms = settle_ms;
  std::size_t without_truth = 0;
  for (db::Sample& s : sampling.samples) {
    const auto truth = track.at(time_of_validity(from_steady_ns(s.host_monotonic_ns), latency));
    if (!truth) {
      ++without_truth;
      continue;
    }
    s.truth_deg = std::array<double, 3>{truth->heading_deg, truth->pitch_deg, truth->roll_deg};
    p.samples.push_back(s);
  }
  p.encoder_readings = std::move(readings);
  log_.event(db::EventLevel::info, "sweep_ring",
             fmt::format("ring {} of {} at pitch {:g} deg, {} at {:g} deg/s in {:.1f} s: {} samples ({} without truth, "
                         "not recorded), {} encoder readings, latency {:g} ms",
                         index + 1, schedule.sweep_pitches_deg.size(), pitch_deg,
                         direction > 0 ? "clockwise" : "counter-clockwise", rate_deg_s, ring_s, p.samples.size(),
                         without_truth, p.encoder_readings.size(), latency.count() * 1000.0));
  co_return p;
}

}  // namespace compass::rig
