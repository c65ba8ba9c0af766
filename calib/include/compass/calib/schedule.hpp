// Table position schedules (encoder attitudes) for calibration and verification sweeps.
//
// All attitudes are ZYX Euler angles in degrees (attitude.hpp), heading in [0, 360).
#pragma once

#include <optional>
#include <string_view>
#include <vector>

#include "compass/calib/attitude.hpp"

namespace compass::calib {

/// The paper's 46 positions (Sensors 2014, 14, 8485): pitch -90, -60, -30, 0, 30, 60, 90 with
/// 1, 6, 10, 12, 10, 6, 1 headings evenly spaced starting at 6 deg; roll 0 (two-axis table).
std::vector<Attitude> paper46_schedule();

/// Verification sweep: 36 level headings every 10 deg from 0, then 12 headings every 30 deg from
/// 15 deg at pitch +30 and at pitch -30 (60 positions, none of them a paper46 position).
std::vector<Attitude> level36_tilt30_schedule();

/// The 36 level headings of level36_tilt30_schedule() only.
std::vector<Attitude> level36_schedule();

/// A three-axis schedule whose gravity directions cover the sphere: roll every 45 deg at pitch
/// -60, -30, 0, 30, 60 plus pitch +-90, headings spread by the golden angle (42 positions).
std::vector<Attitude> three_axis_schedule();

/// "paper46", "level36+tilt30", "level36", "three-axis"; empty for an unknown name.
std::optional<std::vector<Attitude>> schedule_preset(std::string_view name);

/// Names known to schedule_preset, in the order above.
std::vector<std::string_view> schedule_preset_names();

}  // namespace compass::calib
