// Line store benchmark: many station stores synced into PostgreSQL, then the line view built.
//
//   line_store_benchmark --pg CONNINFO [--dir DIR] [--stations S] [--units U]
//                        [--samples-per-position K] [--jobs J] [--reuse] [--keep]
//
// Generates S station stores of U units each (default 100 x 100: paper46 + level36+tilt30, K =
// 10 samples per position, about 10.6 M samples; db/bench/generated_store.hpp) in DIR, or with
// --reuse takes those already there; then syncs them all into the line store at CONNINFO (an
// empty database) with J workers, each its own db::pg::Replicator over a share of the stores
// (J = 1: what `compass-rig sync --db ... --db ...` does; J > 1: stations syncing at once),
// and prints runs and samples per second. Then times `compass-rig report --pg CONNINFO` (the
// line view over every unit, through run_cli) and a second sync that finds nothing to copy.
// scripts/line-store-benchmark.sh starts a local PostgreSQL server for it.
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <unistd.h>

#include "compass/db/pg/line_store.hpp"
#include "compass/db/pg/replicator.hpp"
#include "compass/rig/cli.hpp"
#include "generated_store.hpp"

namespace {

using Clock = std::chrono::steady_clock;
double since(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

int run_cli_args(std::vector<std::string> args) {
  args.insert(args.begin(), "compass-rig");
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  return compass::rig::run_cli(static_cast<int>(argv.size()), argv.data());
}

double load_average() {
  double l = 0.0;
  if (std::FILE* f = std::fopen("/proc/loadavg", "r")) {
    if (std::fscanf(f, "%lf", &l) != 1) l = 0.0;
    std::fclose(f);
  }
  return l;
}

}  // namespace

int main(int argc, char** argv) {
  namespace fs = std::filesystem;
  namespace pg = compass::db::pg;
  std::setvbuf(stdout, nullptr, _IOLBF, 0);
  fs::path dir = fs::temp_directory_path() / ("compass-line-bench-" + std::to_string(::getpid()));
  std::string conninfo;
  int stations = 100, units = 100, samples_per_position = 10, jobs = 1;
  bool keep = false, reuse = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "line_store_benchmark: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--dir") dir = next();
    else if (a == "--pg") conninfo = next();
    else if (a == "--stations") stations = std::atoi(next().c_str());
    else if (a == "--units") units = std::atoi(next().c_str());
    else if (a == "--samples-per-position") samples_per_position = std::atoi(next().c_str());
    else if (a == "--jobs") jobs = std::max(1, std::atoi(next().c_str()));
    else if (a == "--keep") keep = true;
    else if (a == "--reuse") reuse = keep = true;
    else {
      std::fprintf(stderr,
                   "usage: line_store_benchmark --pg CONNINFO [--dir DIR] [--stations S] [--units U] "
                   "[--samples-per-position K] [--jobs J] [--reuse] [--keep]\n");
      return 2;
    }
  }
  if (conninfo.empty()) {
    std::fprintf(stderr, "line_store_benchmark: --pg CONNINFO is required (an empty database)\n");
    return 2;
  }
  fs::create_directories(dir);
  std::vector<fs::path> stores;
  const auto g0 = Clock::now();
  for (int s = 0; s < stations; ++s) {
    char name[32];
    std::snprintf(name, sizeof name, "st%03d", s + 1);
    stores.push_back(dir / (std::string(name) + ".db"));
    if (!(reuse && fs::exists(stores.back())))
      compass::db::bench::generate_store(stores.back(), units, samples_per_position, name, std::string("S") + name,
                                         1000 + static_cast<std::uint64_t>(s), true);
    if (s % 10 == 9) std::fprintf(stderr, "  %d stores ready (%.0f s)\n", s + 1, since(g0));
  }
  std::printf("%d station stores of %d units, %d samples per position: ready in %.1f s (load average %.2f)\n", stations,
              units, samples_per_position, since(g0), load_average());

  // Sync: J workers, store k to worker k mod J.
  std::atomic<std::size_t> runs{0}, samples{0};
  std::mutex error_mutex;
  std::string error;
  const double load_before = load_average();
  const auto t0 = Clock::now();
  std::vector<std::thread> workers;
  for (int j = 0; j < jobs; ++j)
    workers.emplace_back([&, j] {
      try {
        pg::Replicator replicator(conninfo);
        for (std::size_t k = static_cast<std::size_t>(j); k < stores.size(); k += static_cast<std::size_t>(jobs)) {
          const auto report = replicator.sync_once(stores[k]);
          runs += report.copied.size();
          samples += report.samples;
        }
      } catch (const std::exception& e) {
        std::lock_guard lock(error_mutex);
        error = e.what();
      }
    });
  for (auto& w : workers) w.join();
  const double sync_s = since(t0);
  if (!error.empty()) {
    std::fprintf(stderr, "line_store_benchmark: sync failed: %s\n", error.c_str());
    return 1;
  }
  std::printf("sync, %d worker(s): %zu runs, %zu samples in %.2f s: %.0f samples/s, %.0f runs/s (load average %.2f before, "
              "%.2f after)\n",
              jobs, runs.load(), samples.load(), sync_s, samples / sync_s, runs / sync_s, load_before, load_average());

  const auto t1 = Clock::now();
  std::size_t again = 0;
  {
    pg::Replicator replicator(conninfo);
    for (const auto& s : stores) again += replicator.sync_once(s).copied.size();
  }
  std::printf("a second sync of every store: %zu runs copied, %.2f s\n", again, since(t1));

  const fs::path html = dir / "line.html";
  const auto t2 = Clock::now();
  const int rc = run_cli_args({"report", "--pg", conninfo, "--output", html.string()});
  const double view_s = since(t2);
  if (rc != 0) {
    std::fprintf(stderr, "line_store_benchmark: report --pg failed (exit %d)\n", rc);
    return 1;
  }
  const auto line = pg::LineStore::connect(conninfo);
  const auto counts = line.counts();
  std::printf("line view (report --pg) of %lld units, %lld runs: %.2f s, %.1f MB of HTML (load average %.2f)\n",
              static_cast<long long>(counts.units), static_cast<long long>(counts.runs), view_s,
              static_cast<double>(fs::file_size(html)) / 1e6, load_average());
  std::printf("line store: %lld stores, %lld stations, %lld positions, %lld samples\n", static_cast<long long>(counts.stores),
              static_cast<long long>(counts.stations), static_cast<long long>(counts.positions),
              static_cast<long long>(counts.samples));
  if (!keep) fs::remove_all(dir);
  return 0;
}
