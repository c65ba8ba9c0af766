// The sweep calibration end to end on the simulated rig through the real drivers: rings turned
// in alternating directions, every sample recorded with its own interpolated truth and every
// raw encoder reading, verification stop-and-go, and a ring interrupted redone on --resume.
#include <algorithm>
#include <array>
#include <cmath>
#include <future>
#include <sstream>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/calib/attitude.hpp"
#include "compass/calib/heading.hpp"
#include "compass/calib/calibration.hpp"
#include "records.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

using namespace std::chrono_literals;

// Slow enough that a sample's host timestamp is a fair clock at 20 deg/s, fast enough for a test.
constexpr double kSweepTimeScale = 5.0;

struct SweepRig {
  TempDir dir;
  std::unique_ptr<drivers::sim::SimRig> rig;
  StationConfig config;

  explicit SweepRig(int sim_latency_ms = 0) {
    drivers::sim::SimRigConfig sc = demo_sim_config("SIM-0001", kSweepTimeScale);
    sc.compass.link_path = (dir.path / "compass-port").string();
    sc.compass.latency_ms = sim_latency_ms;
    rig = std::make_unique<drivers::sim::SimRig>(sc);
    rig->start();
    config = demo_station_config(rig->modbus_port(), rig->compass_pty_path(), kSweepTimeScale);
    config.db_path = dir.path / "runs.db";
    config.schedule.mode = "sweep";
    config.schedule.sweep_pitches_deg = {-40.0, 0.0, 40.0};
    config.verify.preset = "level36";
    config.verify.samples_per_position = 3;
    resolve_schedules(config);
  }
};

TEST(SweepRun, RingsAreRecordedWithTheirOwnTruthAndVerificationStaysStopAndGo) {
  SweepRig t;
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_TRUE(r.exit_code == kExitPass || r.exit_code == kExitFail) << r.message << "\n" << log.str();
  ASSERT_TRUE(r.verdict.has_value());
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto rings = store.positions(r.run_id, db::Phase::calibration);
  ASSERT_EQ(rings.size(), 3u);
  for (const db::Position& ring : rings) {
    SCOPED_TRACE(ring.index);
    const double pitch = t.config.schedule.sweep_pitches_deg[static_cast<std::size_t>(ring.index)];
    const int direction = ring.index % 2 == 0 ? 1 : -1;
    EXPECT_EQ(ring.commanded_pitch_deg, pitch);
    // 18 s of sim time at 10 Hz: a sample every 2 deg or so
    EXPECT_GT(ring.samples.size(), 150u);
    EXPECT_GT(ring.encoder_readings.size(), ring.samples.size() / 4);
    double turned = 0.0;
    double last = ring.samples.front().truth_deg.value()[0];
    for (const db::Sample& s : ring.samples) {
      ASSERT_TRUE(s.truth_deg.has_value());
      EXPECT_NEAR((*s.truth_deg)[1], pitch, 0.05);
      const double step = calib::wrap_deg_180((*s.truth_deg)[0] - last);
      EXPECT_GE(direction * step, -1.0);  // one way only, but for the tracking loop's overshoot at the end
      turned += direction * step;
      last = (*s.truth_deg)[0];
    }
    EXPECT_GT(turned, 350.0);  // the whole ring
    for (std::size_t k = 1; k < ring.encoder_readings.size(); ++k) {
      EXPECT_GE(ring.encoder_readings[k].host_monotonic_ns, ring.encoder_readings[k - 1].host_monotonic_ns);
    }
    // Calibrated with the run's own calibration, each sample's heading agrees with its own
    // truth (a truth taken from the wrong sample would be off by degrees at 2 deg a sample).
    const calib::Calibration cal = from_db(store.run_calibration(r.run_id).value());
    std::vector<double> errors;
    for (const db::Sample& s : ring.samples) {
      const Eigen::Vector3d m(s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2]);
      const Eigen::Vector3d a(s.accel_raw_mps2[0], s.accel_raw_mps2[1], s.accel_raw_mps2[2]);
      const double truth = calib::wrap_deg_360((*s.truth_deg)[0] + t.config.north_offset_deg);
      const double heading = calib::tilt_compensated_heading_deg(calib::apply(cal.mag, m), calib::apply(cal.accel, a));
      errors.push_back(std::abs(calib::wrap_deg_180(heading - truth)));
    }
    std::sort(errors.begin(), errors.end());
    EXPECT_LT(errors[errors.size() / 2], 0.5);
  }
  const auto verification = store.positions(r.run_id, db::Phase::verification);
  EXPECT_EQ(verification.size(), t.config.verify.positions.size());
  for (const db::Position& p : verification) {
    EXPECT_TRUE(p.encoder_readings.empty());
    for (const db::Sample& s : p.samples) EXPECT_FALSE(s.truth_deg.has_value());
  }
  EXPECT_EQ(store.calibrations(r.run_id).size(), 1u);
  EXPECT_EQ(store.certificates(r.run_id).size(), 1u);
  const auto events = store.events(r.run_id);
  const auto sweep_events = std::count_if(events.begin(), events.end(), [](const db::Event& e) { return e.kind == "sweep_ring"; });
  EXPECT_EQ(sweep_events, 3);
  // the table never got a setpoint outside its travel
  EXPECT_EQ(t.rig->world().table_status().fault_code, drivers::TableFault::none);
}

double stored_latency_ms(const SweepRig& t, db::RunId run) {
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto cal = store.run_calibration(run);
  EXPECT_TRUE(cal.has_value());
  if (!cal) return NAN;
  const auto quality = nlohmann::json::parse(cal->quality_json);
  EXPECT_TRUE(quality.contains("sample_latency")) << cal->quality_json;
  EXPECT_TRUE(quality["sample_latency"]["estimated"].get<bool>());
  return quality["sample_latency"]["latency_ms"].get<double>();
}

// A unit whose samples show the table 30 ms (sim time) before they are sent, not configured:
// the run estimates the latency itself (host time, so 30 ms / time scale plus the transport)
// and stores it with the calibration. The bounds are wide: host delays only add to it.
TEST(SweepRun, TheUnitsLatencyIsEstimatedAndStoredWithTheCalibration) {
  SweepRig t(30);
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_TRUE(r.exit_code == kExitPass || r.exit_code == kExitFail) << r.message << "\n" << log.str();
  const double latency_ms = stored_latency_ms(t, r.run_id);
  EXPECT_GT(latency_ms, 0.5 * 30.0 / kSweepTimeScale) << log.str();
  EXPECT_LT(latency_ms, 30.0) << log.str();
  EXPECT_NE(log.str().find("sample latency"), std::string::npos);
}

/// Checks that `ring` is a whole ring of `t`'s sweep: its pitch, its samples all round, each with
/// its own truth at the ring's pitch, and its raw encoder readings in time order.
void expect_whole_ring(const SweepRig& t, const db::Position& ring) {
  SCOPED_TRACE(ring.index);
  ASSERT_GE(ring.index, 0);
  ASSERT_LT(static_cast<std::size_t>(ring.index), t.config.schedule.sweep_pitches_deg.size());
  const double pitch = t.config.schedule.sweep_pitches_deg[static_cast<std::size_t>(ring.index)];
  EXPECT_EQ(ring.commanded_pitch_deg, pitch);
  ASSERT_GT(ring.samples.size(), 150u);
  EXPECT_GT(ring.encoder_readings.size(), ring.samples.size() / 4);
  const int direction = ring.index % 2 == 0 ? 1 : -1;
  double turned = 0.0;
  double last = ring.samples.front().truth_deg.value_or(std::array<double, 3>{})[0];
  for (const db::Sample& s : ring.samples) {
    ASSERT_TRUE(s.truth_deg.has_value());
    EXPECT_NEAR((*s.truth_deg)[1], pitch, 0.05);
    turned += direction * calib::wrap_deg_180((*s.truth_deg)[0] - last);
    last = (*s.truth_deg)[0];
  }
  EXPECT_GT(turned, 350.0);
  for (std::size_t k = 1; k < ring.encoder_readings.size(); ++k) {
    EXPECT_GE(ring.encoder_readings[k].host_monotonic_ns, ring.encoder_readings[k - 1].host_monotonic_ns);
  }
}

// The table stalls while the second ring turns (the first committed): the ring faults at every
// attempt, the run stops resumable with the first ring alone stored, whole; --resume turns the
// second and third rings, not the first again, and the run completes. A resume under other
// rings is refused first.
TEST(SweepRun, ARingInterruptedWhileTurningIsTurnedAgainOnResumeAndOnlyWholeRingsAreStored) {
  SweepRig t;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  const auto rings_stored = [&] {
    if (!std::filesystem::exists(t.config.db_path)) return std::size_t{0};
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    const auto run = store.latest_run("SIM-0001");
    return run ? store.positions(run->id, db::Phase::calibration).size() : std::size_t{0};
  };
  ASSERT_TRUE(wait_until([&] { return rings_stored() >= 1; }, 120s)) << log.str();
  // The second ring (pitch 0, counter-clockwise from heading 0) well under way.
  const bool turning = wait_until(
      [&] {
        const drivers::AxisAngles a = t.rig->world().true_angles();
        return std::abs(a.pitch_deg) < 0.5 && calib::wrap_deg_180(a.heading_deg) < -30.0;
      },
      120s);
  ASSERT_TRUE(turning) << log.str();
  t.rig->world().set_stall(true);
  const bool ended = future.wait_for(120s) == std::future_status::ready;
  t.rig->world().set_stall(false);  // lets a run that did not give up finish
  ASSERT_TRUE(ended) << "the run kept turning a ring on a stalled table";
  const RunResult r = future.get();
  EXPECT_EQ(r.exit_code, kExitAborted) << r.message << "\n" << log.str();
  EXPECT_NE(r.message.find("calibration sweep ring 2"), std::string::npos) << r.message;
  EXPECT_NE(r.message.find("--resume"), std::string::npos) << r.message;
  std::vector<db::Sample> first_ring;
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    EXPECT_EQ(store.run(r.run_id)->state, db::RunState::interrupted);
    const auto rings = store.positions(r.run_id, db::Phase::calibration);
    ASSERT_EQ(rings.size(), 1u) << "only the ring that committed";
    EXPECT_EQ(rings[0].index, 0);
    expect_whole_ring(t, rings[0]);
    // nothing of the interrupted ring anywhere in the run
    EXPECT_EQ(store.sample_count(r.run_id), rings[0].samples.size());
    EXPECT_TRUE(store.positions(r.run_id, db::Phase::verification).empty());
    EXPECT_TRUE(store.calibrations(r.run_id).empty());
    EXPECT_TRUE(store.certificates(r.run_id).empty());
    first_ring = rings[0].samples;
  }

  // Other rings are another schedule: the resume is refused and the run left as it was.
  StationConfig other = t.config;
  other.schedule.sweep_pitches_deg = {-30.0, 0.0, 30.0};
  std::ostringstream refused_log;
  const RunResult refused = run_quietly(other, "SIM-0001", refused_log, true);
  EXPECT_EQ(refused.exit_code, kExitError) << refused.message;
  EXPECT_NE(refused.message.find("schedule differs"), std::string::npos) << refused.message;
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    EXPECT_EQ(store.run(r.run_id)->state, db::RunState::interrupted);
    EXPECT_EQ(store.sample_count(r.run_id), first_ring.size());
  }

  std::ostringstream again;
  const RunResult resumed = run_quietly(t.config, "SIM-0001", again, true);
  ASSERT_TRUE(resumed.exit_code == kExitPass || resumed.exit_code == kExitFail) << resumed.message << "\n" << again.str();
  EXPECT_EQ(resumed.run_id, r.run_id);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  EXPECT_EQ(store.run(r.run_id)->state, db::RunState::completed);
  const auto rings = store.positions(r.run_id, db::Phase::calibration);
  ASSERT_EQ(rings.size(), 3u);
  std::size_t samples = 0;
  for (std::size_t k = 0; k < rings.size(); ++k) {
    EXPECT_EQ(rings[k].index, static_cast<int>(k));  // each ring once, in order
    expect_whole_ring(t, rings[k]);
    samples += rings[k].samples.size();
  }
  // the first ring as it was stored before, not turned again
  ASSERT_EQ(rings[0].samples.size(), first_ring.size());
  EXPECT_EQ(rings[0].samples.front().host_monotonic_ns, first_ring.front().host_monotonic_ns);
  EXPECT_EQ(rings[0].samples.back().host_monotonic_ns, first_ring.back().host_monotonic_ns);
  const auto verification = store.positions(r.run_id, db::Phase::verification);
  EXPECT_EQ(verification.size(), t.config.verify.positions.size());
  for (const db::Position& p : verification) samples += p.samples.size();
  EXPECT_EQ(store.sample_count(r.run_id), samples);
  EXPECT_EQ(store.calibrations(r.run_id).size(), 1u);
  const auto certificates = store.certificates(r.run_id);
  ASSERT_EQ(certificates.size(), 1u);
  EXPECT_EQ(certificates[0].samples_sha256, store.samples_sha256(r.run_id));
  const auto events = store.events(r.run_id);
  const auto ring_events = std::count_if(events.begin(), events.end(), [](const db::Event& e) { return e.kind == "sweep_ring"; });
  EXPECT_EQ(ring_events, 3) << "a ring ended once each";
  EXPECT_NE(again.str().find("1 of 3 sweep rings already recorded"), std::string::npos) << again.str();
  EXPECT_EQ(t.rig->world().table_status().fault_code, drivers::TableFault::none);
}

}  // namespace
}  // namespace compass::rig::test
