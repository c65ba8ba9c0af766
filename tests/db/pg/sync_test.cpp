// compass-rig sync and db::pg::Replicator against a real PostgreSQL server: several station
// stores copied with every row, idempotence, runs that end later, replays after the copy,
// concurrent syncs, an older store, a copied store that went its own way, and the refusals
// (a foreign database, a newer schema, no line store for a reader, an unreachable server).
#include <algorithm>
#include <atomic>
#include <map>
#include <set>
#include <sstream>
#include <thread>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "line_store_support.hpp"
#include "recorded_unit.hpp"

namespace compass::db {
namespace {

using test::UnitRun;

std::size_t lines_starting(const std::string& text, const std::string& prefix) {
  std::size_t n = 0, at = 0;
  while (at < text.size()) {
    const auto end = text.find('\n', at);
    if (text.compare(at, prefix.size(), prefix) == 0) ++n;
    if (end == std::string::npos) break;
    at = end + 1;
  }
  return n;
}

std::size_t newlines(const std::string& s) { return static_cast<std::size_t>(std::count(s.begin(), s.end(), '\n')); }

class LineSync : public ::testing::Test {
 protected:
  void SetUp() override {
    COMPASS_REQUIRE_POSTGRES();
    conninfo_ = test::shared_server().create_database();
  }

  /// A station store with `units` certified runs (serials PREFIX-k), the first one signed.
  std::filesystem::path station(const std::string& name, int units, std::uint64_t seed) {
    const auto file = dir_ / (name + ".db");
    auto store = RunStore::open(file);
    for (int k = 0; k < units; ++k) {
      UnitRun u;
      u.serial = name + "-U" + std::to_string(k);
      u.seed = seed + static_cast<std::uint64_t>(k);
      u.signed_certificate = k == 0;
      u.verdict = k % 3 == 2 ? Verdict::fail : Verdict::pass;
      u.peak_error_deg = k % 3 == 2 ? 0.7 : 0.1 + 0.01 * k;
      test::record_station_run(store, name, u);
    }
    return file;
  }
  std::string sql(const std::string& q) { return test::shared_server().exec(conninfo_, q); }

  test::TempDir dir_;
  std::string conninfo_;
};

TEST_F(LineSync, SeveralStationStoresArrivedWithEveryRowAndNoUnfinishedRun) {
  const auto a = station("st-a", 3, 10);
  const auto b = station("st-b", 2, 20);
  RunId running = 0, interrupted = 0;
  {
    auto store = RunStore::open(a);
    running = test::record_unfinished_run(store, "st-a", "RUNNING-1", RunState::running);
    interrupted = test::record_unfinished_run(store, "st-a", "INTERRUPTED-1", RunState::interrupted);
    // A unit retested at another station.
    UnitRun u;
    u.serial = "st-b-U0";
    u.seed = 99;
    test::record_station_run(store, "st-a", u);
  }
  pg::Replicator replicator(conninfo_);
  const auto ra = replicator.sync_once(a);
  const auto rb = replicator.sync_once(b);
  EXPECT_EQ(ra.copied.size(), 4u);
  EXPECT_EQ(rb.copied.size(), 2u);
  EXPECT_EQ(ra.waiting, (std::vector<RunId>{running, interrupted}));
  EXPECT_EQ(ra.already_there, 0u);

  const auto line = pg::LineStore::connect(conninfo_);
  const auto counts = line.counts();
  EXPECT_EQ(counts.stores, 2);
  EXPECT_EQ(counts.stations, 2);
  EXPECT_EQ(counts.runs, 6);
  for (const auto& [file, report] : {std::pair{a, ra}, std::pair{b, rb}}) {
    const auto store = RunStore::open_read_only(file);
    EXPECT_EQ(report.store_id, store.store_id());
    std::size_t samples = 0;
    for (const auto& copied : report.copied) {
      const RunRecord there = read_run_record(store, copied.run_id);
      const auto here = line.unit_run(copied.unit_serial, copied.line_run_id);
      ASSERT_TRUE(here) << copied.unit_serial;
      test::expect_same_record(there, *here);
      EXPECT_EQ(line.samples_sha256(copied.line_run_id), store.samples_sha256(copied.run_id));
      EXPECT_EQ(copied.samples, store.sample_count(copied.run_id));
      samples += copied.samples;
    }
    EXPECT_EQ(report.samples, samples);
    test::expect_line_store_holds(conninfo_, file);
  }
  // The signed certificate kept its payload, signature and key fingerprint.
  const auto signed_run = line.unit_run("st-a-U0");
  ASSERT_TRUE(signed_run);
  ASSERT_EQ(signed_run->certificates.size(), 1u);
  const Certificate& copied = signed_run->certificates[0];
  ASSERT_TRUE(copied.signature && copied.payload && copied.key_fingerprint);
  EXPECT_EQ(copied.signature->size(), 64u);
  EXPECT_EQ(*copied.key_fingerprint, test::station_test_key().fingerprint());
  EXPECT_TRUE(test::station_test_key().public_key().verify(*copied.payload, *copied.signature));
  EXPECT_EQ(sql("SELECT count(*) FROM events WHERE run_id IS NOT NULL"), "12");
}

TEST_F(LineSync, EachRunIsWrittenInOneTransactionOfItsOwn) {
  const auto a = station("st-a", 3, 15);
  {
    auto store = RunStore::open(a);
    UnitRun u;
    u.serial = "SWEPT";
    u.sweep = true;
    test::record_station_run(store, "st-a", u);
  }
  const auto b = station("st-b", 2, 25);
  pg::Replicator replicator(conninfo_);
  ASSERT_EQ(replicator.sync_once(a).copied.size(), 4u);
  ASSERT_NE(sql("SELECT count(*) FROM encoder_readings"), "0");
  ASSERT_EQ(cli({"sync", "--db", b.string(), "--pg", conninfo_}).exit_code, 0);
  // xmin is the transaction that inserted a row: every row of a run (the run, its positions,
  // samples, calibrations, certificates and events) has its run's, and no two runs share one.
  const std::string per_run = sql(
      "WITH r AS (SELECT id AS run_id, xmin::text AS x FROM runs UNION ALL SELECT run_id, xmin::text FROM positions "
      "UNION ALL SELECT run_id, xmin::text FROM samples UNION ALL SELECT run_id, xmin::text FROM calibrations "
      "UNION ALL SELECT run_id, xmin::text FROM certificates UNION ALL SELECT run_id, xmin::text FROM encoder_readings "
      "UNION ALL SELECT run_id, xmin::text FROM events WHERE run_id IS NOT NULL) "
      "SELECT string_agg(n::text, ',' ORDER BY run_id) FROM (SELECT run_id, count(DISTINCT x) AS n FROM r GROUP BY run_id) k");
  EXPECT_EQ(per_run, "1,1,1,1,1,1");
  EXPECT_EQ(sql("SELECT count(DISTINCT xmin::text) FROM runs"), "6");
  EXPECT_EQ(sql("SELECT count(*) FROM runs r WHERE EXISTS (SELECT 1 FROM samples s WHERE s.run_id = r.id "
                "AND s.xmin::text <> r.xmin::text)"),
            "0");
}

/// (unit, certificate id) -> the status verify printed for it (below).
std::map<std::pair<std::string, std::string>, std::string> statuses(const std::string& out);

TEST_F(LineSync, ASweepRunArrivesWithItsOwnTruthsAndEncoderReadingsAndItsCertificateVerifies) {
  const auto file = dir_ / "sweep.db";
  RunId swept = 0;
  std::size_t own_truths = 0, readings = 0;
  {
    auto store = RunStore::open(file);
    test::record_station_run(store, "st-s", UnitRun{"STOPGO", Verdict::pass, 0.1, true, 2, {1, 2, 3}, 140, nullptr});
    UnitRun u;
    u.serial = "SWEPT";
    u.seed = 141;
    u.samples_per_position = 4;
    u.signed_certificate = true;
    u.sweep = true;
    swept = test::record_station_run(store, "st-s", u);
    for (const auto& p : store.positions(swept)) {
      readings += p.encoder_readings.size();
      for (const auto& s : p.samples) own_truths += s.truth_deg ? 1 : 0;
    }
  }
  ASSERT_GT(own_truths, 0u);
  ASSERT_GT(readings, 0u);
  const auto synced = cli({"sync", "--db", file.string(), "--pg", conninfo_});
  ASSERT_EQ(synced.exit_code, 0) << synced.out << synced.err;

  const auto store = RunStore::open_read_only(file);
  const auto line = pg::LineStore::connect(conninfo_);
  const auto here = line.unit_run("SWEPT");
  ASSERT_TRUE(here);
  test::expect_same_record(read_run_record(store, swept), *here);  // truths and encoder readings exactly
  EXPECT_EQ(sql("SELECT count(*) FROM samples WHERE truth_heading_deg IS NOT NULL"), std::to_string(own_truths));
  EXPECT_EQ(sql("SELECT count(*) FROM samples WHERE (truth_heading_deg IS NULL) <> (truth_roll_deg IS NULL)"), "0");
  EXPECT_EQ(sql("SELECT count(*) FROM encoder_readings"), std::to_string(readings));
  EXPECT_EQ(sql("SELECT sum(encoder_reading_count) FROM runs"), std::to_string(readings));
  // The stop-and-go run has no truths of its own and no readings.
  const auto stop_go = line.unit_run("STOPGO");
  ASSERT_TRUE(stop_go);
  for (const auto& p : stop_go->positions) {
    EXPECT_TRUE(p.encoder_readings.empty());
    for (const auto& s : p.samples) EXPECT_FALSE(s.truth_deg);
  }

  const auto pub = dir_ / "st-s.pub";
  test::write_bytes(pub, test::station_test_key().public_key().pem());
  const auto verified = cli({"verify", "--pg", conninfo_, "--unit", "SWEPT", "--trust", pub.string()});
  EXPECT_EQ(verified.exit_code, 0) << verified.out << verified.err;
  const std::pair<std::string, std::string> key{"SWEPT", std::to_string(store.run_certificate(swept)->id)};
  EXPECT_EQ(statuses(verified.out)[key], "OK") << verified.out;
  const auto page = cli({"report", "--pg", conninfo_, "--unit", "SWEPT", "--output", (dir_ / "SWEPT.html").string()});
  EXPECT_EQ(page.exit_code, 0) << page.err;

  // A reading lost behind the line store's back: the run is incomplete.
  sql("ALTER TABLE encoder_readings DISABLE TRIGGER USER; DELETE FROM encoder_readings WHERE ctid = "
      "(SELECT min(ctid) FROM encoder_readings)");
  const auto incomplete = cli({"verify", "--pg", conninfo_});
  EXPECT_EQ(incomplete.exit_code, 3) << incomplete.out;
  EXPECT_NE(incomplete.out.find(fmt::format("{} of {} encoder readings", readings - 1, readings)), std::string::npos)
      << incomplete.out;
}

TEST_F(LineSync, AVersionTwoLineStoreIsMigratedAndKeepsItsRuns) {
  const auto a = station("st-a", 2, 150);
  ASSERT_EQ(cli({"sync", "--db", a.string(), "--pg", conninfo_}).exit_code, 0);
  // Back to version 2 as it was: the samples keyed by their position and ordinal, no truths of
  // their own, no encoder readings.
  sql("DROP TABLE encoder_readings; ALTER TABLE runs DROP COLUMN encoder_reading_count; DROP INDEX samples_by_run; "
      "ALTER TABLE samples DROP COLUMN truth_heading_deg, DROP COLUMN truth_pitch_deg, DROP COLUMN truth_roll_deg; "
      "ALTER TABLE samples ADD PRIMARY KEY (run_id, phase, idx, ordinal); UPDATE compass_line_store SET version = 2");
  const auto reader = cli({"verify", "--pg", conninfo_});
  EXPECT_EQ(reader.exit_code, 1);
  EXPECT_NE(reader.err.find("compass-rig sync migrates it"), std::string::npos) << reader.err;
  {
    auto store = RunStore::open(a);
    UnitRun u;
    u.serial = "SWEPT-LATER";
    u.seed = 152;
    u.sweep = true;
    test::record_station_run(store, "st-a", u);
  }
  const auto r = cli({"sync", "--db", a.string(), "--pg", conninfo_});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_EQ(lines_starting(r.out, "copied "), 1u) << r.out;
  EXPECT_EQ(sql("SELECT version FROM compass_line_store"), std::to_string(pg::kLineSchemaVersion));
  EXPECT_EQ(sql("SELECT count(*) FROM pg_constraint WHERE conrelid = 'samples'::regclass AND contype = 'p'"), "0");
  EXPECT_EQ(sql("SELECT am.amname || ' ' || pg_get_indexdef(i.oid) FROM pg_class i JOIN pg_am am ON am.oid = i.relam "
                "WHERE i.relname = 'samples_by_run'"),
            "btree CREATE INDEX samples_by_run ON public.samples USING btree (run_id)");
  EXPECT_EQ(sql("SELECT count(*) FROM runs WHERE encoder_reading_count > 0"), "1");
  EXPECT_EQ(sql("SELECT count(DISTINCT run_id) FROM samples WHERE truth_heading_deg IS NOT NULL"), "1");
  const auto store = RunStore::open_read_only(a);
  const auto line = pg::LineStore::connect(conninfo_);
  for (const db::Run& run : store.runs()) {
    const auto here = line.unit_run(run.unit_serial);
    ASSERT_TRUE(here) << run.unit_serial;
    test::expect_same_record(read_run_record(store, run.id), *here);
  }
  const auto verified = cli({"verify", "--pg", conninfo_});
  EXPECT_EQ(verified.exit_code, 0) << verified.out << verified.err;
  EXPECT_TRUE(line.incomplete_runs().empty());
}

TEST_F(LineSync, ARerunCopiesNothingTwiceAndARunThatEndedSinceFollows) {
  const auto a = station("st-a", 3, 30);
  RunId running = 0, interrupted = 0;
  {
    auto store = RunStore::open(a);
    running = test::record_unfinished_run(store, "st-a", "R-1", RunState::running);
    interrupted = test::record_unfinished_run(store, "st-a", "I-1", RunState::interrupted);
  }
  const auto first = cli({"sync", "--db", a.string(), "--pg", conninfo_});
  ASSERT_EQ(first.exit_code, 0) << first.err;
  EXPECT_EQ(lines_starting(first.out, "copied "), 3u) << first.out;
  EXPECT_NE(first.out.find("3 runs copied"), std::string::npos) << first.out;
  EXPECT_NE(first.out.find("2 waiting to end"), std::string::npos) << first.out;
  const std::string runs_before = sql("SELECT string_agg(id || ':' || local_run_id, ',' ORDER BY id) FROM runs");
  const std::string samples_before = sql("SELECT count(*) FROM samples");

  const auto again = cli({"sync", "--db", a.string(), "--pg", conninfo_});
  ASSERT_EQ(again.exit_code, 0) << again.err;
  EXPECT_EQ(lines_starting(again.out, "copied "), 0u) << again.out;
  EXPECT_NE(again.out.find("0 runs copied"), std::string::npos) << again.out;
  EXPECT_NE(again.out.find("3 already in the line store"), std::string::npos) << again.out;
  EXPECT_EQ(sql("SELECT string_agg(id || ':' || local_run_id, ',' ORDER BY id) FROM runs"), runs_before);
  EXPECT_EQ(sql("SELECT count(*) FROM samples"), samples_before);

  {
    auto store = RunStore::open(a);
    store.set_run_state(running, RunState::aborted, "operator stop");
    store.set_run_state(interrupted, RunState::running);  // resumed
    Position p;
    p.index = 1;
    p.samples.resize(3);
    store.record_position(interrupted, p);
    store.set_run_state(interrupted, RunState::completed);
  }
  pg::Replicator replicator(conninfo_);
  const auto third = replicator.sync_once(a);
  ASSERT_EQ(third.copied.size(), 2u);
  EXPECT_EQ(third.copied[0].run_id, running);
  EXPECT_EQ(third.copied[0].state, RunState::aborted);
  EXPECT_EQ(third.copied[1].run_id, interrupted);
  EXPECT_EQ(third.copied[1].positions, 2u);  // both, the one before the interruption and after
  EXPECT_TRUE(third.waiting.empty());
  EXPECT_EQ(sql("SELECT count(*) FROM runs"), "5");
  test::expect_line_store_holds(conninfo_, a);
}

TEST_F(LineSync, AReplayAndStationEventsAddedAfterTheCopyFollowByTheirOwnKey) {
  const auto a = dir_ / "replayed.db";
  {
    auto store = RunStore::open(a);
    record_unit(store, "SIM-42", 99);  // a real calibration can be replayed from these samples
  }
  pg::Replicator replicator(conninfo_);
  ASSERT_EQ(replicator.sync_once(a).copied.size(), 1u);
  ASSERT_EQ(cli({"replay", "--db", a.string()}).exit_code, 0);
  {
    auto store = RunStore::open(a);
    store.record_event({0, std::nullopt, 0, EventLevel::info, "operator", "shift change"});
  }
  const auto later = replicator.sync_once(a);
  EXPECT_TRUE(later.copied.empty());
  EXPECT_EQ(later.late_calibrations, 1u);
  EXPECT_EQ(later.late_certificates, 1u);
  EXPECT_GE(later.late_events, 1u);
  EXPECT_EQ(sql("SELECT string_agg(source::text, ',' ORDER BY local_id) FROM certificates"), "run,replay");
  EXPECT_EQ(sql("SELECT count(*) FROM events WHERE run_id IS NULL AND kind = 'operator'"), "1");
  // The line store's copy of the run now equals the station's, replay included.
  const auto store = RunStore::open_read_only(a);
  const auto line = pg::LineStore::connect(conninfo_);
  test::expect_same_record(read_run_record(store, 1), *line.unit_run("SIM-42"));
  const auto nothing = replicator.sync_once(a);
  EXPECT_EQ(nothing.late_calibrations + nothing.late_certificates + nothing.late_events, 0u);
}

TEST_F(LineSync, TwoSyncsOfOneStoreAtOnceCopyEachRunOnce) {
  const auto a = station("st-a", 8, 40);
  std::atomic<std::size_t> copied{0};
  std::vector<std::thread> threads;
  std::vector<std::string> errors(3);
  for (int t = 0; t < 3; ++t)
    threads.emplace_back([&, t] {
      try {
        pg::Replicator r(conninfo_);
        copied += r.sync_once(a).copied.size();
      } catch (const std::exception& e) {
        errors[static_cast<std::size_t>(t)] = e.what();
      }
    });
  for (auto& t : threads) t.join();
  for (const auto& e : errors) EXPECT_EQ(e, "");
  EXPECT_EQ(copied.load(), 8u);
  EXPECT_EQ(sql("SELECT count(*) FROM runs"), "8");
  EXPECT_EQ(sql("SELECT count(*) FROM (SELECT DISTINCT store_id, local_run_id FROM runs) k"), "8");
  test::expect_line_store_holds(conninfo_, a);
}

TEST_F(LineSync, AnOlderStoreWithoutAnIdentityIsMigratedAndCopied) {
  const auto a = station("old", 2, 50);
  test::raw_exec(a, "DROP TRIGGER store_identity_no_delete; DROP TRIGGER store_identity_no_update; "
                    "DROP TABLE store_identity; ALTER TABLE certificates DROP COLUMN marginal; "
                    "ALTER TABLE certificates DROP COLUMN guard_band_deg; DROP TRIGGER encoder_readings_no_update; "
                    "DROP TRIGGER encoder_readings_no_delete; DROP TABLE encoder_readings; "
                    "ALTER TABLE samples DROP COLUMN truth_heading_deg; ALTER TABLE samples DROP COLUMN truth_pitch_deg; "
                    "ALTER TABLE samples DROP COLUMN truth_roll_deg; PRAGMA user_version = 2;");
  EXPECT_EQ(RunStore::open_read_only(a).store_id(), "");
  pg::Replicator replicator(conninfo_);
  const auto report = replicator.sync_once(a);
  EXPECT_EQ(report.copied.size(), 2u);
  EXPECT_EQ(report.store_id.size(), 36u);
  EXPECT_EQ(RunStore::open_read_only(a).schema_version(), kSchemaVersion);
  EXPECT_EQ(RunStore::open_read_only(a).store_id(), report.store_id);
  EXPECT_EQ(replicator.sync_once(a).copied.size(), 0u);  // the identity stays: nothing twice
}

TEST_F(LineSync, ACopiedStoreThatWentItsOwnWayIsRefusedAsAConflict) {
  const auto a = station("st-a", 1, 60);
  const auto b = dir_ / "copy.db";
  std::filesystem::copy_file(a, b);
  {
    auto store = RunStore::open(a);
    test::record_station_run(store, "st-a", UnitRun{"ORIGINAL", Verdict::pass, 0.1, false, 2, {1, 2, 3}, 61, nullptr});
  }
  {
    auto store = RunStore::open(b);
    test::record_station_run(store, "st-a", UnitRun{"IMPOSTOR", Verdict::pass, 0.1, false, 2, {1, 2, 3}, 62, nullptr});
  }
  pg::Replicator replicator(conninfo_);
  EXPECT_EQ(replicator.sync_once(a).copied.size(), 2u);
  try {
    replicator.sync_once(b);
    FAIL() << "a conflicting copy was accepted";
  } catch (const pg::PgError& e) {
    EXPECT_EQ(e.kind(), pg::PgErrorKind::conflict) << e.what();
    EXPECT_FALSE(e.retryable());
    EXPECT_NE(std::string(e.what()).find("share one identity"), std::string::npos) << e.what();
  }
  EXPECT_EQ(sql("SELECT string_agg(unit_serial, ',' ORDER BY local_run_id) FROM runs"), "st-a-U0,ORIGINAL");
}

TEST_F(LineSync, AForeignDatabaseIsRefusedInOneLineAndLeftAsItWas) {
  sql("CREATE TABLE mes_orders (id integer PRIMARY KEY, item text)");
  const auto a = station("st-a", 1, 70);
  const auto r = cli({"sync", "--db", a.string(), "--pg", conninfo_});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_EQ(newlines(r.err), 1u) << r.err;
  EXPECT_NE(r.err.find("1 table(s) of another application"), std::string::npos) << r.err;
  EXPECT_EQ(sql("SELECT string_agg(relname, ',') FROM pg_class WHERE relnamespace = 'public'::regnamespace AND relkind = 'r'"),
            "mes_orders");
  EXPECT_EQ(sql("SELECT count(*) FROM pg_type WHERE typname = 'run_state'"), "0");
  for (const char* cmd : {"report", "verify"}) {
    std::vector<std::string> args = {cmd, "--pg", conninfo_};
    if (std::string(cmd) == "report") args.insert(args.end(), {"--output", (dir_ / "x.html").string()});
    const auto refused = cli(args);
    EXPECT_EQ(refused.exit_code, 1) << cmd;
    EXPECT_NE(refused.err.find("another application"), std::string::npos) << refused.err;
  }
}

TEST_F(LineSync, ANewerLineSchemaIsRefusedByWritersAndReaders) {
  const auto a = station("st-a", 1, 80);
  ASSERT_EQ(cli({"sync", "--db", a.string(), "--pg", conninfo_}).exit_code, 0);
  sql("UPDATE compass_line_store SET version = version + 1");
  {
    auto store = RunStore::open(a);
    test::record_station_run(store, "st-a", UnitRun{"LATER", Verdict::pass, 0.1, false, 2, {1, 2, 3}, 81, nullptr});
  }
  const auto r = cli({"sync", "--db", a.string(), "--pg", conninfo_});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_EQ(newlines(r.err), 1u) << r.err;
  EXPECT_NE(r.err.find("is newer than this compass-rig supports"), std::string::npos) << r.err;
  EXPECT_EQ(sql("SELECT count(*) FROM runs"), "1");
  const auto v = cli({"verify", "--pg", conninfo_});
  EXPECT_EQ(v.exit_code, 1);
  EXPECT_NE(v.err.find("newer"), std::string::npos) << v.err;
}

TEST_F(LineSync, AReaderOnAnEmptyDatabaseSaysSoAndCreatesNothing) {
  const auto r = cli({"report", "--pg", conninfo_, "--output", (dir_ / "line.html").string()});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.err.find("holds no line store yet"), std::string::npos) << r.err;
  EXPECT_FALSE(std::filesystem::exists(dir_ / "line.html"));
  EXPECT_EQ(sql("SELECT count(*) FROM pg_class WHERE relnamespace = 'public'::regnamespace"), "0");
}

TEST_F(LineSync, RecordedRowsCannotBeChangedInTheLineStore) {
  const auto a = station("st-a", 1, 90);
  {
    auto store = RunStore::open(a);
    UnitRun u;
    u.serial = "SWEPT";
    u.sweep = true;
    test::record_station_run(store, "st-a", u);
  }
  ASSERT_EQ(pg::Replicator(conninfo_).sync_once(a).copied.size(), 2u);
  for (const char* change : {"UPDATE samples SET mag_x_ut = 0", "DELETE FROM positions", "UPDATE runs SET state = 'failed'",
                             "DELETE FROM certificates", "UPDATE calibrations SET mag_m00 = 2", "DELETE FROM events",
                             "UPDATE samples SET truth_heading_deg = 0", "UPDATE encoder_readings SET heading_deg = 0",
                             "DELETE FROM encoder_readings", "TRUNCATE encoder_readings", "TRUNCATE samples",
                             "TRUNCATE runs CASCADE"}) {
    try {
      sql(change);
      ADD_FAILURE() << change << " was allowed";
    } catch (const std::runtime_error& e) {
      EXPECT_NE(std::string(e.what()).find("immutable"), std::string::npos) << change << ": " << e.what();
    }
  }
  test::expect_line_store_holds(conninfo_, a);
}

TEST_F(LineSync, AnUnreachableServerIsRetryableAndAnUnknownDatabaseIsNot) {
  const auto a = station("st-a", 1, 100);
  const std::string nowhere = "host=" + (dir_ / "no-server").string() + " port=5432 dbname=x user=postgres";
  try {
    pg::Replicator(nowhere).sync_once(a);
    FAIL() << "connected to nothing";
  } catch (const pg::PgError& e) {
    EXPECT_EQ(e.kind(), pg::PgErrorKind::connection) << e.what();
    EXPECT_TRUE(e.retryable());
    EXPECT_EQ(std::string(e.what()).find('\n'), std::string::npos);
  }
  const auto r = cli({"sync", "--db", a.string(), "--pg", nowhere});
  EXPECT_EQ(r.exit_code, 75);
  EXPECT_EQ(newlines(r.err), 1u) << r.err;
  const std::string unknown = test::shared_server().conninfo("no_such_database");
  try {
    pg::Replicator(unknown).sync_once(a);
    FAIL() << "connected to a database that does not exist";
  } catch (const pg::PgError& e) {
    EXPECT_EQ(e.kind(), pg::PgErrorKind::authentication) << e.what();
    EXPECT_FALSE(e.retryable());
  }
  const auto bad = cli({"sync", "--db", a.string(), "--pg", "host='unterminated"});
  EXPECT_EQ(bad.exit_code, 1);
  EXPECT_NE(bad.err.find("invalid PostgreSQL connection string"), std::string::npos) << bad.err;
}

/// (unit, certificate id) -> the status verify printed for it.
std::map<std::pair<std::string, std::string>, std::string> statuses(const std::string& out) {
  std::map<std::pair<std::string, std::string>, std::string> m;
  std::istringstream lines(out);
  for (std::string line; std::getline(lines, line);) {
    const auto unit = line.find("  unit ");
    const auto run = line.find("  run ", unit);
    const auto cert = line.find("  certificate ", run);
    if (unit == std::string::npos || run == std::string::npos || cert == std::string::npos) continue;
    std::string status = line.substr(0, unit);
    status.erase(status.find_last_not_of(' ') + 1);
    const auto id_at = cert + 14;
    m[{line.substr(unit + 7, run - unit - 7), line.substr(id_at, line.find(' ', id_at) - id_at)}] = status;
  }
  return m;
}

std::string hex_of(const std::string& bytes) {
  std::string out;
  for (unsigned char c : bytes) out += fmt::format("{:02x}", c);
  return out;
}

TEST_F(LineSync, VerifyPgGivesTheStatusesVerifyDbGivesCertificateByCertificate) {
  // One station's key signs; another station's key signs one unit; one unit is unsigned; in the
  // station store one signature is flipped, one verdict flipped behind its signature, and one run
  // given a forged second certificate of its own; then all of it is synced.
  const SigningKey& ours = test::station_test_key();
  const SigningKey other = SigningKey::from_seed(std::string(kEd25519SeedBytes, '\x21'));
  const auto ours_pub = dir_ / "st-a.pub";
  const auto other_pub = dir_ / "st-b.pub";
  test::write_bytes(ours_pub, ours.public_key().pem());
  test::write_bytes(other_pub, other.public_key().pem());
  const auto file = dir_ / "signed.db";
  std::map<std::string, RunId> run_of;
  {
    auto store = RunStore::open(file);
    const auto add = [&](const std::string& serial, bool sign, const SigningKey* key) {
      UnitRun u;
      u.serial = serial;
      u.seed = 300 + run_of.size();
      u.samples_per_position = 1;
      u.signed_certificate = sign;
      u.key = key;
      run_of[serial] = test::record_station_run(store, "st-a", u);
    };
    add("VALID", true, nullptr);
    add("UNSIGNED", false, nullptr);
    add("OTHER-KEY", true, &other);
    add("FLIPPED-SIG", true, nullptr);
    add("FLIPPED-VERDICT", true, nullptr);
    add("DUPLICATED", true, nullptr);
  }
  {
    const auto store = RunStore::open_read_only(file);
    std::string sig = *store.run_certificate(run_of["FLIPPED-SIG"])->signature;
    sig[10] = static_cast<char>(sig[10] ^ 0x01);
    test::raw_exec(file, fmt::format("DROP TRIGGER certificates_no_update; DROP TRIGGER certificates_one_per_run; "
                                     "UPDATE certificates SET signature = x'{}' WHERE run_id = {}; "
                                     "UPDATE certificates SET verdict = 'fail' WHERE run_id = {}; "
                                     "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, "
                                     "rms_error_deg, mean_error_deg, samples_sha256, detail_json, source, created_utc_ms) "
                                     "SELECT run_id, calibration_id, 'pass', limit_deg, 0.01, 0.01, 0.0, samples_sha256, "
                                     "'{{}}', 'run', created_utc_ms + 1 FROM certificates WHERE run_id = {};",
                                     hex_of(sig), run_of["FLIPPED-SIG"], run_of["FLIPPED-VERDICT"], run_of["DUPLICATED"]));
  }
  ASSERT_EQ(cli({"sync", "--db", file.string(), "--pg", conninfo_}).exit_code, 0);
  ASSERT_EQ(sql("SELECT count(*) FROM certificates WHERE signature IS NOT NULL"), "5");

  using Statuses = std::map<std::pair<std::string, std::string>, std::string>;
  const auto both = [&](std::vector<std::string> extra) {
    std::vector<std::string> db_args = {"verify", "--db", file.string()}, pg_args = {"verify", "--pg", conninfo_};
    db_args.insert(db_args.end(), extra.begin(), extra.end());
    pg_args.insert(pg_args.end(), extra.begin(), extra.end());
    const auto d = cli(db_args);
    const auto p = cli(pg_args);
    EXPECT_EQ(d.exit_code, p.exit_code) << d.out << p.out << p.err;
    EXPECT_EQ(statuses(d.out), statuses(p.out)) << d.out << "\n" << p.out;
    EXPECT_NE(p.out.find("  station st-a (line run "), std::string::npos) << p.out;
    return std::pair(p.exit_code, statuses(p.out));
  };
  const std::string forged = "7";  // a fresh store: runs 1-6 with certificates 1-6, then the forged one
  const auto id = [&](const std::string& serial) { return std::to_string(run_of[serial]); };

  // Without --trust: rows, payloads and samples; who signed is not checked.
  const auto [plain_exit, plain] = both({});
  EXPECT_EQ(plain_exit, 3);
  EXPECT_EQ(plain, (Statuses{{{"VALID", id("VALID")}, "OK"},
                             {{"UNSIGNED", id("UNSIGNED")}, "UNSIGNED"},
                             {{"OTHER-KEY", id("OTHER-KEY")}, "OK"},
                             {{"FLIPPED-SIG", id("FLIPPED-SIG")}, "OK"},
                             {{"FLIPPED-VERDICT", id("FLIPPED-VERDICT")}, "SIGNATURE INVALID"},
                             {{"DUPLICATED", id("DUPLICATED")}, "OK"},
                             {{"DUPLICATED", forged}, "DUPLICATE"}}));
  // With this station's key: the other key is untrusted, the flipped signature invalid, and an
  // unsigned certificate fails.
  const auto [trusted_exit, trusted] = both({"--trust", ours_pub.string()});
  EXPECT_EQ(trusted_exit, 3);
  EXPECT_EQ(trusted.at({"VALID", id("VALID")}), "OK");
  EXPECT_EQ(trusted.at({"UNSIGNED", id("UNSIGNED")}), "UNSIGNED");
  EXPECT_EQ(trusted.at({"OTHER-KEY", id("OTHER-KEY")}), "UNTRUSTED KEY");
  EXPECT_EQ(trusted.at({"FLIPPED-SIG", id("FLIPPED-SIG")}), "SIGNATURE INVALID");
  EXPECT_EQ(trusted.at({"FLIPPED-VERDICT", id("FLIPPED-VERDICT")}), "SIGNATURE INVALID");
  EXPECT_EQ(trusted.at({"DUPLICATED", forged}), "DUPLICATE");
  // Both stations' keys: the other station's certificate verifies too.
  EXPECT_EQ(both({"--trust", ours_pub.string(), "--trust", other_pub.string()}).second.at({"OTHER-KEY", id("OTHER-KEY")}),
            "OK");
  // The exit code per unit: an unknown key passes without --trust and fails with it; an
  // unsigned certificate likewise; a valid one passes both ways.
  EXPECT_EQ(both({"--unit", "OTHER-KEY"}).first, 0);
  EXPECT_EQ(both({"--unit", "OTHER-KEY", "--trust", ours_pub.string()}).first, 3);
  EXPECT_EQ(both({"--unit", "UNSIGNED"}).first, 0);
  EXPECT_EQ(both({"--unit", "UNSIGNED", "--trust", ours_pub.string()}).first, 3);
  EXPECT_EQ(both({"--unit", "VALID", "--trust", ours_pub.string()}).first, 0);

  // A signature changed in the line store itself (not in the station's) is found there.
  sql("ALTER TABLE certificates DISABLE TRIGGER USER; UPDATE certificates SET signature = "
      "set_byte(signature, 19, get_byte(signature, 19) # 1) WHERE local_id = " + id("VALID") + "; "
      "ALTER TABLE certificates ENABLE TRIGGER USER");
  const auto tampered = cli({"verify", "--pg", conninfo_, "--unit", "VALID", "--trust", ours_pub.string()});
  EXPECT_EQ(tampered.exit_code, 3);
  EXPECT_EQ(statuses(tampered.out).at({"VALID", id("VALID")}), "SIGNATURE INVALID") << tampered.out;
  EXPECT_NE(tampered.out.find("does not verify"), std::string::npos) << tampered.out;
  EXPECT_EQ(cli({"verify", "--db", file.string(), "--unit", "VALID", "--trust", ours_pub.string()}).exit_code, 0);
}

TEST_F(LineSync, ExportPgCarriesTheSignedPayloadAndSignatureACustomerChecks) {
  const auto a = station("st-a", 2, 400);  // its first unit signed, the second not
  ASSERT_EQ(cli({"sync", "--db", a.string(), "--pg", conninfo_}).exit_code, 0);
  const auto store = RunStore::open_read_only(a);
  const Certificate mine = *store.run_certificate(store.latest_run("st-a-U0")->id);
  const PublicKey& key = test::station_test_key().public_key();
  // The certified units table: the signature (hex) and the payload (base64) of the signed one
  // verify with the station's public key; the unsigned one has empty columns.
  const auto table = cli({"export", "--pg", conninfo_, "--format", "csv", "--units", "all"});
  ASSERT_EQ(table.exit_code, 0) << table.err;
  std::istringstream lines(table.out);
  std::string header, first, second;
  std::getline(lines, header);
  std::getline(lines, first);
  std::getline(lines, second);
  const auto split = [](const std::string& line) {
    std::vector<std::string> v;
    std::string field;
    std::istringstream in(line);
    while (std::getline(in, field, ',')) v.push_back(field);
    if (!line.empty() && line.back() == ',') v.emplace_back();
    return v;
  };
  const auto h = split(header);
  const auto col = [&](const std::string& name) {
    return static_cast<std::size_t>(std::find(h.begin(), h.end(), name) - h.begin());
  };
  ASSERT_LT(col("payload_base64"), h.size());
  const auto r0 = split(first), r1 = split(second);
  ASSERT_EQ(r0.size(), h.size());
  ASSERT_EQ(r1.size(), h.size());
  EXPECT_EQ(r0[col("serial")], "st-a-U0");
  EXPECT_EQ(r0[col("signature_hex")], hex_of(*mine.signature));
  EXPECT_EQ(r0[col("key_fingerprint")], key.fingerprint());
  const auto payload = base64_decode(r0[col("payload_base64")]);
  ASSERT_TRUE(payload);
  EXPECT_EQ(*payload, *mine.payload);
  EXPECT_TRUE(key.verify(*payload, *mine.signature));
  EXPECT_EQ(r1[col("serial")], "st-a-U1");
  EXPECT_EQ(r1[col("signature_hex")], "");
  EXPECT_EQ(r1[col("payload_base64")], "");
  // One unit's JSON from the line store: the payload verbatim and the base64 signature, as the
  // station's own export gives them.
  const auto line_json = cli({"export", "--pg", conninfo_, "--unit", "st-a-U0", "--format", "json"});
  const auto station_json = cli({"export", "--db", a.string(), "--unit", "st-a-U0", "--format", "json"});
  ASSERT_EQ(line_json.exit_code, 0) << line_json.err;
  ASSERT_EQ(station_json.exit_code, 0) << station_json.err;
  const auto j = nlohmann::json::parse(line_json.out);
  const auto k = nlohmann::json::parse(station_json.out);
  EXPECT_EQ(j["certificate"]["signing"], "ed25519");
  EXPECT_EQ(j["certificate"]["payload"], *mine.payload);
  EXPECT_EQ(j["certificate"]["signature"], base64_encode(*mine.signature));
  EXPECT_EQ(j["certificate"]["key_fingerprint"], key.fingerprint());
  EXPECT_EQ(j["certificate"], k["certificate"]);
  const auto unsigned_json = cli({"export", "--pg", conninfo_, "--unit", "st-a-U1", "--format", "json"});
  ASSERT_EQ(unsigned_json.exit_code, 0) << unsigned_json.err;
  EXPECT_EQ(nlohmann::json::parse(unsigned_json.out)["certificate"]["signing"], "unsigned");
}

}  // namespace
}  // namespace compass::db
