// Shared pieces of the rig's end-to-end tests: a temporary directory, a simulated rig with a
// fast test configuration, and checks that a recorded run is complete and correct.
#pragma once

#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <set>
#include <sstream>
#include <string>
#include <thread>

#include <gtest/gtest.h>
#include <modbus/modbus.h>

#include "compass/db/run_store.hpp"
#include "compass/drivers/sim/sim_rig.hpp"
#include "compass/rig/demo.hpp"
#include "compass/rig/station.hpp"

namespace compass::rig::test {

inline constexpr double kTestTimeScale = 50.0;

struct TempDir {
  std::filesystem::path path;
  TempDir() {
    static int counter = 0;
    path = std::filesystem::temp_directory_path() /
           ("compass-rig-test-" + std::to_string(::getpid()) + "-" + std::to_string(counter++));
    std::filesystem::remove_all(path);
    std::filesystem::create_directories(path);
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path, ec);
  }
  std::filesystem::path write(const std::string& name, const std::string& text) const {
    std::ofstream(path / name) << text;
    return path / name;
  }
};

/// Waits (polling, never a blind sleep) until `condition` holds; false on timeout.
/// run_station() for a test: plain output into `log`, no signal handling.
inline RunResult run_quietly(const StationConfig& config, const std::string& unit, std::ostringstream& log,
                             bool resume = false) {
  RunOptions options;
  options.unit_serial = unit;
  options.resume = resume;
  options.output = OutputMode::plain;
  options.out = &log;
  options.handle_signals = false;
  return run_station(config, options);
}

inline bool wait_until(const std::function<bool()>& condition, std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    if (condition()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  return condition();
}

/// 18 verification positions, none of them a paper46 position.
inline const char* kVerifyCsv =
    "heading_deg,pitch_deg,roll_deg\n"
    "15,0,0\n45,0,0\n75,0,0\n105,0,0\n135,0,0\n165,0,0\n195,0,0\n225,0,0\n255,0,0\n285,0,0\n315,0,0\n345,0,0\n"
    "45,30,0\n165,30,0\n285,30,0\n105,-30,0\n225,-30,0\n345,-30,0\n";

/// A simulated rig with its compass behind a stable symlink (so that a disconnect, which
/// creates a new pty, can be reopened by path).
struct TestRig {
  TempDir dir;
  std::unique_ptr<drivers::sim::SimRig> rig;
  StationConfig config;
  std::filesystem::path verify_csv;

  explicit TestRig(const std::string& serial = "SIM-0001",
                   const std::function<void(drivers::sim::SimRigConfig&)>& tweak = {}) {
    drivers::sim::SimRigConfig sc = demo_sim_config(serial, kTestTimeScale);
    sc.compass.link_path = (dir.path / "compass-port").string();
    if (tweak) tweak(sc);
    rig = std::make_unique<drivers::sim::SimRig>(sc);
    rig->start();
    config = demo_station_config(rig->modbus_port(), rig->compass_pty_path(), kTestTimeScale);
    config.db_path = dir.path / "runs.db";
    config.schedule.samples_per_position = 3;
    verify_csv = dir.write("verify.csv", kVerifyCsv);
    config.verify.preset.clear();
    config.verify.file = verify_csv;
    config.verify.samples_per_position = 3;
    resolve_schedules(config);
  }

  /// The configuration as a TOML file (for the compass-rig binary).
  std::filesystem::path write_config(const std::string& extra = "") const {
    std::string text = to_toml(config) + extra;
    return dir.write("station.toml", text);
  }
};

/// Checks that run `run_id` in `db_path` is complete: both schedules, every position exactly
/// once with `samples` samples, a calibration and a certificate resting on the stored samples.
inline void expect_complete_run(const std::filesystem::path& db_path, db::RunId run_id, const StationConfig& config) {
  db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
  const auto run = store.run(run_id);
  ASSERT_TRUE(run.has_value());
  EXPECT_EQ(run->state, db::RunState::completed) << run->state_detail;
  const auto positions = store.positions(run_id);
  std::set<std::pair<int, int>> seen;
  std::size_t calibration = 0;
  std::size_t verification = 0;
  for (const db::Position& p : positions) {
    EXPECT_TRUE(seen.insert({static_cast<int>(p.phase), p.index}).second) << "position twice: " << p.index;
    const ScheduleConfig& s = p.phase == db::Phase::calibration ? config.schedule : config.verify;
    ASSERT_LT(static_cast<std::size_t>(p.index), s.positions.size());
    EXPECT_EQ(p.samples.size(), static_cast<std::size_t>(s.samples_per_position));
    const auto& sp = s.positions[static_cast<std::size_t>(p.index)];
    EXPECT_NEAR(p.commanded_pitch_deg, sp.pitch_deg, 1e-9);
    // the encoder truth agrees with the setpoint within the in-position window
    double dh = std::fmod(p.truth_heading_deg - sp.heading_deg + 540.0, 360.0) - 180.0;
    EXPECT_LE(std::abs(dh), config.turntable.in_position_window_deg);
    EXPECT_LE(std::abs(p.truth_pitch_deg - sp.pitch_deg), config.turntable.in_position_window_deg);
    (p.phase == db::Phase::calibration ? calibration : verification)++;
  }
  EXPECT_EQ(calibration, config.schedule.positions.size());
  EXPECT_EQ(verification, config.verify.positions.size());
  const auto calibrations = store.calibrations(run_id);
  EXPECT_EQ(calibrations.size(), 1u);
  const auto certificates = store.certificates(run_id);
  ASSERT_EQ(certificates.size(), 1u);
  EXPECT_EQ(certificates[0].samples_sha256, store.samples_sha256(run_id));
}

inline bool has_event(const std::filesystem::path& db_path, db::RunId run_id, const std::string& kind) {
  db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
  for (const db::Event& e : store.events(run_id)) {
    if (e.kind == kind) return true;
  }
  return false;
}

/// Any event of `kind` in the store (opened read-only next to a running writer).
inline bool has_event_any(const std::filesystem::path& db_path, const std::string& kind) {
  if (!std::filesystem::exists(db_path)) return false;
  db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
  for (const db::Event& e : store.events()) {
    if (e.kind == kind) return true;
  }
  return false;
}

/// One holding register of a Modbus TCP server on 127.0.0.1 (a real client), -1 on failure.
inline int read_holding_register(std::uint16_t port, int unit_id, int address) {
  modbus_t* ctx = modbus_new_tcp("127.0.0.1", port);
  if (ctx == nullptr) return -1;
  int value = -1;
  std::uint16_t reg = 0;
  if (modbus_set_slave(ctx, unit_id) == 0 && modbus_connect(ctx) == 0) {
    if (modbus_read_registers(ctx, address, 1, &reg) == 1) value = reg;
    modbus_close(ctx);
  }
  modbus_free(ctx);
  return value;
}

}  // namespace compass::rig::test
