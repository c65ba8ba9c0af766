#include "compass/calib/attitude.hpp"

#include <cmath>
#include <numbers>

#include <Eigen/Geometry>

namespace compass::calib {

namespace {
constexpr double kRadPerDeg = std::numbers::pi / 180.0;
}

Eigen::Matrix3d body_R_ned(const Attitude& attitude) {
  // Passive rotations: the frame turns by +angle, so vectors turn by -angle.
  const Eigen::Matrix3d rz =
      Eigen::AngleAxisd(-attitude.heading_deg * kRadPerDeg, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  const Eigen::Matrix3d ry =
      Eigen::AngleAxisd(-attitude.pitch_deg * kRadPerDeg, Eigen::Vector3d::UnitY()).toRotationMatrix();
  const Eigen::Matrix3d rx =
      Eigen::AngleAxisd(-attitude.roll_deg * kRadPerDeg, Eigen::Vector3d::UnitX()).toRotationMatrix();
  return rx * ry * rz;
}

double wrap_deg_180(double angle_deg) {
  double wrapped = std::fmod(angle_deg, 360.0);
  if (wrapped <= -180.0) wrapped += 360.0;
  if (wrapped > 180.0) wrapped -= 360.0;
  return wrapped;
}

double wrap_deg_360(double angle_deg) {
  double wrapped = std::fmod(angle_deg, 360.0);
  if (wrapped < 0.0) wrapped += 360.0;
  if (wrapped >= 360.0) wrapped -= 360.0;
  return wrapped;
}

}  // namespace compass::calib
