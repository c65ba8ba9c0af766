// One recorded sample: raw magnetometer and accelerometer readings of the unit under test, with
// the encoder attitude of the table when it was taken.
//
// Frames and units: body frame FRD, magnetometer in microtesla, accelerometer as specific force
// in m/s^2 (about (0, 0, -9.81) at rest and level). `truth` is the encoder attitude with the
// heading relative to magnetic north (the rig's north offset already applied); reference-free
// methods never read it.
#pragma once

#include <optional>

#include <Eigen/Core>

#include "compass/calib/attitude.hpp"

namespace compass::calib {

struct Sample {
  Eigen::Vector3d mag_raw_uT = Eigen::Vector3d::Zero();
  Eigen::Vector3d accel_raw_mps2 = Eigen::Vector3d::Zero();
  /// Encoder attitude, heading relative to magnetic north; empty when unknown.
  std::optional<Attitude> truth;
  /// Groups the samples of one table position (0, 1, ...); -1 when unknown.
  int position_index = -1;
};

}  // namespace compass::calib
