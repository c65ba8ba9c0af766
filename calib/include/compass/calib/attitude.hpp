// Attitude conventions shared by the whole project.
//
// Earth frame NED (x north, y east, z down); body frame FRD (x forward, y right, z down).
// ZYX Euler angles, heading outermost: body_R_ned = Rx(roll) * Ry(pitch) * Rz(heading),
// so v_body = body_R_ned * v_ned. Heading is clockwise from magnetic north, pitch nose-up.
#pragma once

#include <Eigen/Core>

namespace compass::calib {

/// Attitude of the body relative to NED, ZYX Euler angles in degrees.
struct Attitude {
  double heading_deg = 0.0;
  double pitch_deg = 0.0;
  double roll_deg = 0.0;
};

/// Rotation taking NED vectors into the body frame: Rx(roll) * Ry(pitch) * Rz(heading).
Eigen::Matrix3d body_R_ned(const Attitude& attitude);

/// Wraps an angle to (-180, 180] degrees.
double wrap_deg_180(double angle_deg);

/// Wraps an angle to [0, 360) degrees.
double wrap_deg_360(double angle_deg);

}  // namespace compass::calib
