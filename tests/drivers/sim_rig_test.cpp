// The whole simulated station in-process: SimRig starts listening before start() returns,
// serves both units on one port, feeds the compass the true attitude, and runs on sim time.
#include "compass/drivers/sim/sim_rig.hpp"

#include <gtest/gtest.h>
#include <sys/stat.h>

#include <cmath>
#include <vector>

#include "compass/calib/heading.hpp"
#include "compass/drivers/compass_unit.hpp"
#include "compass_test_support.hpp"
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

// The compass's sample latency: each sample shows the table's attitude of latency_ms earlier.
// The world is stepped and then held still, so the attitude a sample saw is known exactly.
TEST(SimRig, CompassLatencyReportsTheAttitudeOfLatencyAgo) {
  for (const int latency_ms : {0, 200}) {
    SCOPED_TRACE(latency_ms);
    sim::SimRigConfig c;
    c.world.clock = sim::SimClock::stepped;
    c.world.command_latency_ms = 0;
    c.compass.errors = {};  // an ideal, noise-free unit: its raw reading gives the true heading
    c.compass.rate_hz = 50.0;
    c.compass.latency_ms = latency_ms;
    sim::SimRig rig(c);
    rig.start();
    rig.world().post_command(1, {90000, 0, 0, 1000.0});
    std::vector<double> heading_after_step;  // every 10 ms; the table turns at 20 deg/s by the end
    for (int i = 0; i < 150; ++i) {
      rig.world().advance(10ms);
      heading_after_step.push_back(rig.world().true_angles().heading_deg);
    }
    // Every sample synthesised from now on shows the same (past) attitude: one whose
    // synthesis began after this count was read.
    const std::uint64_t sent = rig.compass().counters().samples_sent;
    boost::asio::io_context io;
    CompassLinkConfig link;
    link.port = rig.compass_pty_path();
    auto unit = make_compass_unit(io.get_executor(), link);
    Result<CompassSample> s;
    do {
      s = compass::test::run_op(io, unit->async_next_sample(10000ms));
      ASSERT_FALSE(s.error) << s.error.message();
    } while (s.value.sequence < sent + 1);
    const Eigen::Vector3d m(s.value.mag_raw_uT[0], s.value.mag_raw_uT[1], s.value.mag_raw_uT[2]);
    const Eigen::Vector3d a(s.value.accel_raw_mps2[0], s.value.accel_raw_mps2[1], s.value.accel_raw_mps2[2]);
    const double heading = calib::tilt_compensated_heading_deg(m, a);
    const std::size_t now = heading_after_step.size() - 1;
    const std::size_t then = now - static_cast<std::size_t>(latency_ms / 10);
    EXPECT_NEAR(wrap_deg_pm180(heading - heading_after_step[then]), 0.0, 0.01);
    if (latency_ms > 0) {
      EXPECT_GT(std::abs(wrap_deg_pm180(heading - heading_after_step[now])), 3.0);  // 20 deg/s x 0.2 s
    }
    rig.stop();
  }
  sim::SimCompassConfig needs_the_past;
  needs_the_past.latency_ms = 100;
  EXPECT_THROW(sim::SimCompass(needs_the_past, [] { return AxisAngles{}; }), std::invalid_argument);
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

// Tests of the dynamics step sim time themselves: exact whatever the machine's load.
constexpr auto kStep = std::chrono::milliseconds(1);

sim::SimWorldConfig stepped_world() {
  sim::SimWorldConfig c;
  c.clock = sim::SimClock::stepped;
  c.encoder.noise_counts = 0.0;
  return c;
}

TEST(SimWorld, SteppedClockMovesOnlyWhenAdvanced) {
  sim::SimWorld world(stepped_world());
  world.post_command(1, {30000, 0, 0, 1000.0});
  std::this_thread::sleep_for(20ms);  // wall time passes, sim time does not
  EXPECT_EQ(world.sim_time().count(), 0.0);
  EXPECT_EQ(world.pending_command(), 1);  // the 5 ms command latency is sim time
  EXPECT_EQ(world.true_angles().heading_deg, 0.0);
  world.advance(4ms);
  EXPECT_EQ(world.pending_command(), 1);
  world.advance(2ms);
  EXPECT_EQ(world.pending_command(), 0);
  EXPECT_EQ(world.commands_taken(), 1u);
  world.advance(1500ms);
  EXPECT_NEAR(world.sim_time().count(), 1.506, 1e-12);
  EXPECT_GT(world.true_angles().heading_deg, 1.0);
  EXPECT_THROW(world.set_time_scale(10.0), std::logic_error);
  EXPECT_THROW(world.advance(-1ms), std::invalid_argument);
  sim::SimWorld real_time{sim::SimWorldConfig{}};
  EXPECT_THROW(real_time.advance(1ms), std::logic_error);
}

TEST(SimWorld, RealTimeWatchdogRunsOnWallTimeWhateverTheTimeScale) {
  sim::SimWorldConfig c;
  c.time_scale = 1000.0;  // 300 ms of sim time would be 0.3 ms of wall time
  c.heartbeat_timeout_ms = 300;
  sim::SimWorld world(c);
  const auto before_write = std::chrono::steady_clock::now();
  world.write_heartbeat(1);
  const auto deadline = before_write + 30s;
  while (!world.table_status().heartbeat_lost && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(5ms);
  }
  const auto seen = std::chrono::steady_clock::now();
  ASSERT_TRUE(world.table_status().heartbeat_lost);
  // A lower bound only: a stalled machine makes the loss seen later, never earlier.
  EXPECT_GE(seen - before_write, 300ms);
  EXPECT_EQ(world.table_status().fault_code, TableFault::heartbeat_lost);
}

TEST(SimWorld, ArrivalOvershootsThenSettlesWithinTolerance) {
  const sim::SimWorldConfig c = stepped_world();
  sim::SimWorld world(c);
  world.post_command(1, {30000, 0, 0, 1000.0});
  double max_heading = 0.0;
  while (!world.table_status().in_position && world.sim_time().count() < 30.0) {
    world.advance(kStep);
    max_heading = std::max(max_heading, world.true_angles().heading_deg);
  }
  ASSERT_TRUE(world.table_status().in_position);
  EXPECT_GT(max_heading, 30.0);        // a damped overshoot at arrival
  EXPECT_LT(max_heading, 30.5);
  EXPECT_NEAR(world.true_angles().heading_deg, 30.0, c.heading.in_position_tolerance_deg);
}

// A real controller's in-position dwell: the bit comes only after the axes stayed settled for
// in_position_dwell_ms of sim time, and once set it stays set until the next move, on every
// arrival of a sweep (the overshoot passes through the tolerance window without setting it).
TEST(SimWorld, InPositionComesAfterTheDwellAndDoesNotFlicker) {
  const sim::SimWorldConfig c = stepped_world();
  sim::SimWorld world(c);
  const double step_s = std::chrono::duration<double>(kStep).count();
  const double dwell_s = 1e-3 * c.in_position_dwell_ms;
  const int targets_mdeg[] = {30000, 95000, 94000, 200000, 10000};
  for (int target : targets_mdeg) {
    SCOPED_TRACE(target);
    world.post_command(1, {target, 0, 0, 1000.0});
    double first_settled_s = -1.0, first_in_position_s = -1.0;
    bool flickered = false, was_inside = false, passed_through = false;
    while (world.sim_time().count() < 200.0) {
      world.advance(kStep);
      const auto st = world.table_status();
      const double now = world.sim_time().count();
      const bool inside = std::abs(world.true_angles().heading_deg - target / 1000.0) <= c.heading.in_position_tolerance_deg;
      if (inside && first_settled_s < 0.0 && !st.moving) first_settled_s = now;
      if (inside) was_inside = true;
      if (!inside && was_inside && first_in_position_s < 0.0) passed_through = true;
      // leaving the window, or moving faster than the 0.01 deg/s "at rest" speed inside it,
      // breaks the settled streak: the dwell starts again
      if (!inside || st.moving) first_settled_s = -1.0;
      if (st.in_position && first_in_position_s < 0.0) first_in_position_s = now;
      if (first_in_position_s >= 0.0 && !st.in_position) flickered = true;
      if (first_in_position_s >= 0.0 && now > first_in_position_s + 2.0) break;  // watched it hold for 2 s
    }
    ASSERT_GE(first_in_position_s, 0.0) << "never in position";
    EXPECT_FALSE(flickered);
    ASSERT_GE(first_settled_s, 0.0);
    // the overshoot passed through the window at least once without setting the bit
    EXPECT_TRUE(passed_through);
    // the bit comes one dwell after the last entry into the window, to within a step
    EXPECT_GE(first_in_position_s - first_settled_s, dwell_s - 1.5 * step_s);
    EXPECT_LE(first_in_position_s - first_settled_s, dwell_s + 1.5 * step_s);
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

TEST(SimWorld, EncoderSampledAtItsOwnRateHoldsItsLastReading) {
  sim::SimWorldConfig c = stepped_world();
  c.encoder.rate_hz = 30.0;  // a period (33.3 ms) that the 1 ms steps do not divide
  c.history_s = 0.1;
  sim::SimWorld world(c);
  const auto counts_of = [&](double deg) { return deg_to_counts(deg, c.encoder.counts_per_rev, 0.0); };
  world.post_command(1, {90000, 0, 0, 1000.0});
  world.advance(1s);  // turning at 20 deg/s: the truth moves 233 counts per step
  std::uint32_t held = world.encoder_counts().heading;
  double previous_truth = world.true_angles().heading_deg;
  int updates = 0;
  for (int i = 0; i < 1000; ++i) {  // 1 s of sim time
    world.advance(kStep);
    const double now = world.sim_time().count();
    const double truth = world.true_angles().heading_deg;
    const std::uint32_t reading = world.encoder_counts().heading;
    EXPECT_EQ(world.encoder_counts().heading, reading);  // reads between updates hold
    if (reading != held) {
      ++updates;
      // the update read the truth at its own instant k / rate_hz, inside the step just ended
      EXPECT_GE(reading, counts_of(previous_truth));
      EXPECT_LE(reading, counts_of(truth));
      const double instant_s = std::floor(now * c.encoder.rate_hz + 1e-9) / c.encoder.rate_hz;
      const double then = world.true_angles_ago(std::chrono::duration<double>(now - instant_s)).heading_deg;
      EXPECT_NEAR(static_cast<double>(reading), static_cast<double>(counts_of(then)), 1.0);
      held = reading;
    }
    previous_truth = truth;
  }
  EXPECT_NEAR(updates, 30, 1);

  // without a rate of its own every read is fresh
  sim::SimWorldConfig fresh_config = stepped_world();
  sim::SimWorld fresh(fresh_config);
  fresh.post_command(1, {90000, 0, 0, 1000.0});
  for (int i = 0; i < 200; ++i) {
    fresh.advance(kStep);
    EXPECT_EQ(fresh.encoder_counts().heading, counts_of(fresh.true_angles().heading_deg));
  }
}

TEST(SimWorld, TrueAnglesAgoReplaysTheRecentPast) {
  sim::SimWorldConfig c = stepped_world();
  c.history_s = 0.5;
  sim::SimWorld world(c);
  world.post_command(1, {90000, 0, 0, 1000.0});
  std::vector<double> past;  // the truth after every 10 ms step
  for (int i = 0; i < 150; ++i) {
    world.advance(10ms);
    past.push_back(world.true_angles().heading_deg);
  }
  const std::size_t n = past.size();  // now = 1.5 s
  EXPECT_EQ(world.true_angles_ago(0ms).heading_deg, past[n - 1]);
  EXPECT_NEAR(world.true_angles_ago(200ms).heading_deg, past[n - 1 - 20], 1e-9);
  EXPECT_NEAR(world.true_angles_ago(490ms).heading_deg, past[n - 1 - 49], 1e-9);
  // between two steps: linear (the axis turns at an almost constant rate here)
  EXPECT_NEAR(world.true_angles_ago(205ms).heading_deg, 0.5 * (past[n - 1 - 20] + past[n - 1 - 21]), 1e-3);
  // older than the history kept: the oldest attitude kept (from about 0.5 s ago), no extrapolation
  EXPECT_NEAR(world.true_angles_ago(10s).heading_deg, past[n - 1 - 50], 0.011);
}

}  // namespace
}  // namespace compass::drivers
