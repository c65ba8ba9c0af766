// Replay benchmark: `compass-rig replay` over a generated store of many units.
//
//   replay_benchmark [--dir DIR] [--units N] [--samples-per-position K] [--keep] [--reuse]
//
// Generates N units (default 10,000; db/bench/generated_store.hpp: paper46 calibration and
// level36+tilt30 verification sweeps, K = 10 samples per position, readings from calib's
// forward model with a random error model per unit, each run with its own calibration and
// certificate) into DIR/replay.db, or with --reuse takes the one already there (db_benchmark
// --keep leaves it), then times `compass-rig replay --db DIR/replay.db` (read samples +
// calibrate + certify + store + compare, every unit) through run_cli() and prints units/s.
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>
#include <vector>

#include <unistd.h>

#include <CLI/CLI.hpp>

#include "compass/rig/cli.hpp"
#include "generated_store.hpp"

int main(int argc, char** argv) {
  namespace fs = std::filesystem;
  std::setvbuf(stdout, nullptr, _IOLBF, 0);
  compass::db::bench::GeneratedStoreOptions o;
  CLI::App app{"replay_benchmark: compass-rig replay over a generated store"};
  compass::db::bench::add_generated_store_options(app, o, "compass-replay-bench");
  CLI11_PARSE(app, argc, argv);
  try {
    fs::create_directories(o.dir);
    const fs::path file = o.dir / "replay.db";
    std::printf("directory %s\n", o.dir.c_str());
    if (!(o.reuse && fs::exists(file))) compass::db::bench::generate_store(file, o.units, o.samples_per_position);
    std::string db = file.string();
    std::vector<std::string> args = {"compass-rig", "replay", "--db", db};
    std::vector<char*> cargs;
    for (auto& s : args) cargs.push_back(s.data());
    const auto t0 = std::chrono::steady_clock::now();
    const int rc = compass::rig::run_cli(static_cast<int>(cargs.size()), cargs.data());
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::printf("replay of %d units: %.2f s, %.0f units/s (exit %d)\n", o.units, s, o.units / s, rc);
    if (!o.keep && !o.reuse) fs::remove_all(o.dir);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "replay_benchmark: %s\n", e.what());
    return 1;
  }
  return 0;
}
