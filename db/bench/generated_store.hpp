// Generated run stores for the benchmarks: units recorded as a station would have recorded
// them, with raw readings from calib's forward sensor model, so that the store's figures
// (db_benchmark) and the replay's (rig/bench/replay_benchmark) rest on the same data.
#pragma once

#include <cstdint>
#include <filesystem>
#include <random>

#include "compass/calib/attitude.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"

namespace compass::db::bench {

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

}  // namespace compass::db::bench
