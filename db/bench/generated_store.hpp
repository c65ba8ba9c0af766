// Generated run stores for the benchmarks: units recorded as a station would have recorded
// them, with raw readings from calib's forward sensor model, so that the store's figures
// (db_benchmark) and the replay's (rig/bench/replay_benchmark) rest on the same data.
#pragma once

#include <cstdint>
#include <filesystem>
#include <random>
#include <string>

#include "compass/calib/attitude.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"

namespace CLI {
class App;
}

namespace compass::db::bench {

/// What every benchmark over a generated store is asked on its command line.
struct GeneratedStoreOptions {
  std::filesystem::path dir;     ///< where the store goes; default a fresh directory under the temp dir
  int units = 10000;             ///< units in the generated store
  int samples_per_position = 10;
  bool keep = false;             ///< leave the directory for a later --reuse
  bool reuse = false;            ///< take the store already in --dir instead of generating one
};

/// Adds --dir, --units, --samples-per-position, --keep and --reuse to `app`; `dir` defaults to
/// "<temp>/<default_dir_stem>-<pid>".
void add_generated_store_options(CLI::App& app, GeneratedStoreOptions& options, const std::string& default_dir_stem);

/// One position of `samples` readings at `truth`, from `model` (sequence numbers continue from
/// `sequence`).
Position make_position(Phase phase, int index, const calib::Attitude& truth, int samples,
                       const calib::SensorErrorModel& model, const calib::SiteField& site, std::mt19937_64& rng,
                       std::int64_t& sequence);

/// A fresh store at `file` of `units` completed runs, one unit each: the paper46 calibration
/// sweep and the level36+tilt30 verification sweep with `samples_per_position` readings per
/// position, a random error model per unit, and the run's own calibration and certificate,
/// signed with `key` as a station signs it (certificate_payload.hpp) when one is given.
/// Prints what it generated and how long it took.
void generate_store(const std::filesystem::path& file, int units, int samples_per_position,
                    const SigningKey* key = nullptr);

/// The same for a named station: units "SERIAL_PREFIX-00000", ..., error models drawn from `seed`,
/// certificates signed with `key` when one is given. With `quiet`, prints nothing.
void generate_store(const std::filesystem::path& file, int units, int samples_per_position, const std::string& station_id,
                    const std::string& serial_prefix, std::uint64_t seed, bool quiet = false,
                    const SigningKey* key = nullptr);

}  // namespace compass::db::bench
