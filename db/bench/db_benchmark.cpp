// Run store benchmark: durable sample inserts on a file database, and replay throughput over a
// generated store of many units.
//
//   db_benchmark [--dir DIR] [--units N] [--samples-per-position K] [--insert-samples N] [--keep]
//
// 1. Inserts: positions of 10, 20 and 50 samples, each position one durable transaction
//    (WAL, synchronous=FULL: the call returns after fsync), N samples per batch size; prints
//    samples/s, positions (commits)/s and the mean commit latency.
// 2. Replay: generates N units (default 10,000), each a completed run with the paper46
//    calibration sweep and the level36+tilt30 verification sweep, K samples per position, raw
//    readings from calib's forward sensor model with a random error model per unit, and the
//    run's own calibration and certificate; then times `compass-rig replay --db FILE` (read
//    samples + calibrate + certify + write, every unit) and prints units/s.
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include <fcntl.h>
#include <unistd.h>

#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/cli.hpp"

namespace {

namespace fs = std::filesystem;
using namespace compass;
using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

db::Position make_position(db::Phase phase, int index, const calib::Attitude& truth, int samples,
                           const calib::SensorErrorModel& model, const calib::SiteField& site,
                           std::mt19937_64& rng, std::int64_t& sequence) {
  db::Position p;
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
    db::Sample s;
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

void bench_inserts(const fs::path& dir, int total_samples) {
  std::printf("durable inserts (WAL, synchronous=FULL, one transaction per position), %d samples per row:\n",
              total_samples);
  calib::SiteField site;
  std::mt19937_64 rng(1);
  const auto model = calib::random_error_model(rng);
  for (int per_position : {10, 20, 50}) {
    const fs::path file = dir / ("inserts-" + std::to_string(per_position) + ".db");
    fs::remove(file);
    auto store = db::RunStore::open(file);
    store.upsert_station({"bench", ""});
    store.upsert_unit({"BENCH-0001", "sim", "1"});
    db::NewRun nr;
    nr.unit_serial = "BENCH-0001";
    nr.station_id = "bench";
    const db::RunId run = store.begin_run(nr);
    const int positions = total_samples / per_position;
    std::vector<db::Position> rows;
    std::int64_t seq = 0;
    for (int i = 0; i < positions; ++i)
      rows.push_back(make_position(db::Phase::calibration, i, {double(i % 360), 0.0, 0.0}, per_position, model, site,
                                   rng, seq));
    const auto t0 = Clock::now();
    for (const auto& p : rows) store.record_position(run, p);
    const double s = seconds_since(t0);
    std::printf("  %2d samples/position: %9.0f samples/s  %7.0f positions/s  %6.3f ms per durable commit\n",
                per_position, positions * per_position / s, positions / s, 1e3 * s / positions);
    if (per_position == 50) {
      // Ten positions per durable commit (each position still all-or-nothing): the CPU bound.
      const db::RunId run2 = store.begin_run(nr);
      const auto t1 = Clock::now();
      for (std::size_t i = 0; i < rows.size(); i += 10) {
        db::Transaction tx(store);
        for (std::size_t k = i; k < std::min(rows.size(), i + 10); ++k) store.record_position(run2, rows[k]);
        tx.commit();
      }
      const double s2 = seconds_since(t1);
      std::printf("  %2d samples/position, 10 positions per commit: %9.0f samples/s\n", per_position,
                  positions * per_position / s2);
    }
  }
}

/// Mean latency of write + fdatasync of 4 KiB on this file system (what each commit waits for).
double fsync_latency_ms(const fs::path& dir) {
  const fs::path file = dir / "fsync-probe";
  const int fd = ::open(file.c_str(), O_CREAT | O_WRONLY | O_TRUNC, 0644);
  if (fd < 0) return -1.0;
  char buf[4096] = {};
  const auto t0 = Clock::now();
  constexpr int kRounds = 50;
  for (int i = 0; i < kRounds; ++i) {
    if (::pwrite(fd, buf, sizeof buf, static_cast<off_t>(i) * 4096) < 0) break;
    ::fdatasync(fd);
  }
  const double ms = 1e3 * seconds_since(t0) / kRounds;
  ::close(fd);
  fs::remove(file);
  return ms;
}

void generate(const fs::path& file, int units, int samples_per_position) {
  fs::remove(file);
  fs::remove(file.string() + "-wal");
  fs::remove(file.string() + "-shm");
  auto store = db::RunStore::open(file);
  store.upsert_station({"bench", "generated"});
  const auto cal_schedule = calib::paper46_schedule();
  const auto ver_schedule = calib::level36_tilt30_schedule();
  calib::SiteField site;
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.001;
  bounds.accel_noise_sigma_mps2 = 0.005;
  std::mt19937_64 rng(20261213);
  const auto t0 = Clock::now();
  constexpr int kUnitsPerTransaction = 100;
  for (int u0 = 0; u0 < units; u0 += kUnitsPerTransaction) {
    db::Transaction tx(store);
    for (int u = u0; u < std::min(units, u0 + kUnitsPerTransaction); ++u) {
      char serial[32];
      std::snprintf(serial, sizeof serial, "GEN-%05d", u);
      store.upsert_unit({serial, "sim", "1.0"});
      db::NewRun nr;
      nr.unit_serial = serial;
      nr.station_id = "bench";
      nr.software_version = "bench";
      nr.config_text = "[calibration]\nmethod = \"automatic\"\n";
      nr.method = "automatic";
      nr.max_heading_error_deg = 0.5;
      const db::RunId run = store.begin_run(nr);
      const auto model = calib::random_error_model(rng, bounds);
      std::int64_t seq = 0;
      std::vector<db::Position> positions;
      for (std::size_t i = 0; i < cal_schedule.size(); ++i)
        positions.push_back(make_position(db::Phase::calibration, static_cast<int>(i), cal_schedule[i],
                                          samples_per_position, model, site, rng, seq));
      for (std::size_t i = 0; i < ver_schedule.size(); ++i)
        positions.push_back(make_position(db::Phase::verification, static_cast<int>(i), ver_schedule[i],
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
          (p.phase == db::Phase::calibration ? cal_samples : ver_samples).push_back(c);
        }
      const auto outcome = calib::calibrate(cal_samples, calib::Method::automatic);
      if (outcome.status == calib::FitStatus::ok) {
        const auto& cal = outcome.calibration;
        db::Calibration d;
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
        db::Certificate c;
        c.run_id = run;
        c.calibration_id = d.id;
        c.verdict = cert.pass ? db::Verdict::pass : db::Verdict::fail;
        c.limit_deg = 0.5;
        c.peak_error_deg = cert.errors.peak_abs_deg;
        c.rms_error_deg = cert.errors.rms_deg;
        c.mean_error_deg = cert.errors.mean_deg;
        c.samples_sha256 = db::RunStore::sha256_hex(db::RunStore::canonical_samples_text(positions));
        store.store_certificate(c);
      }
      store.set_run_state(run, db::RunState::completed);
    }
    tx.commit();
    if ((u0 / kUnitsPerTransaction) % 10 == 9)
      std::fprintf(stderr, "  generated %d units (%.0f s)\n", u0 + kUnitsPerTransaction, seconds_since(t0));
  }
  const double s = seconds_since(t0);
  const std::size_t samples = static_cast<std::size_t>(units) * (cal_schedule.size() + ver_schedule.size()) *
                              static_cast<std::size_t>(samples_per_position);
  std::printf("generated %d units, %zu samples (%zu positions x %d samples per unit) in %.1f s; file %.0f MB\n",
              units, samples, cal_schedule.size() + ver_schedule.size(), samples_per_position, s,
              static_cast<double>(fs::file_size(file)) / 1e6);
}

}  // namespace

int main(int argc, char** argv) {
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // figures survive an interrupted run
  fs::path dir = fs::temp_directory_path() / ("compass-db-bench-" + std::to_string(::getpid()));
  int units = 10000;
  int samples_per_position = 10;
  int insert_samples = 100000;
  bool keep = false;
  bool reuse = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "db_benchmark: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--dir") dir = next();
    else if (a == "--units") units = std::stoi(next());
    else if (a == "--samples-per-position") samples_per_position = std::stoi(next());
    else if (a == "--insert-samples") insert_samples = std::stoi(next());
    else if (a == "--keep") keep = true;
    else if (a == "--reuse") reuse = true;
    else {
      std::fprintf(stderr,
                   "usage: db_benchmark [--dir DIR] [--units N] [--samples-per-position K] [--insert-samples N] "
                   "[--keep] [--reuse]\n");
      return 2;
    }
  }
  try {
    fs::create_directories(dir);
    std::printf("directory %s\n", dir.c_str());
    std::printf("fdatasync latency on this file system: %.3f ms\n", fsync_latency_ms(dir));
    if (insert_samples > 0) bench_inserts(dir, insert_samples);
    if (units > 0) {
      const fs::path file = dir / "replay.db";
      if (!(reuse && fs::exists(file))) generate(file, units, samples_per_position);
      std::string db = file.string();
      std::vector<std::string> args = {"compass-rig", "replay", "--db", db};
      std::vector<char*> cargs;
      for (auto& s : args) cargs.push_back(s.data());
      const auto t0 = Clock::now();
      const int rc = compass::rig::run_cli(static_cast<int>(cargs.size()), cargs.data());
      const double s = seconds_since(t0);
      std::printf("replay of %d units: %.2f s, %.0f units/s (exit %d)\n", units, s, units / s, rc);
    }
    if (!keep) fs::remove_all(dir);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "db_benchmark: %s\n", e.what());
    return 1;
  }
  return 0;
}
