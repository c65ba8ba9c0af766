// The order a phase visits its positions in: the one with the least total move time for the
// table's axis limits (docs/station.md, "Visiting order").
//
// In: the phase's positions (setpoints, as scheduled), where the table starts, and the axes'
// rate and acceleration limits (and, for a cable-wrapped heading axis, its unwrapped travel).
// Out: a permutation of the positions' indices and its move time. Both axes move at once, so a
// move takes the longest of the axes' times; each axis follows a trapezoidal profile (a
// triangular one when it cannot reach its rate). A continuous heading axis turns the shorter
// way; a cable-wrapped one the shorter way that stays inside its travel, which makes the cost
// of a move depend on the path before it (the unwrapped heading the table has reached).
//
// The plan: nearest neighbour from the start, then 2-opt (reverse a stretch) and Or-opt (move
// a stretch of 1 to 3 positions elsewhere, either way round) until neither improves; the same
// local search from the listed order too, and the better of the two. Every step is a fixed
// scan with ties to the lower index, so the same input always gives the same order, and the
// result never takes longer than the listed order.
//
// Pure functions; thread-safe.
#pragma once

#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "compass/drivers/turntable.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

struct MotionLimits {
  AxisMotion heading;
  AxisMotion pitch;
  AxisMotion roll;
  /// A cable-wrapped heading axis: its travel as unwrapped angles (e.g. -270 .. 270); none: it
  /// turns freely.
  std::optional<double> heading_min_deg;
  std::optional<double> heading_max_deg;
  bool heading_wrapped() const { return heading_min_deg.has_value() && heading_max_deg.has_value(); }
};

/// The table's axis limits as configured ([turntable] keys; docs/configuration.md).
MotionLimits motion_limits(const TurntableConfig& turntable);

/// Time (s) of a rest-to-rest move over `distance_deg` (>= 0) on one axis.
double profile_time_s(double distance_deg, const AxisMotion& axis);

/// Where the table is: the heading unwrapped (a cable-wrapped axis knows its turns).
struct TablePose {
  double heading_unwrapped_deg = 0.0;
  double pitch_deg = 0.0;
  double roll_deg = 0.0;
};

TablePose pose_at(const drivers::AxisAngles& setpoint);

struct Move {
  double time_s = 0.0;
  TablePose end;
};

/// The move from `from` to `to`. A cable-wrapped heading axis goes the shorter way inside its
/// travel; a heading it cannot reach at all costs infinity.
Move table_move(const TablePose& from, const drivers::AxisAngles& to, const MotionLimits& limits);

/// Total move time (s) of visiting positions[order[0]], positions[order[1]], ... from `start`.
double order_move_time_s(const TablePose& start, const std::vector<drivers::AxisAngles>& positions,
                         const std::vector<int>& order, const MotionLimits& limits);

/// 0, 1, ..., count - 1.
std::vector<int> listed_order(int count);

/// The planned order (a permutation of 0 .. positions.size() - 1); see the top of the file.
std::vector<int> optimised_order(const TablePose& start, const std::vector<drivers::AxisAngles>& positions,
                                 const MotionLimits& limits);

/// True when `order` holds every index 0 .. count - 1 exactly once.
bool is_permutation_of(const std::vector<int>& order, int count);

/// "3,1,2" (1-based, as positions are numbered in messages), and back; parse_order() gives
/// none for anything that is not a permutation of 1 .. count.
std::string format_order(const std::vector<int>& order);
std::optional<std::vector<int>> parse_order(std::string_view text, int count);

}  // namespace compass::rig
