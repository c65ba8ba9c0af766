// Shared helpers of the run store tests: deterministic records and raw file access.
#pragma once

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <random>
#include <string>
#include <unistd.h>

#include "compass/db/run_store.hpp"

namespace compass::db::test {

/// Sample `ordinal` of position (phase, index) of a run: a pure function of its coordinates, so
/// a reader can check every stored value without keeping a copy.
inline Sample expected_sample(Phase phase, std::int32_t index, std::int64_t ordinal) {
  const double base = (phase == Phase::calibration ? 1000.0 : 2000.0) + index * 10.0;
  Sample s;
  s.sequence = index * 1000 + ordinal;
  s.device_time_ms = 1'000'000 + index * 5000 + ordinal * 10;
  s.host_monotonic_ns = 5'000'000'000 + ordinal * 10'000'000;
  s.mag_raw_uT = {base + ordinal / 3.0, -base / 7.0 + ordinal, std::sqrt(base + ordinal)};
  s.accel_raw_mps2 = {0.1 / (ordinal + 1), -9.80665 + index * 1e-3, 0.333333333333333 * ordinal};
  s.temperature_degC = 24.5 + ordinal * 0.01;
  if (ordinal % 3 != 0) s.unit_heading_deg = std::fmod(base + ordinal * 0.7, 360.0);
  return s;
}

inline Position expected_position(Phase phase, std::int32_t index, int samples) {
  Position p;
  p.phase = phase;
  p.index = index;
  p.commanded_heading_deg = std::fmod(6.0 + index * 36.0, 360.0);
  p.commanded_pitch_deg = phase == Phase::calibration ? -60.0 + (index % 5) * 30.0 : 0.0;
  p.commanded_roll_deg = 0.0;
  p.truth_heading_deg = p.commanded_heading_deg + 0.001 * (index % 7);
  p.truth_pitch_deg = p.commanded_pitch_deg - 0.0005 * (index % 3);
  p.truth_roll_deg = 0.0002 * index;
  p.settle_time_ms = 250.0 + index;
  for (int k = 0; k < samples; ++k) p.samples.push_back(expected_sample(phase, index, k));
  return p;
}

inline bool same_sample(const Sample& a, const Sample& b) {
  return a.sequence == b.sequence && a.device_time_ms == b.device_time_ms &&
         a.host_monotonic_ns == b.host_monotonic_ns && a.mag_raw_uT == b.mag_raw_uT &&
         a.accel_raw_mps2 == b.accel_raw_mps2 && a.temperature_degC == b.temperature_degC &&
         a.unit_heading_deg == b.unit_heading_deg && a.truth_deg == b.truth_deg;
}

inline std::string read_bytes(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

inline void write_bytes(const std::filesystem::path& p, const std::string& bytes) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

/// A fresh directory under the system temp dir, removed on destruction.
class TempDir {
 public:
  TempDir() {
    std::random_device rd;
    path_ = std::filesystem::temp_directory_path() /
            ("compass-db-test-" + std::to_string(::getpid()) + "-" + std::to_string(rd()));
    std::filesystem::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  const std::filesystem::path& path() const { return path_; }
  std::filesystem::path operator/(const std::string& name) const { return path_ / name; }

 private:
  std::filesystem::path path_;
};

/// Station "st1" and unit `serial` upserted, one running run begun.
inline RunId begin_test_run(RunStore& store, const std::string& serial = "U-0001") {
  store.upsert_station({"st1", "test station"});
  store.upsert_unit({serial, "CMPS-3", "1.2.0"});
  NewRun r;
  r.unit_serial = serial;
  r.station_id = "st1";
  r.software_version = "0.1.0";
  r.git_revision = "abc123";
  r.config_text = "[station]\nid = \"st1\"\n";
  r.north_offset_deg = 2.5;
  r.max_heading_error_deg = 0.5;
  return store.begin_run(r);
}

}  // namespace compass::db::test
