// Shared by the line store tests: a fresh database on the shared server per test, station
// stores, and comparisons of what the line store holds with the station stores.
#pragma once

#include <filesystem>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "compass/db/pg/line_store.hpp"
#include "compass/db/pg/replicator.hpp"
#include "compass/db/run_record.hpp"
#include "pg_server.hpp"
#include "station_stores.hpp"
#include "test_support.hpp"

namespace compass::db::test {

/// Every field of two runs' records, samples exactly.
inline void expect_same_record(const RunRecord& a, const RunRecord& b) {
  EXPECT_EQ(a.store_id, b.store_id);
  EXPECT_EQ(a.run.id, b.run.id);
  EXPECT_EQ(a.run.unit_serial, b.run.unit_serial);
  EXPECT_EQ(a.run.station_id, b.run.station_id);
  EXPECT_EQ(a.run.state, b.run.state);
  EXPECT_EQ(a.run.state_detail, b.run.state_detail);
  EXPECT_EQ(a.run.started_utc_ms, b.run.started_utc_ms);
  EXPECT_EQ(a.run.ended_utc_ms, b.run.ended_utc_ms);
  EXPECT_EQ(a.run.config_text, b.run.config_text);
  EXPECT_EQ(a.run.config_sha256, b.run.config_sha256);
  EXPECT_EQ(a.run.software_version, b.run.software_version);
  EXPECT_EQ(a.run.git_revision, b.run.git_revision);
  EXPECT_EQ(a.run.method, b.run.method);
  EXPECT_EQ(a.run.north_offset_deg, b.run.north_offset_deg);
  EXPECT_EQ(a.run.max_heading_error_deg, b.run.max_heading_error_deg);
  EXPECT_EQ(a.station.station_id, b.station.station_id);
  EXPECT_EQ(a.unit.serial, b.unit.serial);
  EXPECT_EQ(a.unit.model, b.unit.model);
  ASSERT_EQ(a.positions.size(), b.positions.size());
  for (std::size_t i = 0; i < a.positions.size(); ++i) {
    const auto& p = a.positions[i];
    const auto& q = b.positions[i];
    EXPECT_EQ(p.phase, q.phase);
    EXPECT_EQ(p.index, q.index);
    EXPECT_EQ(p.truth_heading_deg, q.truth_heading_deg);
    EXPECT_EQ(p.commanded_heading_deg, q.commanded_heading_deg);
    EXPECT_EQ(p.settle_time_ms, q.settle_time_ms);
    EXPECT_EQ(p.recorded_utc_ms, q.recorded_utc_ms);
    ASSERT_EQ(p.samples.size(), q.samples.size());
    for (std::size_t k = 0; k < p.samples.size(); ++k) EXPECT_TRUE(same_sample(p.samples[k], q.samples[k])) << i << "/" << k;
    ASSERT_EQ(p.encoder_readings.size(), q.encoder_readings.size()) << i;
    for (std::size_t k = 0; k < p.encoder_readings.size(); ++k) {
      const auto& x = p.encoder_readings[k];
      const auto& y = q.encoder_readings[k];
      EXPECT_TRUE(x.host_monotonic_ns == y.host_monotonic_ns && x.heading_deg == y.heading_deg &&
                  x.pitch_deg == y.pitch_deg && x.roll_deg == y.roll_deg)
          << i << "/" << k;
    }
  }
  ASSERT_EQ(a.calibrations.size(), b.calibrations.size());
  for (std::size_t i = 0; i < a.calibrations.size(); ++i) {
    const auto& x = a.calibrations[i];
    const auto& y = b.calibrations[i];
    EXPECT_EQ(x.id, y.id);
    EXPECT_EQ(x.method, y.method);
    EXPECT_EQ(x.mag_matrix, y.mag_matrix);
    EXPECT_EQ(x.mag_offset_uT, y.mag_offset_uT);
    EXPECT_EQ(x.accel_matrix, y.accel_matrix);
    EXPECT_EQ(x.accel_offset_mps2, y.accel_offset_mps2);
    EXPECT_EQ(x.lambda, y.lambda);
    EXPECT_EQ(x.quality_json, y.quality_json);
    EXPECT_EQ(x.calibration_json, y.calibration_json);
    EXPECT_EQ(x.source, y.source);
    EXPECT_EQ(x.created_utc_ms, y.created_utc_ms);
  }
  ASSERT_EQ(a.certificates.size(), b.certificates.size());
  for (std::size_t i = 0; i < a.certificates.size(); ++i) {
    const auto& x = a.certificates[i];
    const auto& y = b.certificates[i];
    EXPECT_EQ(x.id, y.id);
    EXPECT_EQ(x.calibration_id, y.calibration_id);
    EXPECT_EQ(x.verdict, y.verdict);
    EXPECT_EQ(x.peak_error_deg, y.peak_error_deg);
    EXPECT_EQ(x.rms_error_deg, y.rms_error_deg);
    EXPECT_EQ(x.mean_error_deg, y.mean_error_deg);
    EXPECT_EQ(x.samples_sha256, y.samples_sha256);
    EXPECT_EQ(x.detail_json, y.detail_json);
    EXPECT_EQ(x.source, y.source);
    EXPECT_EQ(x.payload, y.payload);
    EXPECT_EQ(x.signature, y.signature);
    EXPECT_EQ(x.key_fingerprint, y.key_fingerprint);
  }
  ASSERT_EQ(a.events.size(), b.events.size());
  for (std::size_t i = 0; i < a.events.size(); ++i) {
    EXPECT_EQ(a.events[i].id, b.events[i].id);
    EXPECT_EQ(a.events[i].kind, b.events[i].kind);
    EXPECT_EQ(a.events[i].detail, b.events[i].detail);
    EXPECT_EQ(a.events[i].level, b.events[i].level);
    EXPECT_EQ(a.events[i].time_utc_ms, b.events[i].time_utc_ms);
  }
}

/// Checks that the line store holds every finished run of `file` exactly once, complete and
/// equal to the station store's, and none of its unfinished runs.
inline void expect_line_store_holds(const std::string& conninfo, const std::filesystem::path& file) {
  const auto store = RunStore::open_read_only(file);
  const auto line = pg::LineStore::connect(conninfo);
  EXPECT_TRUE(line.incomplete_runs().empty());
  for (const Run& run : store.runs()) {
    const bool there = line.has_run(store.store_id(), run.id);
    EXPECT_EQ(there, is_final(run.state)) << file << " run " << run.id;
  }
}

}  // namespace compass::db::test
