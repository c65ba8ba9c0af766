// Run store behaviour on :memory: and small files: schema, transactions, position atomicity and
// uniqueness, run states and resume points, evidence immutability, the samples SHA-256.
#include <sqlite3.h>

#include <cmath>
#include <stdexcept>

#include <gtest/gtest.h>

#include "compass/db/run_store.hpp"
#include "raw_sqlite.hpp"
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
