// Run store benchmark: durable sample inserts on a file database, and reading and hashing a
// generated store of many units.
//
//   db_benchmark [--dir DIR] [--units N] [--samples-per-position K] [--insert-samples N] [--keep] [--reuse]
//
// 1. Durable inserts (WAL, synchronous=FULL), N samples for each position size (10 to 100):
//    a. one transaction per position, the caller waiting for each (RunStore::record_position):
//       bound by one fdatasync per position;
//    b. group commit through a RecordWriter: one producer queueing positions ahead, and 1, 4
//       and 16 stations each waiting for its acknowledgement before its next position. Every
//       position is still all-or-nothing and acknowledged only once its commit is on disk.
//    Prints samples/s, commits/s, positions per commit and acknowledgement latency; every
//    figure is checked against the samples really on file.
// 2. Generates N units (default 10,000; generated_store.hpp: paper46 + level36+tilt30, K
//    samples per position, readings from calib's forward model, each run with its own
//    calibration and certificate), then times what a verification of every certificate
//    costs on the store's side: the samples hash of each run, streamed (RunStore::
//    samples_sha256) and through positions() + canonical_samples_text() for comparison, each
//    run's certificate read and compared, and SQLite's integrity_check over the file. Prints
//    samples/s, MB/s of canonical bytes and certificates/s. (`compass-rig replay` over the same
//    store is timed by rig/bench/replay_benchmark, which can reuse it: --keep here, --reuse
//    there.)
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <random>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include <fcntl.h>
#include <unistd.h>

#include <CLI/CLI.hpp>

#include "compass/calib/sensor_model.hpp"
#include "compass/db/record_writer.hpp"
#include "compass/db/run_store.hpp"
#include "generated_store.hpp"

namespace {

namespace fs = std::filesystem;
using namespace compass;
using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

using db::bench::make_position;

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

/// What verifying every certificate of the store costs on the store's side.
void bench_hashing(const fs::path& file) {
  const auto store = db::RunStore::open_read_only(file);
  const auto runs = store.runs();
  std::size_t samples = 0;
  for (const auto& r : runs) samples += store.sample_count(r.id);
  const double canonical_mb = static_cast<double>(samples) * 122.0 / 1e6;
  std::printf("samples hashing over %zu runs, %zu samples (%.0f MB of canonical records; best of 3):\n", runs.size(), samples,
              canonical_mb);

  // Best of three interleaved rounds: the machine is shared, and the figure is what the code costs.
  std::vector<std::string> streamed(runs.size());
  double best_streamed = 1e300, best_positions = 1e300;
  std::size_t differ = 0;
  for (int round = 0; round < 3; ++round) {
    auto t0 = Clock::now();
    for (std::size_t k = 0; k < runs.size(); ++k) streamed[k] = store.samples_sha256(runs[k].id);
    best_streamed = std::min(best_streamed, seconds_since(t0));
    t0 = Clock::now();
    differ = 0;
    for (std::size_t k = 0; k < runs.size(); ++k)
      differ += db::RunStore::sha256_hex(db::RunStore::canonical_samples_text(store.positions(runs[k].id))) != streamed[k];
    best_positions = std::min(best_positions, seconds_since(t0));
  }
  std::printf("  streamed (samples_sha256):              %6.2f s  %10.0f samples/s  %6.0f MB/s  %7.0f runs/s\n",
              best_streamed, static_cast<double>(samples) / best_streamed, canonical_mb / best_streamed,
              static_cast<double>(runs.size()) / best_streamed);
  std::printf("  positions() + canonical_samples_text(): %6.2f s  %10.0f samples/s  %6.0f MB/s  (%zu digests differ)\n",
              best_positions, static_cast<double>(samples) / best_positions, canonical_mb / best_positions, differ);
  if (differ != 0) throw std::runtime_error("the streamed digests differ from the canonical text's");

  auto t0 = Clock::now();
  std::size_t certificates = 0, ok = 0;
  for (const auto& r : runs) {
    const auto own = store.run_certificate(r.id);
    const auto all = store.certificates(r.id);
    if (all.empty()) continue;
    const std::string now = store.samples_sha256(r.id);
    for (const auto& c : all) {
      ++certificates;
      ok += c.samples_sha256 == now && own && own->samples_sha256 == now;
    }
  }
  const double s = seconds_since(t0);
  std::printf("  every certificate against its samples:  %6.2f s  for %zu certificates (%.0f/s), %zu match\n", s,
              certificates, static_cast<double>(certificates) / s, ok);

  t0 = Clock::now();
  const std::string integrity = store.integrity_check();
  std::printf("  integrity_check of the file (%.0f MB): %6.2f s, %s\n",
              static_cast<double>(fs::file_size(file)) / 1e6, seconds_since(t0), integrity.c_str());
}

}  // namespace

int main(int argc, char** argv) {
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // figures survive an interrupted run
  db::bench::GeneratedStoreOptions o;
  int insert_samples = 100000;
  CLI::App app{"db_benchmark: the store's insert, hashing and integrity figures"};
  db::bench::add_generated_store_options(app, o, "compass-db-bench");
  app.add_option("--insert-samples", insert_samples, "samples inserted one position at a time")
      ->capture_default_str()
      ->check(CLI::Range(0, 1000000000));
  CLI11_PARSE(app, argc, argv);
  try {
    fs::create_directories(o.dir);
    std::printf("directory %s\n", o.dir.c_str());
    std::printf("fdatasync latency on this file system: %.3f ms\n", fsync_latency_ms(o.dir));
    if (insert_samples > 0) bench_inserts(o.dir, insert_samples);
    if (o.units > 0) {
      const fs::path file = o.dir / "replay.db";
      if (!(o.reuse && fs::exists(file))) db::bench::generate_store(file, o.units, o.samples_per_position);
      bench_hashing(file);
    }
    if (!o.keep && !o.reuse) fs::remove_all(o.dir);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "db_benchmark: %s\n", e.what());
    return 1;
  }
  return 0;
}
