// The whole simulated station in-process: SimRig starts listening before start() returns,
// serves both units on one port, feeds the compass the true attitude, and runs on sim time.
#include "compass/drivers/sim/sim_rig.hpp"

#include <gtest/gtest.h>
#include <sys/stat.h>

#include <cmath>

#include "modbus_test_support.hpp"

namespace compass::drivers {
namespace {

using test::run;
using namespace std::chrono_literals;

TEST(SimRig, DefaultRigServesTableEncoderAndCompass) {
  sim::SimRig rig;
  rig.start();
  ASSERT_TRUE(rig.running());
  ASSERT_NE(rig.modbus_port(), 0);
  EXPECT_EQ(rig.modbus_host(), "127.0.0.1");
  EXPECT_EQ(rig.compass_serial(), "SIM-0001");
  struct stat st {};
  ASSERT_EQ(::stat(rig.compass_pty_path().c_str(), &st), 0) << rig.compass_pty_path();
  EXPECT_TRUE(S_ISCHR(st.st_mode));
  // the default unit is not a perfect one
  EXPECT_GT((rig.config().compass.errors.mag_matrix - Eigen::Matrix3d::Identity()).norm(), 1e-3);

  boost::asio::io_context io;
  TurntableConfig tc;
  tc.endpoint.port = rig.modbus_port();
  EncoderConfig ec;
  ec.endpoint.port = rig.modbus_port();
  auto table = make_modbus_turntable(io.get_executor(), tc);
  auto encoder = make_modbus_encoder(io.get_executor(), ec);
  ASSERT_FALSE(run(io, table->async_move_to({5.0, 2.0, 0.0})));
  rig.world().set_time_scale(20.0);
  Result<TableStatus> s;
  const auto deadline = std::chrono::steady_clock::now() + 10s;
  do {
    ASSERT_FALSE(run(io, table->async_heartbeat()));
    s = run(io, table->async_read_status());
    ASSERT_TRUE(s);
  } while (!s.value.in_position && std::chrono::steady_clock::now() < deadline);
  ASSERT_TRUE(s.value.in_position);
  auto r = run(io, encoder->async_read());
  ASSERT_TRUE(r);
  EXPECT_NEAR(r.value.angles.heading_deg, 5.0, 0.01);
  EXPECT_NEAR(r.value.angles.pitch_deg, 2.0, 0.01);
  EXPECT_NEAR(rig.world().true_angles().heading_deg, 5.0, 0.006);
  rig.stop();
  EXPECT_FALSE(rig.running());
  rig.stop();  // idempotent
}

TEST(SimRig, PortInUseIsAClearErrorAndLeavesNothingRunning) {
  sim::SimRigConfig c;
  c.enable_compass = false;
  sim::SimRig first(c);
  first.start();
  c.server.port = first.modbus_port();
  sim::SimRig second(c);
  try {
    second.start();
    FAIL() << "a second server on the same port started";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find(std::to_string(first.modbus_port())), std::string::npos) << e.what();
  }
  EXPECT_FALSE(second.running());
  EXPECT_THROW(second.compass(), std::logic_error);
}

TEST(SimWorld, TimeScaleRunsMotionFasterThanWallTime) {
  sim::SimWorldConfig c;
  c.time_scale = 50.0;
  const auto before_construction = std::chrono::steady_clock::now();
  sim::SimWorld world(c);
  const auto after_construction = std::chrono::steady_clock::now();
  world.post_command(1, {90000, 0, 0, 1000.0});
  // One read decides (the bit holds once set: see InPositionComesAfterTheDwellAndDoesNotFlicker).
  bool in_position = false;
  while (!(in_position = world.table_status().in_position) && world.sim_time().count() < 60.0) {
    std::this_thread::sleep_for(5ms);
  }
  ASSERT_TRUE(in_position);
  const auto before_read = std::chrono::steady_clock::now();
  const double sim_s = world.sim_time().count();
  const auto after_read = std::chrono::steady_clock::now();
  // 90 deg at 20 deg/s is >= 4.5 s of sim time ...
  EXPECT_GE(sim_s, 4.5);
  // ... and sim time is exactly 50 x the wall time since construction
  const auto wall = [](auto a, auto b) { return std::chrono::duration<double>(b - a).count(); };
  EXPECT_GE(sim_s, 50.0 * wall(after_construction, before_read) - 1e-3);
  EXPECT_LE(sim_s, 50.0 * wall(before_construction, after_read) + 1e-3);
}

TEST(SimWorld, ArrivalOvershootsThenSettlesWithinTolerance) {
  sim::SimWorldConfig c;
  c.time_scale = 1000.0;  // not waited on: the world is stepped by observing it
  c.encoder.noise_counts = 0.0;
  sim::SimWorld world(c);
  world.post_command(1, {30000, 0, 0, 1000.0});
  double max_heading = 0.0;
  while (!world.table_status().in_position && world.sim_time().count() < 30.0) {
    max_heading = std::max(max_heading, world.true_angles().heading_deg);
  }
  EXPECT_GT(max_heading, 30.0);        // a damped overshoot at arrival
  EXPECT_LT(max_heading, 30.5);
  EXPECT_NEAR(world.true_angles().heading_deg, 30.0, c.heading.in_position_tolerance_deg);
}

// A real controller's in-position dwell: the bit comes only after the axes stayed settled for
// in_position_dwell_ms of sim time, and once set it stays set until the next move, on every
// arrival of a sweep (the overshoot passes through the tolerance window without setting it).
TEST(SimWorld, InPositionComesAfterTheDwellAndDoesNotFlicker) {
  sim::SimWorldConfig c;
  c.time_scale = 1000.0;  // stepped by observing it
  sim::SimWorld world(c);
  const int targets_mdeg[] = {30000, 95000, 94000, 200000, 10000};
  for (int target : targets_mdeg) {
    SCOPED_TRACE(target);
    world.post_command(1, {target, 0, 0, 1000.0});
    double first_settled_s = -1.0, first_in_position_s = -1.0;
    bool flickered = false;
    while (world.sim_time().count() < 200.0) {
      const auto st = world.table_status();
      const double now = world.sim_time().count();
      const bool inside = std::abs(world.true_angles().heading_deg - target / 1000.0) <= c.heading.in_position_tolerance_deg;
      if (inside && first_settled_s < 0.0 && !st.moving) first_settled_s = now;
      if (!inside) first_settled_s = -1.0;  // the overshoot left the window: the dwell starts again
      if (st.in_position && first_in_position_s < 0.0) first_in_position_s = now;
      if (first_in_position_s >= 0.0 && !st.in_position) flickered = true;
      if (first_in_position_s >= 0.0 && now > first_in_position_s + 2.0) break;  // watched it hold for 2 s
    }
    ASSERT_GE(first_in_position_s, 0.0) << "never in position";
    EXPECT_FALSE(flickered);
    ASSERT_GE(first_settled_s, 0.0);
    EXPECT_GE(first_in_position_s - first_settled_s, 0.8 * 1e-3 * c.in_position_dwell_ms);
  }
}

TEST(SimWorld, EncoderNoiseIsAFewCountsAroundTheTruth) {
  sim::SimWorldConfig c;
  c.encoder.noise_counts = 2.0;
  c.start_angles = {45.0, -10.0, 0.0};
  sim::SimWorld world(c);
  const double count_deg = 360.0 / c.encoder.counts_per_rev;
  double sum = 0.0, sum2 = 0.0;
  const int n = 2000;
  for (int i = 0; i < n; ++i) {
    const double deg = counts_to_deg(world.encoder_counts().heading, c.encoder.counts_per_rev, 0.0);
    const double err_counts = (deg - 45.0) / count_deg;
    sum += err_counts;
    sum2 += err_counts * err_counts;
  }
  const double mean = sum / n;
  const double sd = std::sqrt(sum2 / n - mean * mean);
  EXPECT_LT(std::abs(mean), 0.3);
  EXPECT_NEAR(sd, 2.0, 0.3);  // sigma 2 counts plus rounding
  EXPECT_NEAR(wrap_deg_pm180(counts_to_deg(world.encoder_counts().pitch, c.encoder.counts_per_rev, 0.0)), -10.0,
              20 * count_deg);
}

}  // namespace
}  // namespace compass::drivers
