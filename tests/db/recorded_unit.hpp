// Shared by the export, replay and report tests: a store holding units recorded from calib's
// forward model, and compass-rig run in-process with its output captured.
#pragma once

#include <filesystem>
#include <iostream>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "compass/calib/attitude.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/cli.hpp"
#include "raw_sqlite.hpp"
#include "test_support.hpp"

namespace compass::db {

inline constexpr double kNorthOffsetDeg = 12.5;
inline constexpr int kSamplesPerPosition = 4;

struct CliResult {
  int exit_code;
  std::string out;
  std::string err;
};

inline CliResult cli(std::vector<std::string> args) {
  args.insert(args.begin(), "compass-rig");
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  std::ostringstream out, err;
  auto* old_out = std::cout.rdbuf(out.rdbuf());
  auto* old_err = std::cerr.rdbuf(err.rdbuf());
  const int rc = rig::run_cli(static_cast<int>(argv.size()), argv.data());
  std::cout.rdbuf(old_out);
  std::cerr.rdbuf(old_err);
  return {rc, out.str(), err.str()};
}

/// Records one completed run of `serial` from calib's forward model (error model from `seed`),
/// with an original certificate that claims `verdict` at `peak_error_deg` (by default FAIL at
/// 9.9 deg, whatever the data say). Returns the run id.
inline RunId record_unit(RunStore& store, const std::string& serial, std::uint64_t seed,
                         Verdict verdict = Verdict::fail, double peak_error_deg = 9.9) {
  store.upsert_station({"st1", ""});
  store.upsert_unit({serial, "CMPS-3", "2.0.1"});
  NewRun nr;
  nr.unit_serial = serial;
  nr.station_id = "st1";
  nr.config_text = "[calibration]\nmethod = \"reference\"\n[site]\nnorth_offset_deg = 12.5\n";
  nr.method = "reference";
  nr.north_offset_deg = kNorthOffsetDeg;
  nr.max_heading_error_deg = 0.5;
  const RunId run = store.begin_run(nr);
  std::mt19937_64 rng(seed);
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.0005;
  const auto model = calib::random_error_model(rng, bounds);
  const calib::SiteField site;
  std::int64_t seq = 0;
  auto record = [&](Phase phase, const std::vector<calib::Attitude>& schedule) {
    for (std::size_t i = 0; i < schedule.size(); ++i) {
      Position p;
      p.phase = phase;
      p.index = static_cast<std::int32_t>(i);
      // The encoder reads from its zero, which points kNorthOffsetDeg east of magnetic north.
      p.truth_heading_deg = calib::wrap_deg_360(schedule[i].heading_deg - kNorthOffsetDeg);
      p.truth_pitch_deg = schedule[i].pitch_deg;
      p.truth_roll_deg = schedule[i].roll_deg;
      for (int k = 0; k < kSamplesPerPosition; ++k) {
        const auto r = calib::simulate_reading(model, site, schedule[i], &rng);
        Sample s;
        s.sequence = seq++;
        s.mag_raw_uT = {r.mag_uT.x(), r.mag_uT.y(), r.mag_uT.z()};
        s.accel_raw_mps2 = {r.accel_mps2.x(), r.accel_mps2.y(), r.accel_mps2.z()};
        p.samples.push_back(s);
      }
      store.record_position(run, p);
    }
  };
  record(Phase::calibration, calib::paper46_schedule());
  record(Phase::verification, calib::level36_tilt30_schedule());
  Calibration c;
  c.run_id = run;
  c.method = "ellipsoid";
  c.mag_offset_uT = {1.0, 2.0, 3.0};
  const CalibrationId cal = store.store_calibration(c);
  Certificate cert;
  cert.run_id = run;
  cert.calibration_id = cal;
  cert.verdict = verdict;
  cert.limit_deg = 0.5;
  cert.peak_error_deg = peak_error_deg;
  cert.rms_error_deg = 5.0;
  cert.samples_sha256 = store.samples_sha256(run);
  store.store_certificate(cert);
  store.set_run_state(run, RunState::completed);
  return run;
}

/// Changes one recorded sample behind the store's back (the immutability trigger dropped, as a
/// tamperer would): the samples no longer hash to what their certificate recorded.
inline void tamper_with_a_sample(const std::filesystem::path& file) {
  test::raw_exec(file, "DROP TRIGGER samples_no_update; UPDATE samples SET mag_x_uT = mag_x_uT + 1e-6 "
                       "WHERE ordinal = 0 AND position_id = (SELECT min(id) FROM positions);");
}

/// A unit (of `model`) whose only run was begun and never finished.
inline RunId begin_unfinished_run(RunStore& store, const std::string& serial, const std::string& model = "CMPS-3") {
  const RunId run = test::begin_test_run(store, serial);
  store.upsert_unit({serial, model, "1.2.0"});
  return run;
}

}  // namespace compass::db
