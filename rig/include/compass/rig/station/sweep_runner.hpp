// The sweep calibration ([schedule] mode = "sweep"): the heading axis turned continuously
// through one full ring per [schedule] sweep_pitches_deg entry, the unit sampled all the way.
//
// A ring: move and settle at heading 0 and the ring's pitch (TableLink, as a position), write
// the sweep rate as the table's max rate, then command heading waypoints 90 deg apart in the
// ring's direction (clockwise for the first ring, then alternating), each once the table is
// within 45 deg of the one before, so the table turns at the sweep rate without stopping until
// the last waypoint, a full turn from the start. Every setpoint is a heading in [0, 360) at the
// ring's pitch, inside the travel (checked again before it is sent). Meanwhile the encoder is
// read every [turntable] poll_period_ms (each reading timestamped on the host) and the unit's
// samples are collected; each sample's truth is the encoder attitude at its time of validity,
// its receive time minus [compass] latency_ms (0 when unset), interpolated (EncoderTrack). A
// sample whose time of validity lies outside the encoder readings has no truth and is not
// recorded (counted in the ring's event). The max rate is written back after the ring.
//
// A ring is the unit of durability and of resume: it is committed as one calibration position
// (index = ring, commanded heading 0 and the ring's pitch, truth = the encoder at the start),
// with every sample and its own truth and every raw encoder reading of the ring; a ring
// interrupted before its commit is turned again on --resume. A table fault, a reconnect of the
// table or encoder link, or a reopened serial port during a ring turns it again (up to
// PositionRules' limits, as a position).
//
// Thread safety: none; used by one run on the engine's executor.
#pragma once

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>

#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/position_runner.hpp"
#include "compass/rig/station/recorder.hpp"
#include "compass/rig/station/run_ledger.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station/table_link.hpp"
#include "compass/rig/station/unit_link.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// The event recorded before the sweep's first ring (its rings, pitches and rate).
inline constexpr const char* kSweepPlanEvent = "sweep_plan";

/// Heading waypoints of a ring from `start_deg` in `direction` (+1 clockwise, -1 not), 90 deg
/// apart, the last a full turn from the start; each in [0, 360).
std::vector<double> sweep_waypoints_deg(double start_deg, int direction);

class SweepRunner {
 public:
  SweepRunner(boost::asio::any_io_executor executor, const StationConfig& config, TableLink& table, UnitLink& unit,
              Recorder& recorder, RunLedger& ledger, RunLog& log, const StopToken& stop, PositionRules rules = {})
      : executor_(executor), config_(config), table_(table), unit_(unit), recorder_(recorder), ledger_(ledger),
        log_(log), stop_(stop), rules_(rules) {}

  /// Every ring not yet committed, in order.
  boost::asio::awaitable<void> run_calibration();

 private:
  boost::asio::awaitable<void> take_ring(int index);
  /// One turn of ring `index`; returns the position to commit.
  boost::asio::awaitable<db::Position> turn_ring(int index);

  boost::asio::any_io_executor executor_;
  const StationConfig& config_;
  TableLink& table_;
  UnitLink& unit_;
  Recorder& recorder_;
  RunLedger& ledger_;
  RunLog& log_;
  StopToken stop_;
  PositionRules rules_;
};

}  // namespace compass::rig
