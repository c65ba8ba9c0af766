// The store's identity (schema version 3) and the whole-run readers sync and the line store's
// pages use: a random UUID per store, drawn once and kept, given to an older store when it is
// migrated; record_ids(); read_run_record() and import_run() into an in-memory store.
#include <set>

#include <gtest/gtest.h>

#include "compass/db/run_record.hpp"
#include "compass/db/run_store.hpp"
#include "raw_sqlite.hpp"
#include "schema.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

using test::TempDir;

bool is_uuid_v4(const std::string& s) {
  if (s.size() != 36 || s[8] != '-' || s[13] != '-' || s[18] != '-' || s[23] != '-' || s[14] != '4') return false;
  if (std::string("89ab").find(s[19]) == std::string::npos) return false;
  for (std::size_t i = 0; i < s.size(); ++i)
    if (i != 8 && i != 13 && i != 18 && i != 23 && std::string("0123456789abcdef").find(s[i]) == std::string::npos) return false;
  return true;
}

TEST(StoreIdentity, EveryNewStoreDrawsItsOwnAndKeepsIt) {
  TempDir dir;
  std::set<std::string> ids;
  for (int i = 0; i < 5; ++i) {
    const auto file = dir / ("s" + std::to_string(i) + ".db");
    std::string id;
    {
      auto store = RunStore::open(file);
      id = store.store_id();
      EXPECT_TRUE(is_uuid_v4(id)) << id;
    }
    EXPECT_EQ(RunStore::open(file).store_id(), id);
    EXPECT_EQ(RunStore::open_read_only(file).store_id(), id);
    ids.insert(id);
  }
  EXPECT_EQ(ids.size(), 5u);
  EXPECT_TRUE(is_uuid_v4(RunStore::open_memory().store_id()));
}

TEST(StoreIdentity, CannotBeChangedOrRemoved) {
  TempDir dir;
  const auto file = dir / "s.db";
  const std::string id = RunStore::open(file).store_id();
  for (const char* sql : {"UPDATE store_identity SET store_uuid = '00000000-0000-4000-8000-000000000000'",
                          "DELETE FROM store_identity"}) {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(file.c_str(), &db), SQLITE_OK);
    EXPECT_NE(sqlite3_exec(db, sql, nullptr, nullptr, nullptr), SQLITE_OK) << sql;
    sqlite3_close(db);
  }
  EXPECT_EQ(RunStore::open_read_only(file).store_id(), id);
}

TEST(StoreIdentity, AVersion2StoreGetsOneWhenMigratedAndNoneWhenOnlyRead) {
  TempDir dir;
  const auto file = dir / "v2.db";
  {
    detail::Connection c(file.string(), SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE);
    c.exec("PRAGMA journal_mode = WAL");
    c.exec("BEGIN");
    detail::migrate(c, 0, 2);
    c.exec("COMMIT");
  }
  const std::string before = test::read_bytes(file);
  {
    const auto reader = RunStore::open_read_only(file);
    EXPECT_EQ(reader.schema_version(), 2);
    EXPECT_EQ(reader.store_id(), "");
  }
  EXPECT_EQ(test::read_bytes(file), before);
  auto store = RunStore::open(file);
  EXPECT_EQ(store.schema_version(), kSchemaVersion);
  EXPECT_TRUE(is_uuid_v4(store.store_id()));
}

TEST(WholeRuns, RecordIdsListEveryRowWithItsRun) {
  auto store = RunStore::open_memory();
  const RunId run = test::begin_test_run(store);
  Calibration c;
  c.run_id = run;
  c.method = "cia";
  const CalibrationId cal = store.store_calibration(c);
  Certificate t;
  t.run_id = run;
  t.calibration_id = cal;
  t.samples_sha256 = std::string(64, 'a');
  const CertificateId cert = store.store_certificate(t);
  const EventId e1 = store.record_event({0, run, 0, EventLevel::info, "x", ""});
  const EventId e2 = store.record_event({0, std::nullopt, 0, EventLevel::info, "station", ""});
  const RecordIds ids = store.record_ids();
  EXPECT_EQ(ids.calibrations, (std::vector<std::pair<CalibrationId, RunId>>{{cal, run}}));
  EXPECT_EQ(ids.certificates, (std::vector<std::pair<CertificateId, RunId>>{{cert, run}}));
  ASSERT_EQ(ids.events.size(), 2u);
  EXPECT_EQ(ids.events[0], (std::pair<EventId, std::optional<RunId>>{e1, run}));
  EXPECT_EQ(ids.events[1], (std::pair<EventId, std::optional<RunId>>{e2, std::nullopt}));
  EXPECT_EQ(store.events(run).size(), 1u);
  EXPECT_EQ(store.events().size(), 2u);
}

TEST(WholeRuns, ARunReadWholeAndImportedIntoMemoryReadsBackTheSame) {
  TempDir dir;
  auto store = RunStore::open(dir / "s.db");
  const RunId first = test::begin_test_run(store, "U-1");
  store.set_run_state(first, RunState::failed, "first try");
  const RunId run = test::begin_test_run(store, "U-1");
  for (int i = 0; i < 3; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, 4));
  store.record_position(run, test::expected_position(Phase::verification, 0, 5));
  Calibration c;
  c.run_id = run;
  c.method = "cia";
  c.mag_offset_uT = {1, 2, 3};
  c.created_utc_ms = 1234;
  const CalibrationId cal = store.store_calibration(c);
  Certificate t;
  t.run_id = run;
  t.calibration_id = cal;
  t.samples_sha256 = store.samples_sha256(run);
  t.payload = "p";
  t.signature = std::string(64, '\x01');
  t.key_fingerprint = "fp";
  store.store_certificate(t);
  store.record_event({0, run, 42, EventLevel::warning, "retry", "d"});
  store.set_run_state(run, RunState::completed);

  const RunRecord r = read_run_record(store, run);
  EXPECT_EQ(r.store_id, store.store_id());
  EXPECT_EQ(r.positions.size(), 4u);
  EXPECT_EQ(r.certificates.size(), 1u);
  EXPECT_EQ(r.events.size(), 1u);
  EXPECT_THROW(store.import_run(r), DbError);  // never into a station's file

  auto memory = RunStore::open_memory();
  memory.import_run(r);
  const auto back = memory.run(run);
  ASSERT_TRUE(back);
  EXPECT_EQ(back->state, RunState::completed);
  EXPECT_EQ(back->ended_utc_ms, r.run.ended_utc_ms);
  EXPECT_EQ(back->started_utc_ms, r.run.started_utc_ms);
  EXPECT_EQ(memory.samples_sha256(run), store.samples_sha256(run));
  EXPECT_EQ(memory.run_certificate(run)->signature, t.signature);
  EXPECT_EQ(memory.run_certificate(run)->calibration_id, cal);
  EXPECT_EQ(memory.calibration(cal)->created_utc_ms, 1234);
  EXPECT_EQ(memory.events(run)[0].time_utc_ms, 42);
  EXPECT_EQ(memory.unit("U-1")->model, "CMPS-3");
  // The line view's rows of the station store: both runs, the certified one with its evidence.
  const LineData d = read_line_data(store, "s.db");
  ASSERT_EQ(d.runs.size(), 2u);
  EXPECT_FALSE(d.runs[0].certificate);
  EXPECT_EQ(d.runs[1].certificate->id, r.certificates[0].id);
  EXPECT_EQ(d.runs[1].samples_match, std::optional<bool>(true));
  EXPECT_EQ(d.runs[1].calibration->mag_offset_uT, c.mag_offset_uT);
}

}  // namespace
}  // namespace compass::db
