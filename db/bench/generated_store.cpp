// Generated run stores for the benchmarks: see generated_store.hpp.
#include "generated_store.hpp"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <string>
#include <vector>

#include <unistd.h>

#include <CLI/CLI.hpp>

#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/db/certificate_payload.hpp"

namespace compass::db::bench {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

Position make_position(Phase phase, int index, const calib::Attitude& truth, int samples,
                       const calib::SensorErrorModel& model, const calib::SiteField& site, std::mt19937_64& rng,
                       std::int64_t& sequence) {
  Position p;
  p.phase = phase;
  p.index = index;
  p.commanded_heading_deg = truth.heading_deg;
  p.commanded_pitch_deg = truth.pitch_deg;
  p.commanded_roll_deg = truth.roll_deg;
  p.truth_heading_deg = truth.heading_deg;
  p.truth_pitch_deg = truth.pitch_deg;
  p.truth_roll_deg = truth.roll_deg;
  p.settle_time_ms = 400.0;
  for (int k = 0; k < samples; ++k) {
    const auto r = calib::simulate_reading(model, site, truth, &rng);
    Sample s;
    s.sequence = sequence++;
    s.device_time_ms = sequence * 20;
    s.host_monotonic_ns = sequence * 20'000'000;
    s.mag_raw_uT = {r.mag_uT.x(), r.mag_uT.y(), r.mag_uT.z()};
    s.accel_raw_mps2 = {r.accel_mps2.x(), r.accel_mps2.y(), r.accel_mps2.z()};
    s.temperature_degC = 25.0;
    p.samples.push_back(s);
  }
  return p;
}

void generate_store(const fs::path& file, int units, int samples_per_position, const SigningKey* key) {
  generate_store(file, units, samples_per_position, "bench", "GEN", 20261213, false, key);
}

void generate_store(const fs::path& file, int units, int samples_per_position, const std::string& station_id,
                    const std::string& serial_prefix, std::uint64_t seed, bool quiet, const SigningKey* key) {
  fs::remove(file);
  fs::remove(file.string() + "-wal");
  fs::remove(file.string() + "-shm");
  auto store = RunStore::open(file);
  store.upsert_station({station_id, "generated"});
  const auto cal_schedule = calib::paper46_schedule();
  const auto ver_schedule = calib::level36_tilt30_schedule();
  calib::SiteField site;
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.001;
  bounds.accel_noise_sigma_mps2 = 0.005;
  std::mt19937_64 rng(seed);
  const auto t0 = Clock::now();
  constexpr int kUnitsPerTransaction = 100;
  for (int u0 = 0; u0 < units; u0 += kUnitsPerTransaction) {
    Transaction tx(store);
    for (int u = u0; u < std::min(units, u0 + kUnitsPerTransaction); ++u) {
      char number[16];
      std::snprintf(number, sizeof number, "-%05d", u);
      const std::string serial = serial_prefix + number;
      store.upsert_unit({serial, "sim", "1.0"});
      NewRun nr;
      nr.unit_serial = serial;
      nr.station_id = station_id;
      nr.software_version = "bench";
      nr.config_text = "[calibration]\nmethod = \"automatic\"\n";
      nr.method = "automatic";
      nr.max_heading_error_deg = 0.5;
      const RunId run = store.begin_run(nr);
      const auto model = calib::random_error_model(rng, bounds);
      std::int64_t seq = 0;
      std::vector<Position> positions;
      for (std::size_t i = 0; i < cal_schedule.size(); ++i)
        positions.push_back(make_position(Phase::calibration, static_cast<int>(i), cal_schedule[i],
                                          samples_per_position, model, site, rng, seq));
      for (std::size_t i = 0; i < ver_schedule.size(); ++i)
        positions.push_back(make_position(Phase::verification, static_cast<int>(i), ver_schedule[i],
                                          samples_per_position, model, site, rng, seq));
      for (const auto& p : positions) store.record_position(run, p);
      // The run's own calibration and certificate, as the station would have stored them.
      std::vector<calib::Sample> cal_samples, ver_samples;
      for (const auto& p : positions)
        for (const auto& s : p.samples) {
          calib::Sample c;
          c.mag_raw_uT = {s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2]};
          c.accel_raw_mps2 = {s.accel_raw_mps2[0], s.accel_raw_mps2[1], s.accel_raw_mps2[2]};
          c.truth = calib::Attitude{p.truth_heading_deg, p.truth_pitch_deg, p.truth_roll_deg};
          c.position_index = p.index;
          (p.phase == Phase::calibration ? cal_samples : ver_samples).push_back(c);
        }
      const auto outcome = calib::calibrate(cal_samples, calib::Method::automatic);
      if (outcome.status == calib::FitStatus::ok) {
        const auto& cal = outcome.calibration;
        Calibration d;
        d.run_id = run;
        d.method = calib::to_string(cal.method);
        for (int r = 0; r < 3; ++r)
          for (int k = 0; k < 3; ++k) {
            d.mag_matrix[static_cast<std::size_t>(3 * r + k)] = cal.mag.matrix(r, k);
            d.accel_matrix[static_cast<std::size_t>(3 * r + k)] = cal.accel.matrix(r, k);
          }
        for (int r = 0; r < 3; ++r) {
          d.mag_offset_uT[static_cast<std::size_t>(r)] = cal.mag.offset_uT(r);
          d.accel_offset_mps2[static_cast<std::size_t>(r)] = cal.accel.offset_mps2(r);
        }
        d.calibration_json = "{}";
        d.id = store.store_calibration(d);
        const auto cert = calib::certify(cal, ver_samples, 0.0, 0.5);
        Certificate c;
        c.run_id = run;
        c.calibration_id = d.id;
        c.verdict = cert.pass ? Verdict::pass : Verdict::fail;
        c.limit_deg = 0.5;
        c.peak_error_deg = cert.errors.peak_abs_deg;
        c.rms_error_deg = cert.errors.rms_deg;
        c.mean_error_deg = cert.errors.mean_deg;
        const SamplesDigests digests = RunStore::samples_digests(positions);
        c.samples_sha256 = digests.all;
        c.created_utc_ms = now_utc_ms();
        if (key != nullptr) {
          const Run row = store.run(run).value();
          const PayloadRecords records{serial, "sim", "1.0", &row, &d, &c, digests};
          c.payload = certificate_payload(records);
          c.signature = key->sign(*c.payload);
          c.key_fingerprint = key->fingerprint();
        }
        store.store_certificate(c);
      }
      store.set_run_state(run, RunState::completed);
    }
    tx.commit();
    if (!quiet && (u0 / kUnitsPerTransaction) % 10 == 9)
      std::fprintf(stderr, "  generated %d units (%.0f s)\n", u0 + kUnitsPerTransaction, std::chrono::duration<double>(Clock::now() - t0).count());
  }
  const double s = std::chrono::duration<double>(Clock::now() - t0).count();
  const std::size_t samples = static_cast<std::size_t>(units) * (cal_schedule.size() + ver_schedule.size()) *
                              static_cast<std::size_t>(samples_per_position);
  if (quiet) return;
  std::printf("generated %d units%s, %zu samples (%zu positions x %d samples per unit) in %.1f s; file %.0f MB\n",
              units, key != nullptr ? " (certificates signed)" : "", samples, cal_schedule.size() + ver_schedule.size(), samples_per_position, s,
              static_cast<double>(fs::file_size(file)) / 1e6);
}

void add_generated_store_options(CLI::App& app, GeneratedStoreOptions& options, const std::string& default_dir_stem) {
  options.dir = std::filesystem::temp_directory_path() / (default_dir_stem + "-" + std::to_string(::getpid()));
  app.add_option("--dir", options.dir, "directory of the generated store")->capture_default_str();
  app.add_option("--units", options.units, "units in the generated store")->capture_default_str()->check(CLI::Range(0, 1000000000));
  app.add_option("--samples-per-position", options.samples_per_position, "readings per position")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000000));
  app.add_flag("--keep", options.keep, "leave the directory for a later --reuse");
  app.add_flag("--reuse", options.reuse, "take the store already in --dir instead of generating one");
}

}  // namespace compass::db::bench
