#include "compass/calib/attitude.hpp"

#include <cmath>
#include <numbers>


namespace compass::calib {

namespace {
constexpr double kRadPerDeg = std::numbers::pi / 180.0;
}

Eigen::Matrix3d body_R_ned(const Attitude& attitude) {
  // Rx(roll) Ry(pitch) Rz(heading) of passive rotations (the frame turns by +angle, vectors by
  // -angle), multiplied out.
  const double ps = attitude.heading_deg * kRadPerDeg;
  const double th = attitude.pitch_deg * kRadPerDeg;
  const double ph = attitude.roll_deg * kRadPerDeg;
  const double cps = std::cos(ps), sps = std::sin(ps);
  const double cth = std::cos(th), sth = std::sin(th);
  const double cph = std::cos(ph), sph = std::sin(ph);
  Eigen::Matrix3d r;
  r << cth * cps, cth * sps, -sth,                                 //
      sph * sth * cps - cph * sps, sph * sth * sps + cph * cps, sph * cth,  //
      cph * sth * cps + sph * sps, cph * sth * sps - sph * cps, cph * cth;
  return r;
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
