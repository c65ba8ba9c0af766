#include "compass/calib/attitude.hpp"

#include <gtest/gtest.h>

namespace compass::calib {
namespace {

TEST(Attitude, HeadingEastPutsNorthOnBodyLeft) {
  const Eigen::Vector3d north_body = body_R_ned({90.0, 0.0, 0.0}) * Eigen::Vector3d::UnitX();
  EXPECT_NEAR(north_body.x(), 0.0, 1e-12);
  EXPECT_NEAR(north_body.y(), -1.0, 1e-12);
  EXPECT_NEAR(north_body.z(), 0.0, 1e-12);
}

TEST(Attitude, NoseUpPutsGravityTowardsBodyTail) {
  const Eigen::Vector3d down_body = body_R_ned({0.0, 30.0, 0.0}) * Eigen::Vector3d::UnitZ();
  EXPECT_NEAR(down_body.x(), -0.5, 1e-12);
  EXPECT_NEAR(down_body.z(), std::sqrt(3.0) / 2.0, 1e-12);
}

TEST(Attitude, RightWingDownPutsGravityTowardsBodyRight) {
  const Eigen::Vector3d down_body = body_R_ned({0.0, 0.0, 30.0}) * Eigen::Vector3d::UnitZ();
  EXPECT_NEAR(down_body.y(), 0.5, 1e-12);
}

TEST(Attitude, WrapsAnglesIntoTheirHalfOpenRanges) {
  EXPECT_DOUBLE_EQ(wrap_deg_180(180.0), 180.0);
  EXPECT_DOUBLE_EQ(wrap_deg_180(-180.0), 180.0);
  EXPECT_DOUBLE_EQ(wrap_deg_180(190.0), -170.0);
  EXPECT_DOUBLE_EQ(wrap_deg_360(-30.0), 330.0);
  EXPECT_DOUBLE_EQ(wrap_deg_360(360.0), 0.0);
}

}  // namespace
}  // namespace compass::calib
