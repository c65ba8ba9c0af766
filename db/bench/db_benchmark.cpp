// Run store benchmark: durable sample inserts on a file database, and replay throughput over a
// generated store of many units.
//
//   db_benchmark [--dir DIR] [--units N] [--samples-per-position K] [--insert-samples N] [--keep]
//
// 1. Durable inserts (WAL, synchronous=FULL), N samples for each position size (10 to 100):
//    a. one transaction per position, the caller waiting for each (RunStore::record_position):
//       bound by one fdatasync per position;
//    b. group commit through a RecordWriter: one producer queueing positions ahead, and 1, 4
//       and 16 stations each waiting for its acknowledgement before its next position. Every
//       position is still all-or-nothing and acknowledged only once its commit is on disk.
//    Prints samples/s, commits/s, positions per commit and acknowledgement latency; every
//    figure is checked against the samples really on file.
// 2. Replay: generates N units (default 10,000), each a completed run with the paper46
//    calibration sweep and the level36+tilt30 verification sweep, K samples per position, raw
//    readings from calib's forward sensor model with a random error model per unit, and the
//    run's own calibration and certificate; then times `compass-rig replay --db FILE` (read
//    samples + calibrate + certify + write, every unit) and prints units/s.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include <fcntl.h>
#include <unistd.h>

#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/record_writer.hpp"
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

/// A store with one running run of one unit, fresh at `file`.
db::RunStore fresh_store(const fs::path& file, db::RunId& run, int runs = 1, std::vector<db::RunId>* all = nullptr) {
  fs::remove(file);
  fs::remove(file.string() + "-wal");
  fs::remove(file.string() + "-shm");
  auto store = db::RunStore::open(file);
  store.upsert_station({"bench", ""});
  for (int r = 0; r < runs; ++r) {
    const std::string serial = "BENCH-" + std::to_string(r);
    store.upsert_unit({serial, "sim", "1"});
    db::NewRun nr;
    nr.unit_serial = serial;
    nr.station_id = "bench";
    run = store.begin_run(nr);
    if (all) all->push_back(run);
  }
  return store;
}

/// Every run holds `positions` positions of `per_position` samples: the figures count only what
/// is really on file.
void check_stored(const db::RunStore& store, const std::vector<db::RunId>& runs, std::size_t samples) {
  std::size_t n = 0;
  for (db::RunId r : runs) n += store.sample_count(r);
  if (n != samples)
    throw std::runtime_error("the store holds " + std::to_string(n) + " samples, expected " + std::to_string(samples));
}

double percentile_ms(std::vector<double> v, double q) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  return v[static_cast<std::size_t>(q * static_cast<double>(v.size() - 1))];
}

void bench_inserts(const fs::path& dir, int total_samples) {
  std::printf("durable inserts (WAL, synchronous=FULL; a position counts once it is on disk), %d samples per row:\n",
              total_samples);
  calib::SiteField site;
  std::mt19937_64 rng(1);
  const auto model = calib::random_error_model(rng);
  const std::vector<int> sizes = {10, 20, 50, 100};
  std::vector<std::vector<db::Position>> rows_of(sizes.size());
  for (std::size_t z = 0; z < sizes.size(); ++z) {
    std::int64_t seq = 0;
    for (int i = 0; i < total_samples / sizes[z]; ++i)
      rows_of[z].push_back(make_position(db::Phase::calibration, i, {double(i % 360), 0.0, 0.0}, sizes[z], model, site,
                                         rng, seq));
  }

  std::printf("  one commit per position (RunStore::record_position; the caller waits for each):\n");
  for (std::size_t z = 0; z < sizes.size(); ++z) {
    const auto& rows = rows_of[z];
    db::RunId run = 0;
    auto store = fresh_store(dir / "inserts.db", run);
    const auto t0 = Clock::now();
    for (const auto& p : rows) store.record_position(run, p);
    const double s = seconds_since(t0);
    check_stored(store, {run}, rows.size() * static_cast<std::size_t>(sizes[z]));
    std::printf("    %3d samples/position: %9.0f samples/s  %6.0f commits/s  %6.3f ms per commit\n", sizes[z],
                static_cast<double>(rows.size()) * sizes[z] / s, static_cast<double>(rows.size()) / s,
                1e3 * s / static_cast<double>(rows.size()));
  }

  std::printf("  group commit (RecordWriter; a position is acknowledged once its commit is on disk):\n");
  std::printf("    one producer queueing ahead (bulk import, generated stores):\n");
  for (std::size_t z = 0; z < sizes.size(); ++z) {
    const auto& rows = rows_of[z];
    db::RunId run = 0;
    auto store = fresh_store(dir / "group.db", run);
    std::vector<double> ack_ms(rows.size());
    db::RecordWriter::Stats stats;
    const auto t0 = Clock::now();
    {
      db::RecordWriter writer(store);
      for (std::size_t i = 0; i < rows.size(); ++i) {
        const auto submitted = Clock::now();
        writer.submit(run, rows[i], [&ack_ms, i, submitted](std::exception_ptr e, db::PositionId) {
          if (e) std::rethrow_exception(e);
          ack_ms[i] = 1e3 * seconds_since(submitted);
        });
      }
      writer.flush();
      stats = writer.stats();
    }
    const double s = seconds_since(t0);
    check_stored(store, {run}, rows.size() * static_cast<std::size_t>(sizes[z]));
    std::printf("    %3d samples/position: %9.0f samples/s  %6.0f commits/s  %5.1f positions per commit  "
                "acknowledged after %.2f ms median, %.2f ms p99\n",
                sizes[z], static_cast<double>(rows.size()) * sizes[z] / s, static_cast<double>(stats.commits) / s,
                static_cast<double>(stats.positions) / static_cast<double>(std::max<std::uint64_t>(1, stats.commits)),
                percentile_ms(ack_ms, 0.5), percentile_ms(ack_ms, 0.99));
  }

  const std::size_t z10 = 0;  // stations record positions of 10 samples (the example config)
  std::printf("    stations in lockstep, %d samples/position (each waits for its acknowledgement before its next):\n",
              sizes[z10]);
  for (int stations : {1, 4, 16}) {
    const auto& rows = rows_of[z10];
    std::vector<db::RunId> runs;
    db::RunId last = 0;
    auto store = fresh_store(dir / "stations.db", last, stations, &runs);
    db::RecordWriter::Stats stats;
    const auto t0 = Clock::now();
    {
      db::RecordWriter writer(store);
      std::vector<std::thread> threads;
      const std::size_t per_station = rows.size() / static_cast<std::size_t>(stations);
      for (int k = 0; k < stations; ++k)
        threads.emplace_back([&, k] {
          for (std::size_t i = 0; i < per_station; ++i)
            writer.submit(runs[static_cast<std::size_t>(k)], rows[i]).get();
        });
      for (auto& t : threads) t.join();
      stats = writer.stats();
    }
    const double s = seconds_since(t0);
    check_stored(store, runs, stats.samples);
    std::printf("    %3d stations: %9.0f samples/s  %6.0f commits/s  %5.1f positions per commit\n", stations,
                static_cast<double>(stats.samples) / s, static_cast<double>(stats.commits) / s,
                static_cast<double>(stats.positions) / static_cast<double>(std::max<std::uint64_t>(1, stats.commits)));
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
