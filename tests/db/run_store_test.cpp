// Run store behaviour on :memory: and small files: schema, transactions, position atomicity and
// uniqueness, run states and resume points, evidence immutability, the samples SHA-256.
#include <sqlite3.h>

#include <cmath>
#include <functional>
#include <stdexcept>

#include <gtest/gtest.h>

#include "compass/db/run_store.hpp"
#include "raw_sqlite.hpp"
#include "schema.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

using test::begin_test_run;
using test::expected_position;
using test::raw_exec;
using test::TempDir;

std::int64_t raw_int(const std::filesystem::path& file, const std::string& sql) {
  sqlite3* db = nullptr;
  EXPECT_EQ(sqlite3_open_v2(file.c_str(), &db, SQLITE_OPEN_READONLY, nullptr), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  EXPECT_EQ(sqlite3_prepare_v2(db, sql.c_str(), -1, &st, nullptr), SQLITE_OK) << sqlite3_errmsg(db);
  std::int64_t v = -1;
  if (sqlite3_step(st) == SQLITE_ROW) v = sqlite3_column_int64(st, 0);
  sqlite3_finalize(st);
  sqlite3_close(db);
  return v;
}

template <typename F>
DbErrorKind error_kind_of(F&& f) {
  try {
    f();
  } catch (const DbError& e) {
    return e.kind();
  }
  ADD_FAILURE() << "no DbError thrown";
  return DbErrorKind::sqlite;
}

// ------------------------------------------------------------------ schema

TEST(RunStoreSchema, NewFileGetsCurrentSchemaApplicationIdAndWal) {
  TempDir dir;
  const auto file = dir / "new.db";
  {
    auto store = RunStore::open(file);
    EXPECT_EQ(store.schema_version(), kSchemaVersion);
    begin_test_run(store);
  }
  EXPECT_EQ(raw_int(file, "PRAGMA user_version"), kSchemaVersion);
  EXPECT_EQ(raw_int(file, "PRAGMA application_id"), kApplicationId);
  EXPECT_EQ(raw_int(file, "SELECT count(*) FROM runs"), 1);
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(file.c_str(), &db), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  ASSERT_EQ(sqlite3_prepare_v2(db, "PRAGMA journal_mode", -1, &st, nullptr), SQLITE_OK);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  EXPECT_STREQ(reinterpret_cast<const char*>(sqlite3_column_text(st, 0)), "wal");
  sqlite3_finalize(st);
  sqlite3_close(db);
  // No temporary creation file is left behind.
  int files = 0;
  for (const auto& e : std::filesystem::directory_iterator(dir.path()))
    files += e.path().filename().string().find(".creating-") != std::string::npos;
  EXPECT_EQ(files, 0);
}

TEST(RunStoreSchema, EmptyFileIsCreated) {
  TempDir dir;
  const auto file = dir / "empty.db";
  test::write_bytes(file, "");
  auto store = RunStore::open(file);
  EXPECT_EQ(store.schema_version(), kSchemaVersion);
  EXPECT_EQ(raw_int(file, "PRAGMA application_id"), kApplicationId);
}

TEST(RunStoreSchema, MigratesFromVersionZero) {
  TempDir dir;
  const auto file = dir / "v0.db";
  // A version-0 store: our application_id, user_version 0, no tables yet.
  raw_exec(file, "PRAGMA application_id = " + std::to_string(kApplicationId) +
                     "; CREATE TABLE t(x); DROP TABLE t;");
  ASSERT_EQ(raw_int(file, "PRAGMA user_version"), 0);
  {
    auto store = RunStore::open(file);
    EXPECT_EQ(store.schema_version(), kSchemaVersion);
    const RunId run = begin_test_run(store);
    store.record_position(run, expected_position(Phase::calibration, 0, 5));
  }
  EXPECT_EQ(raw_int(file, "PRAGMA user_version"), kSchemaVersion);
  EXPECT_EQ(raw_int(file, "SELECT count(*) FROM samples"), 5);
}

TEST(RunStoreSchema, BlankSqliteDatabaseIsAdopted) {
  TempDir dir;
  const auto file = dir / "blank.db";
  raw_exec(file, "CREATE TABLE t(x); DROP TABLE t;");  // valid SQLite file, no app id, no tables
  auto store = RunStore::open(file);
  EXPECT_EQ(store.schema_version(), kSchemaVersion);
  EXPECT_EQ(raw_int(file, "PRAGMA application_id"), kApplicationId);
}

TEST(RunStoreSchema, DataSurvivesReopen) {
  TempDir dir;
  const auto file = dir / "reopen.db";
  RunId run = 0;
  {
    auto store = RunStore::open(file);
    run = begin_test_run(store);
    store.record_position(run, expected_position(Phase::calibration, 3, 12));
  }
  auto store = RunStore::open(file, RunStore::Mode::read_only);
  const auto positions = store.positions(run);
  ASSERT_EQ(positions.size(), 1u);
  EXPECT_EQ(positions[0].index, 3);
  EXPECT_EQ(positions[0].samples.size(), 12u);
  EXPECT_EQ(error_kind_of([&] { store.upsert_unit({"X", "", ""}); }), DbErrorKind::read_only);
}

TEST(RunStoreSchema, ReadOnlyOpenOfMissingFileFailsWithoutCreatingIt) {
  TempDir dir;
  const auto file = dir / "missing.db";
  EXPECT_EQ(error_kind_of([&] { RunStore::open(file, RunStore::Mode::read_only); }), DbErrorKind::not_found);
  EXPECT_FALSE(std::filesystem::exists(file));
}

// ------------------------------------------------------------------ transactions

TEST(RunStoreTransaction, RollsBackOnException) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  try {
    Transaction tx(store);
    store.upsert_unit({"U-ROLLBACK", "m", "f"});
    store.record_position(run, expected_position(Phase::calibration, 0, 10));
    throw std::runtime_error("operator pressed stop");
  } catch (const std::runtime_error&) {
  }
  EXPECT_FALSE(store.unit("U-ROLLBACK"));
  EXPECT_TRUE(store.positions(run).empty());
  EXPECT_EQ(store.sample_count(run), 0u);
}

TEST(RunStoreTransaction, CommitKeepsEverythingAndNestedScopesRollBackAlone) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  {
    Transaction outer(store);
    store.record_position(run, expected_position(Phase::calibration, 0, 4));
    {
      Transaction inner(store);
      store.record_position(run, expected_position(Phase::calibration, 1, 4));
      // inner not committed: only position 1 goes
    }
    store.record_position(run, expected_position(Phase::calibration, 2, 4));
    outer.commit();
  }
  const auto rp = store.resume_point(run);
  EXPECT_EQ(rp.calibration_indices, (std::vector<std::int32_t>{0, 2}));
  EXPECT_EQ(store.sample_count(run), 8u);
}

TEST(RunStoreTransaction, CommittingTwiceIsAnError) {
  auto store = RunStore::open_memory();
  Transaction tx(store);
  tx.commit();
  EXPECT_EQ(error_kind_of([&] { tx.commit(); }), DbErrorKind::invalid_state);
}

// ------------------------------------------------------------------ positions

TEST(RunStorePositions, RoundTripIsLossless) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(-1e3, 1e3);
  Position p = expected_position(Phase::verification, 17, 30);
  for (auto& s : p.samples) {
    for (auto& v : s.mag_raw_uT) v = u(rng);
    for (auto& v : s.accel_raw_mps2) v = u(rng) * 1e-3;
    s.temperature_degC = u(rng);
  }
  p.samples[4].unit_heading_deg.reset();
  p.samples[5].host_monotonic_ns = 9'000'000'000'000'000'000;
  const PositionId id = store.record_position(run, p);
  const auto back = store.positions(run);
  ASSERT_EQ(back.size(), 1u);
  EXPECT_EQ(back[0].id, id);
  EXPECT_EQ(back[0].phase, Phase::verification);
  EXPECT_EQ(back[0].truth_heading_deg, p.truth_heading_deg);
  EXPECT_EQ(back[0].truth_pitch_deg, p.truth_pitch_deg);
  EXPECT_EQ(back[0].settle_time_ms, p.settle_time_ms);
  ASSERT_EQ(back[0].samples.size(), p.samples.size());
  for (std::size_t k = 0; k < p.samples.size(); ++k)
    EXPECT_TRUE(test::same_sample(back[0].samples[k], p.samples[k])) << "sample " << k;
}

TEST(RunStorePositions, ReadsBackInPhaseThenIndexOrder) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  store.record_position(run, expected_position(Phase::verification, 1, 2));
  store.record_position(run, expected_position(Phase::calibration, 5, 2));
  store.record_position(run, expected_position(Phase::verification, 0, 2));
  store.record_position(run, expected_position(Phase::calibration, 2, 2));
  const auto all = store.positions(run);
  ASSERT_EQ(all.size(), 4u);
  EXPECT_EQ(all[0].phase, Phase::calibration);
  EXPECT_EQ(all[0].index, 2);
  EXPECT_EQ(all[1].index, 5);
  EXPECT_EQ(all[2].phase, Phase::verification);
  EXPECT_EQ(all[2].index, 0);
  const auto cal = store.positions(run, Phase::calibration);
  ASSERT_EQ(cal.size(), 2u);
  EXPECT_EQ(store.positions(run, Phase::verification).size(), 2u);
}

TEST(RunStorePositions, FailingSampleLeavesNoTraceOfThePosition) {
  TempDir dir;
  const auto file = dir / "atomic.db";
  RunId run = 0;
  {
    auto store = RunStore::open(file);
    run = begin_test_run(store);
  }
  // Make the 8th sample insert fail inside the position's transaction.
  raw_exec(file, "CREATE TRIGGER injected_failure BEFORE INSERT ON samples WHEN NEW.ordinal = 7 "
                 "BEGIN SELECT RAISE(ABORT, 'injected failure'); END;");
  auto store = RunStore::open(file);
  EXPECT_THROW(store.record_position(run, expected_position(Phase::calibration, 0, 10)), DbError);
  EXPECT_TRUE(store.positions(run).empty());
  EXPECT_EQ(store.sample_count(run), 0u);
  // A position short enough not to hit the trigger is stored whole.
  store.record_position(run, expected_position(Phase::calibration, 0, 7));
  EXPECT_EQ(store.sample_count(run), 7u);
}

TEST(RunStorePositions, NonFiniteValueIsRefusedAndNothingStored) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  auto p = expected_position(Phase::calibration, 0, 10);
  p.samples[9].mag_raw_uT[1] = std::nan("");
  EXPECT_EQ(error_kind_of([&] { store.record_position(run, p); }), DbErrorKind::invalid_argument);
  EXPECT_TRUE(store.positions(run).empty());
}

TEST(RunStorePositions, SamePhaseAndIndexIsNeverStoredTwice) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  store.record_position(run, expected_position(Phase::calibration, 4, 10));
  EXPECT_EQ(error_kind_of([&] { store.record_position(run, expected_position(Phase::calibration, 4, 3)); }),
            DbErrorKind::duplicate_position);
  // Same index in the other phase, and in another run, are distinct positions.
  store.record_position(run, expected_position(Phase::verification, 4, 2));
  const RunId other = begin_test_run(store);
  store.record_position(other, expected_position(Phase::calibration, 4, 1));
  const auto cal = store.positions(run, Phase::calibration);
  ASSERT_EQ(cal.size(), 1u);
  EXPECT_EQ(cal[0].samples.size(), 10u);
  EXPECT_EQ(store.sample_count(run), 12u);
}

TEST(RunStorePositions, RecordingIntoAFinishedOrUnknownRunIsRefused) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  store.set_run_state(run, RunState::completed);
  EXPECT_EQ(error_kind_of([&] { store.record_position(run, expected_position(Phase::calibration, 0, 1)); }),
            DbErrorKind::invalid_state);
  EXPECT_EQ(error_kind_of([&] { store.record_position(run + 100, expected_position(Phase::calibration, 0, 1)); }),
            DbErrorKind::not_found);
}

TEST(RunStorePositions, RecordedEvidenceCannotBeUpdatedOrDeleted) {
  TempDir dir;
  const auto file = dir / "immutable.db";
  {
    auto store = RunStore::open(file);
    const RunId run = begin_test_run(store);
    store.record_position(run, expected_position(Phase::calibration, 0, 3));
  }
  for (const char* sql : {"UPDATE samples SET mag_x_uT = 0", "DELETE FROM samples",
                          "UPDATE positions SET truth_heading_deg = 0", "DELETE FROM positions"}) {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(file.c_str(), &db), SQLITE_OK);
    EXPECT_NE(sqlite3_exec(db, sql, nullptr, nullptr, nullptr), SQLITE_OK) << sql;
    sqlite3_close(db);
  }
  EXPECT_EQ(raw_int(file, "SELECT count(*) FROM samples"), 3);
}

// ------------------------------------------------------------------ runs, units, resume

TEST(RunStoreRuns, RunRecordKeepsConfigHashAndProvenance) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  const auto r = store.run(run);
  ASSERT_TRUE(r);
  EXPECT_EQ(r->unit_serial, "U-0001");
  EXPECT_EQ(r->station_id, "st1");
  EXPECT_EQ(r->state, RunState::running);
  EXPECT_EQ(r->git_revision, "abc123");
  EXPECT_EQ(r->config_sha256, RunStore::sha256_hex(r->config_text));
  EXPECT_EQ(r->north_offset_deg, 2.5);
  EXPECT_EQ(r->max_heading_error_deg, 0.5);
  EXPECT_FALSE(r->ended_utc_ms);
  EXPECT_GT(r->started_utc_ms, 1'600'000'000'000);
}

TEST(RunStoreRuns, BeginRunNeedsKnownUnitAndStation) {
  auto store = RunStore::open_memory();
  store.upsert_station({"st1", ""});
  NewRun r;
  r.unit_serial = "NOPE";
  r.station_id = "st1";
  EXPECT_EQ(error_kind_of([&] { store.begin_run(r); }), DbErrorKind::not_found);
}

TEST(RunStoreRuns, UpsertUnitUpdatesFirmwareButKeepsIdentity) {
  auto store = RunStore::open_memory();
  store.upsert_unit({"U-7", "CMPS-3", "1.0"});
  store.upsert_unit({"U-7", "", "1.1"});
  store.upsert_unit({"U-1", "CMPS-2", "0.9"});
  const auto units = store.units();
  ASSERT_EQ(units.size(), 2u);
  EXPECT_EQ(units[0].serial, "U-1");
  EXPECT_EQ(units[1].model, "CMPS-3");
  EXPECT_EQ(units[1].firmware, "1.1");
}

TEST(RunStoreRuns, FinalStatesNeverChangeAndInterruptedRunsResume) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  store.set_run_state(run, RunState::interrupted, "power cut");
  store.set_run_state(run, RunState::running);
  store.set_run_state(run, RunState::failed, "encoder lost");
  const auto r = store.run(run);
  EXPECT_EQ(r->state, RunState::failed);
  EXPECT_EQ(r->state_detail, "encoder lost");
  EXPECT_TRUE(r->ended_utc_ms);
  for (RunState s : {RunState::running, RunState::completed, RunState::interrupted})
    EXPECT_EQ(error_kind_of([&] { store.set_run_state(run, s); }), DbErrorKind::invalid_state);
}

TEST(RunStoreRuns, FindsUnfinishedRunAndItsLastCommittedPositions) {
  auto store = RunStore::open_memory();
  const RunId done = begin_test_run(store);
  store.set_run_state(done, RunState::completed);
  EXPECT_FALSE(store.find_unfinished_run("U-0001"));
  const RunId run = begin_test_run(store);
  for (int i : {0, 1, 2, 4}) store.record_position(run, expected_position(Phase::calibration, i, 2));
  store.record_position(run, expected_position(Phase::verification, 0, 2));
  EXPECT_EQ(store.mark_running_interrupted("U-0001"), 1);
  const auto unfinished = store.find_unfinished_run("U-0001");
  ASSERT_TRUE(unfinished);
  EXPECT_EQ(unfinished->id, run);
  EXPECT_EQ(unfinished->state, RunState::interrupted);
  const auto rp = store.resume_point(run);
  EXPECT_EQ(rp.last_calibration_index, 4);
  EXPECT_EQ(rp.last_verification_index, 0);
  EXPECT_EQ(rp.calibration_indices, (std::vector<std::int32_t>{0, 1, 2, 4}));
  EXPECT_FALSE(store.find_unfinished_run("OTHER"));
  EXPECT_EQ(store.latest_run("U-0001", RunState::completed)->id, done);
  EXPECT_EQ(store.latest_run("U-0001")->id, run);
  EXPECT_EQ(store.runs("U-0001").size(), 2u);
}

TEST(RunStoreRuns, EventsCalibrationsAndCertificatesRoundTrip) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  store.record_event({0, run, 0, EventLevel::warning, "retry", "modbus timeout, attempt 2"});
  store.record_event({0, std::nullopt, 0, EventLevel::info, "operator", "shift start"});
  EXPECT_EQ(error_kind_of([&] { store.record_event({0, run + 9, 0, EventLevel::info, "x", ""}); }),
            DbErrorKind::not_found);
  EXPECT_EQ(store.events().size(), 2u);
  ASSERT_EQ(store.events(run).size(), 1u);
  EXPECT_EQ(store.events(run)[0].kind, "retry");

  Calibration c;
  c.run_id = run;
  c.method = "cia";
  c.mag_matrix = {1.01, 0.02, -0.003, 0.0, 0.99, 0.01, 0.0, 0.0, 1.0 / 3.0};
  c.mag_offset_uT = {12.5, -3.25, 7.125};
  c.accel_offset_mps2 = {0.01, -0.02, 0.03};
  c.lambda = 1e-3;
  c.quality_json = R"({"mag_residual_rms":0.001})";
  c.calibration_json = R"({"method":"cia"})";
  const CalibrationId cal = store.store_calibration(c);
  const auto back = store.calibration(cal);
  ASSERT_TRUE(back);
  EXPECT_EQ(back->mag_matrix, c.mag_matrix);
  EXPECT_EQ(back->mag_offset_uT, c.mag_offset_uT);
  EXPECT_EQ(back->accel_offset_mps2, c.accel_offset_mps2);
  EXPECT_EQ(back->lambda, c.lambda);
  EXPECT_EQ(back->quality_json, c.quality_json);
  EXPECT_EQ(back->source, Source::run);

  Certificate cert;
  cert.run_id = run;
  cert.calibration_id = cal;
  cert.verdict = Verdict::pass;
  cert.limit_deg = 0.5;
  cert.peak_error_deg = 0.21;
  cert.rms_error_deg = 0.1;
  cert.mean_error_deg = -0.01;
  cert.samples_sha256 = store.samples_sha256(run);
  cert.source = Source::replay;
  const CertificateId id = store.store_certificate(cert);
  const auto certs = store.certificates(run);
  ASSERT_EQ(certs.size(), 1u);
  EXPECT_EQ(certs[0].id, id);
  EXPECT_EQ(certs[0].verdict, Verdict::pass);
  EXPECT_EQ(certs[0].peak_error_deg, 0.21);
  EXPECT_EQ(certs[0].source, Source::replay);

  // A certificate must rest on a calibration of its own run, and on a well-formed hash.
  const RunId other = begin_test_run(store);
  cert.run_id = other;
  EXPECT_EQ(error_kind_of([&] { store.store_certificate(cert); }), DbErrorKind::invalid_argument);
  cert.run_id = run;
  cert.samples_sha256 = "xyz";
  EXPECT_EQ(error_kind_of([&] { store.store_certificate(cert); }), DbErrorKind::invalid_argument);
}

// ------------------------------------------------------------------ SHA-256

TEST(RunStoreSha256, MatchesKnownDigest) {
  EXPECT_EQ(RunStore::sha256_hex("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
}

TEST(RunStoreSha256, StableAcrossReopenAndEqualToTheInMemoryRecords) {
  TempDir dir;
  const auto file = dir / "sha.db";
  std::vector<Position> written;
  RunId run = 0;
  std::string digest;
  {
    auto store = RunStore::open(file);
    run = begin_test_run(store);
    for (int i = 0; i < 5; ++i) written.push_back(expected_position(Phase::calibration, i, 10));
    for (int i = 0; i < 3; ++i) written.push_back(expected_position(Phase::verification, i, 10));
    // Recorded out of order: the hash follows (phase, index), not the recording order.
    for (auto it = written.rbegin(); it != written.rend(); ++it) store.record_position(run, *it);
    digest = store.samples_sha256(run);
  }
  EXPECT_EQ(digest.size(), 64u);
  EXPECT_EQ(digest, RunStore::sha256_hex(RunStore::canonical_samples_text(written)));
  auto store = RunStore::open(file, RunStore::Mode::read_only);
  EXPECT_EQ(store.samples_sha256(run), digest);
  // 23-byte domain prefix + 122 bytes per sample.
  EXPECT_EQ(RunStore::canonical_samples_text(written).size(), 23u + 80u * 122u);
}

TEST(RunStoreSha256, ChangesWithAnyChangedSampleField) {
  std::vector<Position> base;
  for (int i = 0; i < 3; ++i) base.push_back(expected_position(Phase::calibration, i, 5));
  base.push_back(expected_position(Phase::verification, 0, 5));
  const std::string ref = RunStore::sha256_hex(RunStore::canonical_samples_text(base));
  using Mutation = std::function<void(std::vector<Position>&)>;
  const std::vector<std::pair<const char*, Mutation>> mutations = {
      {"mag x", [](auto& p) { p[1].samples[2].mag_raw_uT[0] = std::nextafter(p[1].samples[2].mag_raw_uT[0], 1e9); }},
      {"mag z", [](auto& p) { p[0].samples[0].mag_raw_uT[2] += 1e-9; }},
      {"accel y", [](auto& p) { p[3].samples[4].accel_raw_mps2[1] += 1e-12; }},
      {"temperature", [](auto& p) { p[2].samples[1].temperature_degC += 0.5; }},
      {"sequence", [](auto& p) { p[2].samples[1].sequence += 1; }},
      {"device time", [](auto& p) { p[2].samples[1].device_time_ms += 1; }},
      {"unit heading", [](auto& p) { p[0].samples[0].unit_heading_deg = 1.0; }},
      {"truth heading", [](auto& p) { p[1].truth_heading_deg += 1e-6; }},
      {"truth pitch", [](auto& p) { p[1].truth_pitch_deg += 1e-6; }},
      {"phase", [](auto& p) { p[3].phase = Phase::calibration; }},
      {"index", [](auto& p) { p[3].index = 7; }},
      {"sample order", [](auto& p) { std::swap(p[0].samples[0], p[0].samples[1]); }},
      {"sample dropped", [](auto& p) { p[0].samples.pop_back(); }},
  };
  for (const auto& [name, mutate] : mutations) {
    auto copy = base;
    mutate(copy);
    EXPECT_NE(RunStore::sha256_hex(RunStore::canonical_samples_text(copy)), ref) << name;
  }
  // Signed zero is one value (SQLite may store an integral REAL as an integer).
  auto zero = base;
  zero[0].samples[0].mag_raw_uT[0] = 0.0;
  auto negzero = zero;
  negzero[0].samples[0].mag_raw_uT[0] = -0.0;
  EXPECT_EQ(RunStore::canonical_samples_text(zero), RunStore::canonical_samples_text(negzero));
}

TEST(RunStoreSha256, DetectsASampleTamperedWithInTheFile) {
  TempDir dir;
  const auto file = dir / "tamper.db";
  RunId run = 0;
  std::string digest;
  {
    auto store = RunStore::open(file);
    run = begin_test_run(store);
    store.record_position(run, expected_position(Phase::calibration, 0, 10));
    digest = store.samples_sha256(run);
  }
  raw_exec(file, "DROP TRIGGER samples_no_update; "
                 "UPDATE samples SET mag_y_uT = mag_y_uT + 0.001 WHERE ordinal = 6;");
  auto store = RunStore::open(file, RunStore::Mode::read_only);
  EXPECT_NE(store.samples_sha256(run), digest);
}

}  // namespace
}  // namespace compass::db

namespace compass::db {
namespace {

using test::begin_test_run;
using test::expected_position;
using test::TempDir;

template <typename F>
DbErrorKind kind_of(F&& f) {
  try {
    f();
  } catch (const DbError& e) {
    return e.kind();
  }
  ADD_FAILURE() << "no DbError thrown";
  return DbErrorKind::sqlite;
}

Calibration test_calibration(RunId run, Source source) {
  Calibration c;
  c.run_id = run;
  c.method = "reference";
  c.mag_offset_uT = {1.5, -2.25, 3.0};
  c.calibration_json = R"({"method":"reference"})";
  c.source = source;
  return c;
}

Certificate test_certificate(const RunStore& store, RunId run, CalibrationId cal, Source source) {
  Certificate c;
  c.run_id = run;
  c.calibration_id = cal;
  c.verdict = Verdict::pass;
  c.limit_deg = 0.5;
  c.peak_error_deg = 0.2;
  c.rms_error_deg = 0.1;
  c.samples_sha256 = store.samples_sha256(run);
  c.source = source;
  return c;
}

/// Every file of the store (main, -wal), as bytes.
std::string store_bytes(const std::filesystem::path& file) {
  return test::read_bytes(file) + "|" + test::read_bytes(file.string() + "-wal");
}

// ------------------------------------------------------------------ one per run

TEST(RunStoreOnePerRun, ASecondRunCalibrationOrCertificateIsRefusedAndTheFileIsUnchanged) {
  TempDir dir;
  const auto file = dir / "one.db";
  auto store = RunStore::open(file);
  const RunId run = begin_test_run(store);
  store.record_position(run, expected_position(Phase::calibration, 0, 4));
  const CalibrationId cal = store.store_calibration(test_calibration(run, Source::run));
  const CertificateId cert = store.store_certificate(test_certificate(store, run, cal, Source::run));

  const std::string before = store_bytes(file);
  try {
    store.store_calibration(test_calibration(run, Source::run));
    ADD_FAILURE() << "a second run calibration was stored";
  } catch (const DbError& e) {
    EXPECT_EQ(e.kind(), DbErrorKind::duplicate_record);
    EXPECT_NE(std::string(e.what()).find("run " + std::to_string(run) + " already has its own calibration"),
              std::string::npos)
        << e.what();
  }
  EXPECT_EQ(kind_of([&] { store.store_certificate(test_certificate(store, run, cal, Source::run)); }),
            DbErrorKind::duplicate_record);
  EXPECT_EQ(store_bytes(file), before);
  EXPECT_EQ(store.calibrations(run).size(), 1u);
  EXPECT_EQ(store.certificates(run).size(), 1u);

  // Replays stay separate rows, as many as there are replays.
  for (int k = 0; k < 2; ++k) {
    const CalibrationId again = store.store_calibration(test_calibration(run, Source::replay));
    store.store_certificate(test_certificate(store, run, again, Source::replay));
  }
  EXPECT_EQ(store.calibrations(run).size(), 3u);
  EXPECT_EQ(store.certificates(run).size(), 3u);
  ASSERT_TRUE(store.run_calibration(run));
  EXPECT_EQ(store.run_calibration(run)->id, cal);
  ASSERT_TRUE(store.run_certificate(run));
  EXPECT_EQ(store.run_certificate(run)->id, cert);
  EXPECT_EQ(store.run_certificate(run)->source, Source::run);

  // Another run has its own.
  const RunId other = begin_test_run(store, "U-0002");
  EXPECT_FALSE(store.run_calibration(other));
  EXPECT_FALSE(store.run_certificate(other));
  store.store_calibration(test_calibration(other, Source::run));
  EXPECT_TRUE(store.run_calibration(other));
}

TEST(RunStoreOnePerRun, TheFileItselfRefusesASecondRunCertificateInsertedBehindTheStoresBack) {
  TempDir dir;
  const auto file = dir / "raw.db";
  RunId run = 0;
  CalibrationId cal = 0;
  {
    auto store = RunStore::open(file);
    run = begin_test_run(store);
    cal = store.store_calibration(test_calibration(run, Source::run));
    store.store_certificate(test_certificate(store, run, cal, Source::run));
  }
  const std::string insert =
      "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, "
      "mean_error_deg, samples_sha256, detail_json, source, created_utc_ms) VALUES (" +
      std::to_string(run) + ", " + std::to_string(cal) + ", 'pass', 0.5, 0.1, 0.1, 0, '" + std::string(64, 'a') +
      "', '{}', 'run', 1)";
  const std::string calibration_insert =
      "INSERT INTO calibrations SELECT NULL, run_id, method, fit_status, mag_m00, mag_m01, mag_m02, mag_m10, mag_m11, "
      "mag_m12, mag_m20, mag_m21, mag_m22, mag_offset_x_uT, mag_offset_y_uT, mag_offset_z_uT, accel_m00, accel_m01, "
      "accel_m02, accel_m10, accel_m11, accel_m12, accel_m20, accel_m21, accel_m22, accel_offset_x_mps2, "
      "accel_offset_y_mps2, accel_offset_z_mps2, lambda, quality_json, calibration_json, source, created_utc_ms "
      "FROM calibrations WHERE id = " + std::to_string(cal);
  for (const std::string& sql : {insert, calibration_insert}) {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(file.c_str(), &db), SQLITE_OK);
    char* err = nullptr;
    EXPECT_NE(sqlite3_exec(db, sql.c_str(), nullptr, nullptr, &err), SQLITE_OK) << sql;
    EXPECT_NE(std::string(err ? err : "").find("a run has one"), std::string::npos) << (err ? err : "");
    sqlite3_free(err);
    sqlite3_close(db);
  }
  auto store = RunStore::open(file, RunStore::Mode::read_only);
  EXPECT_EQ(store.certificates(run).size(), 1u);
  EXPECT_EQ(store.calibrations(run).size(), 1u);
}

TEST(RunStoreOnePerRun, ARunCertificateRestsOnTheRunsOwnCalibration) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  const CalibrationId replayed = store.store_calibration(test_calibration(run, Source::replay));
  EXPECT_EQ(kind_of([&] { store.store_certificate(test_certificate(store, run, replayed, Source::run)); }),
            DbErrorKind::invalid_argument);
  store.store_certificate(test_certificate(store, run, replayed, Source::replay));  // a replay may
  EXPECT_FALSE(store.run_certificate(run));
}

// ------------------------------------------------------------------ signatures

TEST(RunStoreSignature, PayloadSignatureAndFingerprintRoundTripExactly) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  const CalibrationId cal = store.store_calibration(test_calibration(run, Source::run));
  Certificate c = test_certificate(store, run, cal, Source::run);
  c.payload = std::string("{\"unit\":\"S\xc3\xa9rie 7\",\n\"peak\":0.2}") + std::string(1, '\0') + "tail";
  c.signature = std::string(64, '\0');
  for (std::size_t k = 0; k < 64; ++k) (*c.signature)[k] = static_cast<char>(k * 37 % 256);
  c.key_fingerprint = std::string(64, 'f');
  const CertificateId id = store.store_certificate(c);
  const auto back = store.run_certificate(run);
  ASSERT_TRUE(back);
  EXPECT_EQ(back->id, id);
  EXPECT_EQ(back->payload, c.payload);
  EXPECT_EQ(back->signature, c.signature);
  EXPECT_EQ(back->key_fingerprint, c.key_fingerprint);

  // An unsigned certificate has none of them.
  const CalibrationId again = store.store_calibration(test_calibration(run, Source::replay));
  store.store_certificate(test_certificate(store, run, again, Source::replay));
  const auto all = store.certificates(run);
  ASSERT_EQ(all.size(), 2u);
  EXPECT_FALSE(all[1].payload);
  EXPECT_FALSE(all[1].signature);
  EXPECT_FALSE(all[1].key_fingerprint);
}

TEST(RunStoreSignature, AnIncompleteOrMalformedSignatureIsRefused) {
  auto store = RunStore::open_memory();
  const RunId run = begin_test_run(store);
  const CalibrationId cal = store.store_calibration(test_calibration(run, Source::replay));
  const Certificate base = test_certificate(store, run, cal, Source::replay);
  using Mutation = std::function<void(Certificate&)>;
  const std::vector<std::pair<const char*, Mutation>> bad = {
      {"signature without fingerprint", [](Certificate& c) { c.payload = "p"; c.signature = std::string(64, 'x'); }},
      {"signature without payload", [](Certificate& c) { c.signature = std::string(64, 'x'); c.key_fingerprint = "k"; }},
      {"fingerprint without signature", [](Certificate& c) { c.payload = "p"; c.key_fingerprint = "k"; }},
      {"63-byte signature",
       [](Certificate& c) { c.payload = "p"; c.signature = std::string(63, 'x'); c.key_fingerprint = "k"; }},
      {"fingerprint with a space",
       [](Certificate& c) { c.payload = "p"; c.signature = std::string(64, 'x'); c.key_fingerprint = "a b"; }},
      {"empty fingerprint",
       [](Certificate& c) { c.payload = "p"; c.signature = std::string(64, 'x'); c.key_fingerprint = ""; }},
  };
  for (const auto& [name, mutate] : bad) {
    Certificate c = base;
    mutate(c);
    EXPECT_EQ(kind_of([&] { store.store_certificate(c); }), DbErrorKind::invalid_argument) << name;
  }
  EXPECT_TRUE(store.certificates(run).empty());
  Certificate payload_only = base;  // an unsigned certificate may still record its payload
  payload_only.payload = "{}";
  store.store_certificate(payload_only);
  EXPECT_EQ(store.certificates(run).size(), 1u);
}

// ------------------------------------------------------------------ migration 1 -> 2

/// A version-1 store, made by the version-1 migration itself, holding run 1 with its own
/// calibration and certificate and run 2 with two 'run' certificates (a second INSERT nothing
/// prevented in version 1) and a replay.
void make_version_1_store(const std::filesystem::path& file) {
  {
    detail::Connection c(file.string(), SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE);
    c.exec("PRAGMA journal_mode = WAL");
    c.exec("BEGIN");
    detail::migrate(c, 0, 1);
    c.exec("COMMIT");
  }
  std::string coefficients, values;
  for (const auto& col : detail::calibration_coefficient_columns()) {
    coefficients += ", " + col;
    values += col.find("_m00") != std::string::npos || col.find("_m11") != std::string::npos ||
                      col.find("_m22") != std::string::npos
                  ? ", 1"
                  : ", 0";
  }
  const std::string hash(64, 'c');
  std::string sql =
      "INSERT INTO stations (station_id, created_utc_ms) VALUES ('st1', 1);"
      "INSERT INTO units (serial, first_seen_utc_ms, last_seen_utc_ms) VALUES ('OLD-1', 1, 1), ('OLD-2', 1, 1);"
      "INSERT INTO runs (unit_id, station_id, state, started_utc_ms, software_version, git_revision, config_text, "
      "config_sha256, north_offset_deg, max_heading_error_deg) VALUES "
      "(1, 1, 'completed', 1, '0.1', 'r', '', '', 0, 0.5), (2, 1, 'completed', 1, '0.1', 'r', '', '', 0, 0.5);";
  for (int run : {1, 2})
    sql += "INSERT INTO calibrations (run_id, method, fit_status" + coefficients +
           ", quality_json, calibration_json, source, created_utc_ms) VALUES (" + std::to_string(run) +
           ", 'cia', 'ok'" + values + ", '{}', '{}', 'run', 1);";
  sql += "INSERT INTO calibrations (run_id, method, fit_status" + coefficients +
         ", quality_json, calibration_json, source, created_utc_ms) VALUES (2, 'cia', 'ok'" + values +
         ", '{}', '{}', 'replay', 2);";
  const auto cert = [&](int run, int cal, const char* verdict, const char* source, int t) {
    return "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, "
           "mean_error_deg, samples_sha256, detail_json, source, created_utc_ms) VALUES (" +
           std::to_string(run) + ", " + std::to_string(cal) + ", '" + verdict + "', 0.5, 0.3, 0.1, 0, '" + hash +
           "', '{}', '" + source + "', " + std::to_string(t) + ");";
  };
  sql += cert(1, 1, "pass", "run", 1) + cert(2, 2, "fail", "run", 1) + cert(2, 2, "pass", "run", 2) +
         cert(2, 3, "fail", "replay", 3);
  test::raw_exec(file, sql);
}

TEST(RunStoreMigration, AVersion3StoreMigratesToVersion4ItsCertificatesHaveNoGuardBandAndNewOnesKeepTheirs) {
  TempDir dir;
  const auto file = dir / "v3.db";
  make_version_1_store(file);
  {
    detail::Connection c(file.string(), SQLITE_OPEN_READWRITE);
    c.exec("BEGIN");
    detail::migrate(c, 1, 3);
    c.exec("COMMIT");
  }
  ASSERT_EQ(raw_int(file, "PRAGMA user_version"), 3);
  {  // read-only: not migrated, read without a guard band
    auto store = RunStore::open(file, RunStore::Mode::read_only);
    EXPECT_EQ(store.schema_version(), 3);
    ASSERT_TRUE(store.run_certificate(2));
    EXPECT_FALSE(store.run_certificate(2)->guard_band_deg);
  }
  auto store = RunStore::open(file);
  EXPECT_EQ(store.schema_version(), kSchemaVersion);  // through version 4 (the guard band) and on
  EXPECT_EQ(store.integrity_check(), "ok");
  for (const auto& c : store.certificates(2)) {
    EXPECT_FALSE(c.guard_band_deg);
    EXPECT_FALSE(c.marginal);
  }
  Certificate banded = test_certificate(store, 2, store.run_calibration(2)->id, Source::replay);
  banded.guard_band_deg = 0.375;  // peak 0.2 > 0.5 - 0.375
  banded.marginal = true;
  const CertificateId id = store.store_certificate(banded);
  const auto all = store.certificates(2);
  ASSERT_EQ(all.back().id, id);
  EXPECT_EQ(all.back().guard_band_deg, 0.375);
  EXPECT_TRUE(all.back().marginal);
  EXPECT_STREQ(grade(all.back()), "marginal");
  EXPECT_STREQ(grade(all.front()), "fail");
  // A marginal mark without its band is refused by the table itself.
  const auto status_of = [](const std::filesystem::path& f, const std::string& sql) {
    sqlite3* db = nullptr;
    sqlite3_open(f.c_str(), &db);
    const int rc = sqlite3_exec(db, sql.c_str(), nullptr, nullptr, nullptr);
    sqlite3_close(db);
    return rc;
  };
  EXPECT_EQ(status_of(file, "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, "
                                        "peak_error_deg, rms_error_deg, mean_error_deg, samples_sha256, detail_json, "
                                        "source, created_utc_ms, marginal) SELECT run_id, calibration_id, verdict, "
                                        "limit_deg, peak_error_deg, rms_error_deg, mean_error_deg, samples_sha256, "
                                        "detail_json, 'replay', 9, 1 FROM certificates WHERE id = " +
                                            std::to_string(id)),
            SQLITE_CONSTRAINT);
}

TEST(RunStoreMigration, AVersion1StoreMigratesKeepingEveryRowAndTheEarliestRunCertificateIsTheRuns) {
  TempDir dir;
  const auto file = dir / "v1.db";
  make_version_1_store(file);
  ASSERT_EQ(raw_int(file, "PRAGMA user_version"), 1);

  {  // read-only: not migrated, still readable
    auto store = RunStore::open(file, RunStore::Mode::read_only);
    EXPECT_EQ(store.schema_version(), 1);
    ASSERT_EQ(store.certificates(2).size(), 3u);
    EXPECT_FALSE(store.certificates(2)[0].signature);
    ASSERT_TRUE(store.run_certificate(2));
    EXPECT_EQ(store.run_certificate(2)->id, 2);
    EXPECT_EQ(store.run_certificate(2)->verdict, Verdict::fail);
  }
  EXPECT_EQ(raw_int(file, "PRAGMA user_version"), 1);

  auto store = RunStore::open(file);
  EXPECT_EQ(store.schema_version(), kSchemaVersion);  // through version 2 to the current one
  EXPECT_EQ(raw_int(file, "PRAGMA user_version"), kSchemaVersion);
  EXPECT_EQ(store.integrity_check(), "ok");
  EXPECT_EQ(raw_int(file, "SELECT count(*) FROM certificates"), 4);
  EXPECT_EQ(raw_int(file, "SELECT count(*) FROM calibrations"), 3);
  // The earlier of the two 'run' certificates of run 2 is the run's own (the FAIL); the later
  // PASS stays in the store as a duplicate for verify to report.
  const auto own = store.run_certificate(2);
  ASSERT_TRUE(own);
  EXPECT_EQ(own->id, 2);
  EXPECT_EQ(own->verdict, Verdict::fail);
  EXPECT_FALSE(own->payload);
  EXPECT_EQ(store.run_calibration(2)->id, 2);
  const auto all = store.certificates(2);
  ASSERT_EQ(all.size(), 3u);
  EXPECT_EQ(all[1].source, Source::run);
  // From now on neither run takes another certificate of its own.
  for (RunId run : {1, 2})
    EXPECT_EQ(kind_of([&] { store.store_certificate(test_certificate(store, run, run, Source::run)); }),
              DbErrorKind::duplicate_record);
  EXPECT_EQ(kind_of([&] { store.store_calibration(test_calibration(1, Source::run)); }),
            DbErrorKind::duplicate_record);
}

// ------------------------------------------------------------------ hashing by phase

TEST(RunStoreSha256, EachPhaseHasItsOwnDigestAndTheStoreStreamsTheSameBytes) {
  TempDir dir;
  const auto file = dir / "phases.db";
  auto store = RunStore::open(file);
  const RunId run = begin_test_run(store);
  std::vector<Position> written;
  for (int i = 0; i < 4; ++i) written.push_back(expected_position(Phase::calibration, i, 7));
  for (int i = 0; i < 3; ++i) written.push_back(expected_position(Phase::verification, i, 5));
  written[2].samples[1].mag_raw_uT[0] = -0.0;
  written[5].samples.clear();  // a position without samples adds nothing
  for (const auto& p : written) store.record_position(run, p);

  const std::string all = store.samples_sha256(run);
  const std::string cal = store.samples_sha256(run, Phase::calibration);
  const std::string ver = store.samples_sha256(run, Phase::verification);
  EXPECT_EQ(all, RunStore::sha256_hex(RunStore::canonical_samples_text(written)));
  EXPECT_EQ(cal, RunStore::sha256_hex(RunStore::canonical_samples_text(written, Phase::calibration)));
  EXPECT_EQ(ver, RunStore::sha256_hex(RunStore::canonical_samples_text(written, Phase::verification)));
  EXPECT_NE(all, cal);
  EXPECT_NE(all, ver);
  EXPECT_NE(cal, ver);
  const std::string cal_text = RunStore::canonical_samples_text(written, Phase::calibration);
  EXPECT_EQ(cal_text.rfind("compass-rig calibration samples v1\n", 0), 0u);
  EXPECT_EQ(cal_text.size(), 35u + 28u * 122u);
  EXPECT_EQ(RunStore::canonical_samples_text(written, Phase::verification).rfind("compass-rig verification samples v1\n", 0),
            0u);
  // A run with no verification positions yet: the verification digest is that of the domain line.
  const RunId fresh = begin_test_run(store, "U-0002");
  store.record_position(fresh, expected_position(Phase::calibration, 0, 3));
  EXPECT_EQ(store.samples_sha256(fresh, Phase::verification),
            RunStore::sha256_hex("compass-rig verification samples v1\n"));
  EXPECT_EQ(kind_of([&] { store.samples_sha256(fresh + 100); }), DbErrorKind::not_found);
}

TEST(RunStoreSha256, TheStreamedDigestFollowsWhatTheFileHoldsAfterTampering) {
  TempDir dir;
  const auto file = dir / "tampered.db";
  RunId run = 0;
  {
    auto store = RunStore::open(file);
    run = begin_test_run(store);
    for (int i = 0; i < 3; ++i) store.record_position(run, expected_position(Phase::calibration, i, 6));
    store.record_position(run, expected_position(Phase::verification, 0, 6));
  }
  // A sample removed from the middle of a position, one moved to a new ordinal, a heading nulled.
  raw_exec(file, "DROP TRIGGER samples_no_delete; DROP TRIGGER samples_no_update; "
                 "DELETE FROM samples WHERE position_id = 2 AND ordinal = 2; "
                 "UPDATE samples SET ordinal = 99 WHERE position_id = 1 AND ordinal = 0; "
                 "UPDATE samples SET unit_heading_deg = NULL WHERE position_id = 4;");
  auto store = RunStore::open(file, RunStore::Mode::read_only);
  const auto positions = store.positions(run);
  for (const std::optional<Phase> phase : {std::optional<Phase>(), std::optional(Phase::calibration),
                                          std::optional(Phase::verification)})
    EXPECT_EQ(store.samples_sha256(run, phase), RunStore::sha256_hex(RunStore::canonical_samples_text(positions, phase)));
}

}  // namespace
}  // namespace compass::db

namespace compass::db {
namespace {

// ------------------------------------------------------------------ samples on the move (v5)

Position sweep_ring(std::int32_t index, int samples, int readings) {
  Position p = test::expected_position(Phase::calibration, index, samples);
  for (int k = 0; k < samples; ++k) {
    p.samples[static_cast<std::size_t>(k)].truth_deg = std::array<double, 3>{359.75 * k / samples, -40.0 + 1e-3 * k, 0.0};
  }
  for (int k = 0; k < readings; ++k) {
    p.encoder_readings.push_back({1'000'000'000LL + 20'000'000LL * k, 7.2 * k, -40.0, 0.0});
  }
  return p;
}

TEST(RunStoreSweep, SamplesKeepTheirOwnTruthAndTheRingItsEncoderReadings) {
  auto store = RunStore::open_memory();
  const RunId run = test::begin_test_run(store);
  const Position ring = sweep_ring(0, 40, 50);
  Position still = test::expected_position(Phase::verification, 0, 5);  // stop-and-go: no truth of its own
  store.record_position(run, ring);
  store.record_position(run, still);
  const auto back = store.positions(run);
  ASSERT_EQ(back.size(), 2u);
  ASSERT_EQ(back[0].samples.size(), 40u);
  for (std::size_t k = 0; k < 40; ++k) EXPECT_TRUE(test::same_sample(back[0].samples[k], ring.samples[k])) << k;
  ASSERT_EQ(back[0].encoder_readings.size(), 50u);
  for (std::size_t k = 0; k < 50; ++k) {
    EXPECT_EQ(back[0].encoder_readings[k].host_monotonic_ns, ring.encoder_readings[k].host_monotonic_ns);
    EXPECT_EQ(back[0].encoder_readings[k].heading_deg, ring.encoder_readings[k].heading_deg);
    EXPECT_EQ(back[0].encoder_readings[k].pitch_deg, ring.encoder_readings[k].pitch_deg);
  }
  EXPECT_TRUE(back[1].encoder_readings.empty());
  for (const auto& s : back[1].samples) EXPECT_FALSE(s.truth_deg.has_value());
}

TEST(RunStoreSweep, ANonFiniteTruthOrEncoderReadingIsRefusedAndNothingStored) {
  auto store = RunStore::open_memory();
  const RunId run = test::begin_test_run(store);
  Position bad_truth = sweep_ring(0, 10, 10);
  (*bad_truth.samples[3].truth_deg)[1] = std::nan("");
  EXPECT_THROW(store.record_position(run, bad_truth), DbError);
  Position bad_reading = sweep_ring(0, 10, 10);
  bad_reading.encoder_readings[9].heading_deg = INFINITY;
  EXPECT_THROW(store.record_position(run, bad_reading), DbError);
  EXPECT_TRUE(store.positions(run).empty());
  store.record_position(run, sweep_ring(0, 10, 10));  // the index is still free
  EXPECT_EQ(store.positions(run).size(), 1u);
}

TEST(RunStoreSweep, EncoderReadingsAreImmutableInTheFile) {
  TempDir dir;
  const auto file = dir / "sweep.db";
  {
    auto store = RunStore::open(file);
    const RunId run = test::begin_test_run(store);
    store.record_position(run, sweep_ring(0, 10, 10));
  }
  for (const char* sql : {"UPDATE encoder_readings SET heading_deg = 1", "DELETE FROM encoder_readings",
                          "UPDATE samples SET truth_heading_deg = 1"}) {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(file.c_str(), &db), SQLITE_OK);
    char* err = nullptr;
    EXPECT_EQ(sqlite3_exec(db, sql, nullptr, nullptr, &err), SQLITE_CONSTRAINT) << sql;
    EXPECT_NE(std::string(err ? err : "").find("immutable"), std::string::npos) << sql;
    sqlite3_free(err);
    sqlite3_close(db);
  }
  EXPECT_EQ(raw_int(file, "SELECT count(*) FROM encoder_readings"), 10);
}

// A version-3 store (made by the migrations themselves) with a stop-and-go position: read-only
// it reads as before; opened for writing it is migrated, keeps every sample and takes rings.
TEST(RunStoreMigration, AVersion3StoreMigratesToSamplesOfTheirOwnTruth) {
  TempDir dir;
  const auto file = dir / "v3.db";
  {
    detail::Connection c(file.string(), SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE);
    c.exec("PRAGMA journal_mode = WAL");
    c.exec("BEGIN");
    detail::migrate(c, 0, 3);
    c.exec("COMMIT");
  }
  test::raw_exec(file,
                 "INSERT INTO stations (station_id, created_utc_ms) VALUES ('st1', 1);"
                 "INSERT INTO units (serial, first_seen_utc_ms, last_seen_utc_ms) VALUES ('OLD-1', 1, 1);"
                 "INSERT INTO runs (unit_id, station_id, state, started_utc_ms, software_version, git_revision, "
                 "config_text, config_sha256, north_offset_deg, max_heading_error_deg) VALUES "
                 "(1, 1, 'running', 1, '0.1', 'r', '', '', 0, 0.5);"
                 "INSERT INTO positions (run_id, phase, idx, commanded_heading_deg, commanded_pitch_deg, "
                 "commanded_roll_deg, truth_heading_deg, truth_pitch_deg, truth_roll_deg, settle_time_ms, "
                 "recorded_utc_ms, sample_count) VALUES (1, 'calibration', 0, 10, 0, 0, 10.01, 0, 0, 500, 1, 2);"
                 "INSERT INTO samples (position_id, ordinal, sequence, device_time_ms, host_monotonic_ns, mag_x_uT, "
                 "mag_y_uT, mag_z_uT, accel_x_mps2, accel_y_mps2, accel_z_mps2, temperature_degC) VALUES "
                 "(1, 0, 5, 100, 1000, 20, 1, 40, 0, 0, -9.8, 25), (1, 1, 6, 200, 2000, 20, 1, 40, 0, 0, -9.8, 25);");
  ASSERT_EQ(raw_int(file, "PRAGMA user_version"), 3);
  {
    auto ro = RunStore::open(file, RunStore::Mode::read_only);
    EXPECT_EQ(ro.schema_version(), 3);
    const auto positions = ro.positions(1);
    ASSERT_EQ(positions.size(), 1u);
    ASSERT_EQ(positions[0].samples.size(), 2u);
    EXPECT_FALSE(positions[0].samples[0].truth_deg.has_value());
  }
  auto store = RunStore::open(file);
  EXPECT_EQ(store.schema_version(), kSchemaVersion);
  EXPECT_EQ(store.integrity_check(), "ok");
  const auto positions = store.positions(1);
  ASSERT_EQ(positions.size(), 1u);
  ASSERT_EQ(positions[0].samples.size(), 2u);
  EXPECT_EQ(positions[0].samples[1].sequence, 6);
  EXPECT_FALSE(positions[0].samples[1].truth_deg.has_value());
  store.record_position(1, sweep_ring(1, 5, 5));
  ASSERT_EQ(store.positions(1).size(), 2u);
  EXPECT_TRUE(store.positions(1)[1].samples[0].truth_deg.has_value());
}

}  // namespace
}  // namespace compass::db
