// The visiting order (station/visit_order.hpp): move-time model, permutations no slower than
// the listed order, close to the optimum on small instances, cable-wrap travel kept; and end to
// end: the order is recorded with the run, followed, and kept by a resumed run.
#include <algorithm>
#include <cmath>
#include <future>
#include <random>
#include <sstream>

#include <gtest/gtest.h>

#include "compass/calib/schedule.hpp"
#include "compass/rig/station/run_ledger.hpp"
#include "config/toml_reader.hpp"
#include "compass/rig/station/visit_order.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

using drivers::AxisAngles;
using namespace std::chrono_literals;

std::vector<AxisAngles> preset(const char* name) {
  std::vector<AxisAngles> out;
  const std::vector<calib::Attitude> attitudes = calib::schedule_preset(name).value();
  for (const calib::Attitude& a : attitudes) out.push_back({a.heading_deg, a.pitch_deg, a.roll_deg});
  return out;
}

std::vector<AxisAngles> random_positions(std::mt19937& rng, int n, bool with_roll = false) {
  std::uniform_real_distribution<double> heading(0.0, 360.0);
  std::uniform_real_distribution<double> pitch(-90.0, 90.0);
  std::uniform_real_distribution<double> roll(-60.0, 60.0);
  std::vector<AxisAngles> out;
  for (int k = 0; k < n; ++k) out.push_back({heading(rng), pitch(rng), with_roll ? roll(rng) : 0.0});
  return out;
}

MotionLimits random_limits(std::mt19937& rng) {
  std::uniform_real_distribution<double> rate(5.0, 40.0);
  std::uniform_real_distribution<double> accel(5.0, 100.0);
  MotionLimits m;
  m.heading = {rate(rng), accel(rng)};
  m.pitch = {rate(rng), accel(rng)};
  m.roll = {rate(rng), accel(rng)};
  return m;
}

MotionLimits wrapped(MotionLimits m, double min_deg, double max_deg) {
  m.heading_min_deg = min_deg;
  m.heading_max_deg = max_deg;
  return m;
}

/// The least move time over every order (n! of them).
double brute_force_s(const TablePose& start, const std::vector<AxisAngles>& positions, const MotionLimits& limits) {
  std::vector<int> order = listed_order(static_cast<int>(positions.size()));
  double best = std::numeric_limits<double>::infinity();
  do {
    best = std::min(best, order_move_time_s(start, positions, order, limits));
  } while (std::next_permutation(order.begin(), order.end()));
  return best;
}

TEST(VisitOrder, ProfileTimeIsTrapezoidalAboveTheRateAndTriangularBelow) {
  const AxisMotion axis{20.0, 40.0};  // the rate is reached after 10 deg of travel
  EXPECT_DOUBLE_EQ(profile_time_s(0.0, axis), 0.0);
  EXPECT_NEAR(profile_time_s(40.0, axis), 40.0 / 20.0 + 20.0 / 40.0, 1e-12);  // cruise + ramps
  EXPECT_NEAR(profile_time_s(-40.0, axis), profile_time_s(40.0, axis), 1e-12);
  EXPECT_NEAR(profile_time_s(5.0, axis), 2.0 * std::sqrt(5.0 / 40.0), 1e-12);
  // Continuous where the rate is just reached, and increasing.
  EXPECT_NEAR(profile_time_s(10.0 - 1e-9, axis), profile_time_s(10.0 + 1e-9, axis), 1e-6);
  double last = 0.0;
  for (double d = 0.5; d < 400.0; d += 0.5) {
    const double t = profile_time_s(d, axis);
    EXPECT_GT(t, last) << d;
    last = t;
  }
}

TEST(VisitOrder, AMoveTakesTheSlowestAxisAndTheShorterWayRound) {
  MotionLimits m;
  m.heading = {20.0, 40.0};
  m.pitch = {5.0, 10.0};
  const Move a = table_move({350.0, 0.0, 0.0}, {10.0, 10.0, 0.0}, m);
  EXPECT_NEAR(a.time_s, std::max(profile_time_s(20.0, m.heading), profile_time_s(10.0, m.pitch)), 1e-12);
  EXPECT_NEAR(a.end.heading_unwrapped_deg, 370.0, 1e-9);  // through 0, 20 deg
  const Move b = table_move({0.0, 0.0, 0.0}, {170.0, 0.0, 0.0}, m);
  EXPECT_NEAR(b.time_s, profile_time_s(170.0, m.heading), 1e-12);
}

TEST(VisitOrder, ACableWrappedHeadingGoesTheLongWayRatherThanLeaveItsTravel) {
  const MotionLimits m = wrapped(MotionLimits{}, -270.0, 270.0);
  // At +250 the short way to 20 deg (+130) ends at 380, outside: back by 230 to 20.
  const Move back = table_move({250.0, 0.0, 0.0}, {20.0, 0.0, 0.0}, m);
  EXPECT_NEAR(back.end.heading_unwrapped_deg, 20.0, 1e-9);
  EXPECT_NEAR(back.time_s, profile_time_s(230.0, m.heading), 1e-12);
  // The free axis takes the short way.
  const Move free = table_move({250.0, 0.0, 0.0}, {20.0, 0.0, 0.0}, MotionLimits{});
  EXPECT_NEAR(free.time_s, profile_time_s(130.0, m.heading), 1e-12);
}

TEST(VisitOrder, ThePresetsGetAFasterPermutationAndTheSameInputTheSameOrder) {
  const MotionLimits m;  // 20 deg/s, 40 deg/s^2, as the simulated table
  for (const char* name : {"paper46", "level36+tilt30", "level36", "three-axis"}) {
    const auto positions = preset(name);
    const int n = static_cast<int>(positions.size());
    const std::vector<int> order = optimised_order({}, positions, m);
    ASSERT_TRUE(is_permutation_of(order, n)) << name;
    const double listed_s = order_move_time_s({}, positions, listed_order(n), m);
    const double planned_s = order_move_time_s({}, positions, order, m);
    EXPECT_LE(planned_s, listed_s) << name;
    EXPECT_EQ(optimised_order({}, positions, m), order) << name;
  }
  // paper46 is listed ring by ring from pitch -90: the order saves at least a tenth of its motion.
  const auto paper = preset("paper46");
  EXPECT_LT(order_move_time_s({}, paper, optimised_order({}, paper, m), m),
            0.9 * order_move_time_s({}, paper, listed_order(46), m));
}

TEST(VisitOrder, RandomSchedulesNeverGetSlowerAndStayPermutations) {
  std::mt19937 rng(12);
  for (int seed = 0; seed < 60; ++seed) {
    const int n = 5 + seed % 40;
    const auto positions = random_positions(rng, n, seed % 3 == 0);
    MotionLimits m = random_limits(rng);
    if (seed % 2) m = wrapped(m, -200.0 - seed, 200.0 + seed);
    const TablePose start{0.0, 0.0, 0.0};
    const std::vector<int> order = optimised_order(start, positions, m);
    ASSERT_TRUE(is_permutation_of(order, n)) << seed;
    EXPECT_LE(order_move_time_s(start, positions, order, m), order_move_time_s(start, positions, listed_order(n), m))
        << seed;
  }
}

TEST(VisitOrder, SmallInstancesAreWithinOnePercentOfTheOptimumOnAverage) {
  std::mt19937 rng(2026);
  double sum_ratio = 0.0;
  double worst = 1.0;
  int optimal = 0;
  constexpr int kInstances = 120;
  for (int k = 0; k < kInstances; ++k) {
    const int n = 5 + k % 4;  // 5 .. 8 positions: 8! = 40320 orders
    const auto positions = random_positions(rng, n, k % 5 == 0);
    MotionLimits m = random_limits(rng);
    if (k % 3 == 0) m = wrapped(m, -190.0, 190.0);
    const TablePose start{0.0, 0.0, 0.0};
    const double best = brute_force_s(start, positions, m);
    const double planned = order_move_time_s(start, positions, optimised_order(start, positions, m), m);
    ASSERT_GE(planned, best - 1e-9) << k;
    const double ratio = planned / best;
    sum_ratio += ratio;
    worst = std::max(worst, ratio);
    if (ratio < 1.0 + 1e-9) ++optimal;
  }
  // Measured: mean 1.003, worst 1.17, 110 of 120 exact (docs/station.md, "Visiting order").
  EXPECT_LE(sum_ratio / kInstances, 1.01);
  EXPECT_LE(worst, 1.25);
  EXPECT_GE(optimal, kInstances * 85 / 100);
}

TEST(VisitOrder, ACableWrappedOrderStaysInsideTheTravel) {
  std::mt19937 rng(5);
  for (int seed = 0; seed < 30; ++seed) {
    const auto positions = random_positions(rng, 30);
    const MotionLimits m = wrapped(random_limits(rng), -180.0, 180.0 + 10.0 * seed);
    const std::vector<int> order = optimised_order({}, positions, m);
    TablePose pose;
    for (int k : order) {
      const Move move = table_move(pose, positions[static_cast<std::size_t>(k)], m);
      ASSERT_TRUE(std::isfinite(move.time_s));
      EXPECT_GE(move.end.heading_unwrapped_deg, *m.heading_min_deg - 1e-9);
      EXPECT_LE(move.end.heading_unwrapped_deg, *m.heading_max_deg + 1e-9);
      pose = move.end;
    }
  }
}

TEST(VisitOrder, OrderTextRoundTripsAndRejectsWhatIsNotAPermutation) {
  const std::vector<int> order{2, 0, 1};
  EXPECT_EQ(format_order(order), "3,1,2");
  EXPECT_EQ(parse_order("3,1,2", 3), order);
  EXPECT_FALSE(parse_order("3,1,1", 3));
  EXPECT_FALSE(parse_order("3,1", 3));
  EXPECT_FALSE(parse_order("0,1,2", 3));
  EXPECT_FALSE(parse_order("1,2,x", 3));
  EXPECT_FALSE(parse_order("", 3));
  const RecordedOrder r = parse_visit_order_event("verification order optimised: move time 1.0 s (as listed 2.0 s): 2,1");
  ASSERT_TRUE(r.phase);
  EXPECT_EQ(*r.phase, db::Phase::verification);
  EXPECT_EQ(r.order_text, "2,1");
  EXPECT_FALSE(parse_visit_order_event("something else: 1,2").phase);
}

std::string config_error(const std::string& text) {
  try {
    (void)parse_station_config(text, "station.toml");
  } catch (const compass::rig::config::ConfigError& e) {
    return e.what();
  }
  return "(no error)";
}

TEST(VisitOrderConfig, KeysAreReadCheckedAndWrittenBack) {
  const StationConfig c = parse_station_config(
      "[turntable]\nmax_rate_deg_per_s = 15\nheading_accel_deg_per_s2 = 12.5\npitch_rate_deg_per_s = 8\n"
      "heading_min_deg = -270\nheading_max_deg = 270\n[schedule]\norder = \"as-listed\"\n",
      "station.toml");
  EXPECT_EQ(c.schedule.order, "as-listed");
  EXPECT_EQ(c.verify.order, "optimised");
  EXPECT_DOUBLE_EQ(c.turntable.heading_motion.rate_deg_per_s, 15.0);  // the table's rate by default
  EXPECT_DOUBLE_EQ(c.turntable.heading_motion.accel_deg_per_s2, 12.5);
  EXPECT_DOUBLE_EQ(c.turntable.pitch_motion.rate_deg_per_s, 8.0);
  const MotionLimits m = motion_limits(c.turntable);
  EXPECT_TRUE(m.heading_wrapped());
  EXPECT_DOUBLE_EQ(*m.heading_min_deg, -270.0);
  // The effective configuration reads back the same.
  const StationConfig again = parse_station_config(to_toml(c), "again.toml");
  EXPECT_EQ(again.schedule.order, "as-listed");
  EXPECT_DOUBLE_EQ(again.turntable.heading_motion.accel_deg_per_s2, 12.5);
  EXPECT_DOUBLE_EQ(again.turntable.heading_max_deg.value_or(0.0), 270.0);

  EXPECT_NE(config_error("[schedule]\norder = \"random\"\n").find("[schedule] order"), std::string::npos);
  EXPECT_NE(config_error("[turntable]\nheading_min_deg = -180\n").find("heading_max_deg"), std::string::npos);
  EXPECT_NE(config_error("[turntable]\nheading_min_deg = -90\nheading_max_deg = 90\n").find("at least 360"),
            std::string::npos);
  EXPECT_NE(config_error("[turntable]\npitch_accel_deg_per_s2 = 0\n").find("pitch_accel_deg_per_s2"), std::string::npos);
}

/// The orders a run recorded, and the orders its positions were committed in.
struct RecordedRun {
  std::vector<std::vector<int>> recorded;   ///< per phase (calibration, verification)
  std::vector<std::vector<int>> committed;  ///< per phase, schedule indices by commit
  int order_events = 0;
};

RecordedRun read_run(const std::filesystem::path& db_path, db::RunId run_id, const StationConfig& config) {
  db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
  RecordedRun out;
  out.recorded.resize(2);
  out.committed.resize(2);
  for (const db::Event& e : store.events(run_id)) {
    if (e.kind != kVisitOrderEvent) continue;
    const RecordedOrder r = parse_visit_order_event(e.detail);
    if (!r.phase) continue;
    ++out.order_events;
    const auto& list = *r.phase == db::Phase::calibration ? config.schedule.positions : config.verify.positions;
    out.recorded[static_cast<std::size_t>(*r.phase)] = parse_order(r.order_text, static_cast<int>(list.size())).value();
  }
  auto positions = store.positions(run_id);
  std::sort(positions.begin(), positions.end(), [](const db::Position& a, const db::Position& b) { return a.id < b.id; });
  for (const db::Position& p : positions) out.committed[static_cast<std::size_t>(p.phase)].push_back(p.index);
  return out;
}

TEST(VisitOrderRun, TheRunRecordsItsOrdersAndFollowsThem) {
  TestRig t;
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  const RecordedRun run = read_run(t.config.db_path, r.run_id, t.config);
  EXPECT_EQ(run.order_events, 2);
  const MotionLimits m = motion_limits(t.config.turntable);
  EXPECT_EQ(run.recorded[0], optimised_order({}, t.config.schedule.positions, m));
  EXPECT_NE(run.recorded[0], listed_order(static_cast<int>(t.config.schedule.positions.size())));
  EXPECT_EQ(run.committed[0], run.recorded[0]);
  EXPECT_EQ(run.committed[1], run.recorded[1]);
}

TEST(VisitOrderRun, AsListedKeepsTheSchedulesOrder) {
  TestRig t;
  t.config.schedule.order = "as-listed";
  t.config.verify.order = "as-listed";
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  const RecordedRun run = read_run(t.config.db_path, r.run_id, t.config);
  EXPECT_EQ(run.committed[0], listed_order(static_cast<int>(t.config.schedule.positions.size())));
  EXPECT_EQ(run.committed[1], listed_order(static_cast<int>(t.config.verify.positions.size())));
}

TEST(VisitOrderRun, AResumedRunKeepsTheRecordedOrderWhenTheLimitsChanged) {
  TestRig t;
  t.config.encoder.link.retries = 2;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 12; }, 60s));
  t.rig->modbus_server().set_exception_on_register(2, 6, 4, drivers::sim::RegisterKind::input);
  const RunResult r = future.get();
  t.rig->modbus_server().clear_faults();
  ASSERT_EQ(r.exit_code, kExitAborted) << r.message << "\n" << log.str();

  // Other axis limits would plan another order now; the resumed run keeps the recorded one.
  StationConfig changed = t.config;
  changed.turntable.heading_motion = {5.0, 2.0};
  changed.turntable.pitch_motion = {20.0, 400.0};
  const auto& cal = t.config.schedule.positions;
  ASSERT_NE(optimised_order({}, cal, motion_limits(changed.turntable)),
            optimised_order({}, cal, motion_limits(t.config.turntable)));
  const RecordedRun before = read_run(t.config.db_path, r.run_id, t.config);
  ASSERT_GT(before.committed[0].size(), 0u);
  ASSERT_LT(before.committed[0].size(), cal.size());

  std::ostringstream again;
  const RunResult resumed = run_quietly(changed, "SIM-0001", again, true);
  ASSERT_EQ(resumed.exit_code, kExitPass) << resumed.message << "\n" << again.str();
  ASSERT_EQ(resumed.run_id, r.run_id);
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  const RecordedRun after = read_run(t.config.db_path, r.run_id, t.config);
  EXPECT_EQ(after.order_events, 2);  // the calibration order once, the verification order once
  EXPECT_EQ(after.committed[0], before.recorded[0]);
  EXPECT_EQ(after.committed[1], after.recorded[1]);
}

}  // namespace
}  // namespace compass::rig::test
