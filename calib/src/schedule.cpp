// Table position schedules (schedule.hpp).
#include "compass/calib/schedule.hpp"

#include <array>
#include <cmath>

namespace compass::calib {

namespace {
void add_ring(std::vector<Attitude>& out, double pitch_deg, int headings, double first_heading_deg,
              double roll_deg = 0.0) {
  const double step = 360.0 / headings;
  for (int k = 0; k < headings; ++k) {
    out.push_back({wrap_deg_360(first_heading_deg + k * step), pitch_deg, roll_deg});
  }
}
}  // namespace

std::vector<Attitude> paper46_schedule() {
  std::vector<Attitude> out;
  constexpr std::array<double, 7> kPitch{-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0};
  constexpr std::array<int, 7> kHeadings{1, 6, 10, 12, 10, 6, 1};
  for (std::size_t i = 0; i < kPitch.size(); ++i) add_ring(out, kPitch[i], kHeadings[i], 6.0);
  return out;
}

std::vector<Attitude> level36_schedule() {
  std::vector<Attitude> out;
  add_ring(out, 0.0, 36, 0.0);
  return out;
}

std::vector<Attitude> level36_tilt30_schedule() {
  std::vector<Attitude> out = level36_schedule();
  add_ring(out, 30.0, 12, 15.0);
  add_ring(out, -30.0, 12, 15.0);
  return out;
}

std::vector<Attitude> three_axis_schedule() {
  constexpr double kGoldenAngleDeg = 137.50776405003785;
  std::vector<Attitude> out;
  int k = 0;
  for (const double pitch : {-60.0, -30.0, 0.0, 30.0, 60.0}) {
    for (int r = 0; r < 8; ++r) {
      const double roll = wrap_deg_180(r * 45.0);
      out.push_back({wrap_deg_360(6.0 + kGoldenAngleDeg * k++), pitch, roll});
    }
  }
  out.push_back({wrap_deg_360(6.0 + kGoldenAngleDeg * k++), 90.0, 0.0});
  out.push_back({wrap_deg_360(6.0 + kGoldenAngleDeg * k++), -90.0, 0.0});
  return out;
}

std::vector<std::string_view> schedule_preset_names() { return {"paper46", "level36+tilt30", "level36", "three-axis"}; }

std::optional<std::vector<Attitude>> schedule_preset(std::string_view name) {
  if (name == "paper46") return paper46_schedule();
  if (name == "level36+tilt30") return level36_tilt30_schedule();
  if (name == "level36") return level36_schedule();
  if (name == "three-axis") return three_axis_schedule();
  return std::nullopt;
}

}  // namespace compass::calib
