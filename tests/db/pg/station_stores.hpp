// Station stores for the line store tests: units recorded from calib's forward model at a named
// station, with certificates that claim a given verdict and peak error (optionally signed as a
// station signs them: the canonical payload, Ed25519), retests, unfinished runs, and run end
// times spread over days.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "compass/calib/attitude.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/certificate_payload.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "raw_sqlite.hpp"

namespace compass::db::test {

/// The key the test stations sign with (from a fixed seed: the same in every process).
inline const SigningKey& station_test_key() {
  static const SigningKey key = SigningKey::from_seed(std::string(kEd25519SeedBytes, '\x5a'));
  return key;
}

struct UnitRun {
  std::string serial;
  Verdict verdict = Verdict::pass;
  double peak_error_deg = 0.2;
  bool signed_certificate = false;
  int samples_per_position = 3;
  std::array<double, 3> mag_offset_uT{1.0, 2.0, 3.0};
  std::uint64_t seed = 1;
  const SigningKey* key = nullptr;  ///< signs a signed_certificate; null: station_test_key()
  /// Recorded as a sweep run is (station store schema 5): every calibration sample with a truth
  /// of its own, between the position's and the next degree, and the encoder readings around it.
  bool sweep = false;
};

/// Records one completed run of `u` at `station` into `store`, with its calibration, certificate
/// and two events, in one transaction (one commit, not one per position); returns the run id.
inline RunId record_station_run(RunStore& store, const std::string& station, const UnitRun& u) {
  Transaction tx(store);
  store.upsert_station({station, "station " + station});
  store.upsert_unit({u.serial, "CMPS-3", "2.0.1"});
  NewRun nr;
  nr.unit_serial = u.serial;
  nr.station_id = station;
  nr.config_text = "[station]\nid = \"" + station + "\"\n";
  nr.method = "reference";
  nr.north_offset_deg = 7.5;
  nr.max_heading_error_deg = 0.5;
  nr.software_version = "0.1.0";
  nr.git_revision = "test";
  const RunId run = store.begin_run(nr);
  std::mt19937_64 rng(u.seed);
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
      p.commanded_heading_deg = schedule[i].heading_deg;
      p.commanded_pitch_deg = schedule[i].pitch_deg;
      p.truth_heading_deg = calib::wrap_deg_360(schedule[i].heading_deg - 7.5);
      p.truth_pitch_deg = schedule[i].pitch_deg;
      p.truth_roll_deg = schedule[i].roll_deg;
      p.settle_time_ms = 300.0 + static_cast<double>(i);
      for (int k = 0; k < u.samples_per_position; ++k) {
        const auto r = calib::simulate_reading(model, site, schedule[i], &rng);
        Sample s;
        s.sequence = seq++;
        s.device_time_ms = seq * 20;
        s.host_monotonic_ns = seq * 20'000'000 + 17;
        s.mag_raw_uT = {r.mag_uT.x(), r.mag_uT.y(), r.mag_uT.z()};
        s.accel_raw_mps2 = {r.accel_mps2.x(), r.accel_mps2.y(), r.accel_mps2.z()};
        s.temperature_degC = 25.0 + 0.01 * k;
        if (k % 2 == 1) s.unit_heading_deg = schedule[i].heading_deg + 0.3;
        if (u.sweep && phase == Phase::calibration) {
          const double along = static_cast<double>(k) / u.samples_per_position;
          s.truth_deg = std::array<double, 3>{calib::wrap_deg_360(p.truth_heading_deg + along + 1e-9 * seq),
                                              p.truth_pitch_deg - 0.01 * along, p.truth_roll_deg + 0.003};
          for (int e = 0; e < 2; ++e)
            p.encoder_readings.push_back(EncoderSample{s.host_monotonic_ns - 5'000'000 + e * 9'999'991,
                                                       calib::wrap_deg_360(p.truth_heading_deg + along + 0.37 * e),
                                                       p.truth_pitch_deg + 0.001 * e, p.truth_roll_deg - 1e-7 * seq});
        }
        p.samples.push_back(s);
      }
      store.record_position(run, p);
    }
  };
  record(Phase::calibration, calib::paper46_schedule());
  record(Phase::verification, calib::level36_tilt30_schedule());
  store.record_event({0, run, 0, EventLevel::info, "operator", "started by test"});
  Calibration c;
  c.run_id = run;
  c.method = "reference";
  c.mag_offset_uT = u.mag_offset_uT;
  // A 2-degree rotation about z times a symmetric stretch: misalignment angle 2 deg.
  const double a = 2.0 * M_PI / 180.0;
  c.mag_matrix = {1.01 * std::cos(a), -std::sin(a), 0.0, std::sin(a), 0.99 * std::cos(a), 0.0, 0.0, 0.0, 1.0};
  c.quality_json = "{\"mag_residual_rms\": " + std::to_string(0.01 + 0.001 * static_cast<double>(u.seed % 7)) + "}";
  c.calibration_json = "{\"method\": \"reference\"}";
  const CalibrationId cal = store.store_calibration(c);
  Certificate cert;
  cert.run_id = run;
  cert.calibration_id = cal;
  cert.verdict = u.verdict;
  cert.limit_deg = 0.5;
  cert.peak_error_deg = u.peak_error_deg;
  cert.rms_error_deg = u.peak_error_deg / 2;
  cert.mean_error_deg = -u.peak_error_deg / 10;
  cert.samples_sha256 = store.samples_sha256(run);
  cert.detail_json = "{\"reason\": \"test\"}";
  cert.created_utc_ms = now_utc_ms();
  if (u.signed_certificate) {
    const SigningKey& key = u.key != nullptr ? *u.key : station_test_key();
    const Run row = store.run(run).value();
    const Calibration stored = store.calibration(cal).value();
    const PayloadRecords records{u.serial, "CMPS-3", "2.0.1", &row, &stored, &cert, store.samples_digests(run)};
    cert.payload = certificate_payload(records);
    cert.signature = key.sign(*cert.payload);
    cert.key_fingerprint = key.fingerprint();
  }
  store.store_certificate(cert);
  store.record_event({0, run, 0, EventLevel::warning, "retry", "modbus timeout, retried"});
  store.set_run_state(run, RunState::completed);
  tx.commit();
  return run;
}

/// A run begun and left running (or marked interrupted) with one position.
inline RunId record_unfinished_run(RunStore& store, const std::string& station, const std::string& serial,
                                   RunState state) {
  store.upsert_station({station, ""});
  store.upsert_unit({serial, "CMPS-3", "2.0.1"});
  NewRun nr;
  nr.unit_serial = serial;
  nr.station_id = station;
  nr.config_text = "x";
  const RunId run = store.begin_run(nr);
  Position p;
  p.samples.resize(2);
  store.record_position(run, p);
  if (state == RunState::interrupted) store.mark_running_interrupted(serial);
  return run;
}

/// Sets a run's end time behind the store's back (runs.ended_utc_ms is not evidence), to spread
/// runs over days.
inline void set_ended(const std::filesystem::path& file, RunId run, std::int64_t ended_utc_ms) {
  raw_exec(file, "UPDATE runs SET ended_utc_ms = " + std::to_string(ended_utc_ms) + " WHERE id = " + std::to_string(run));
}

}  // namespace compass::db::test
