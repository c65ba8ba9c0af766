// End to end on the simulated rig through the real drivers (Modbus TCP on loopback, a pty),
// with real SQLite files in a temporary directory.
#include <cmath>
#include <fstream>
#include <future>
#include <iterator>
#include <sstream>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <sqlite3.h>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/io_context.hpp>

#include "compass/db/record_writer.hpp"
#include "compass/rig/station/engine.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

using namespace std::chrono_literals;

TEST(StationRun, GoodUnitPassesWithACompleteRecord) {
  TestRig t;
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  ASSERT_TRUE(r.verdict.has_value());
  EXPECT_EQ(*r.verdict, db::Verdict::pass);
  EXPECT_LT(r.peak_error_deg, t.config.max_heading_error_deg);
  EXPECT_GT(r.peak_error_deg, 0.0);
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  // The unit holds the calibration that was stored.
  const auto held = t.rig->compass().stored_calibration();
  ASSERT_TRUE(held.has_value());
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto cal = store.calibrations(r.run_id).at(0);
  for (int k = 0; k < 9; ++k) EXPECT_NEAR(held->numbers[k], cal.mag_matrix[static_cast<std::size_t>(k)], 1e-6);
  EXPECT_NE(log.str().find("PASS"), std::string::npos);
}

TEST(StationRun, ReportDirGetsTheJsonSummaryAndTheHtmlCertificate) {
  TestRig t;
  t.config.report_dir = t.dir.path / "reports";
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  const auto stem = t.config.report_dir / ("SIM-0001-run" + std::to_string(r.run_id));
  std::ifstream json_in(stem.string() + ".json");
  const auto summary = nlohmann::json::parse(json_in);
  EXPECT_EQ(summary.at("verdict"), "pass");
  EXPECT_EQ(summary.at("run_id"), r.run_id);
  std::ifstream html_in(stem.string() + ".html");
  const std::string html((std::istreambuf_iterator<char>(html_in)), std::istreambuf_iterator<char>());
  EXPECT_NE(html.find("<span class=\"verdict pass\">PASS</span>"), std::string::npos);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const std::string sha = store.samples_sha256(r.run_id);
  EXPECT_NE(html.find("matches: the certificate rests on the recorded samples"), std::string::npos);
  EXPECT_NE(html.find(sha), std::string::npos);
  std::size_t rows = 0;
  for (auto at = html.find("<tr class=\"position\">"); at != std::string::npos; at = html.find("<tr class=\"position\">", at + 1))
    ++rows;
  EXPECT_EQ(rows, store.positions(r.run_id, db::Phase::verification).size());
  EXPECT_NE(html.find(">certificate<"), std::string::npos);  // the certificate's own event is listed
}

TEST(StationRun, ACompletedRunWhoseReportCannotBeWrittenNeverSuggestsResume) {
  TestRig t;
  t.dir.write("not-a-directory", "x");
  t.config.report_dir = t.dir.path / "not-a-directory" / "reports";
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  EXPECT_EQ(r.exit_code, kExitError);
  EXPECT_NE(r.message.find("is complete (PASS), but its report could not be written"), std::string::npos) << r.message;
  EXPECT_EQ(r.message.find("--resume"), std::string::npos) << r.message;
  ASSERT_TRUE(r.verdict.has_value());
  EXPECT_EQ(*r.verdict, db::Verdict::pass);
  expect_complete_run(t.config.db_path, r.run_id, t.config);
}

TEST(StationRun, TightLimitFailsWithTheFailVerdict) {
  TestRig t;
  t.config.max_heading_error_deg = 0.001;
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitFail) << r.message << "\n" << log.str();
  ASSERT_TRUE(r.verdict.has_value());
  EXPECT_EQ(*r.verdict, db::Verdict::fail);
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  EXPECT_EQ(store.certificates(r.run_id).at(0).verdict, db::Verdict::fail);
}

TEST(StationRun, WrongUnitIsRefusedBeforeAnythingMoves) {
  TestRig t("SIM-0042");
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  EXPECT_EQ(r.exit_code, kExitError);
  EXPECT_NE(r.message.find("is SIM-0042"), std::string::npos) << r.message;
  EXPECT_NE(r.message.find("not SIM-0001"), std::string::npos) << r.message;
  EXPECT_EQ(t.rig->modbus_server().counters().commands, 0u);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  EXPECT_TRUE(store.runs().empty());
}

TEST(StationRun, ModbusDropTimeoutAndBusyAreRecoveredFrom) {
  TestRig t;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 8; }, 60s));
  // A read's connection is dropped (function 4: status or encoder), not the heartbeat's, whose
  // writes would otherwise take the drop on a busy machine as often as not.
  t.rig->modbus_server().drop_connection_after(3, 4);
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 20; }, 60s));
  t.rig->modbus_server().set_no_reply(2);
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 35; }, 60s));
  t.rig->modbus_server().set_exception(6, 3);  // server device busy
  const RunResult r = future.get();
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  EXPECT_TRUE(has_event(t.config.db_path, r.run_id, "connection_lost"));
  EXPECT_TRUE(has_event(t.config.db_path, r.run_id, "reconnect"));
  EXPECT_TRUE(has_event(t.config.db_path, r.run_id, "retry"));
}

TEST(StationRun, EstopStopsTheRunUntilClearedThenItContinues) {
  TestRig t;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 15; }, 60s));
  t.rig->world().set_estop(true);
  ASSERT_TRUE(wait_until([&] { return has_event_any(t.config.db_path, "fault"); }, 30s));
  const std::uint64_t commands = t.rig->world().commands_taken();
  EXPECT_FALSE(wait_until([&] { return t.rig->world().commands_taken() > commands + 1; }, 300ms))
      << "the controller went on while the e-stop was pressed";
  t.rig->world().set_estop(false);
  const RunResult r = future.get();
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  EXPECT_TRUE(has_event(t.config.db_path, r.run_id, "fault"));
  EXPECT_TRUE(has_event(t.config.db_path, r.run_id, "fault_cleared"));
}

TEST(StationRun, SerialSilenceAndDisconnectReopenThePort) {
  TestRig t;
  t.config.compass.port = t.rig->compass().port_path();  // the stable symlink
  t.config.compass.sample_timeout_ms = 400;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  t.rig->compass().silence_for(1000ms);
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 30; }, 60s));
  t.rig->compass().disconnect_now();
  const RunResult r = future.get();
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  EXPECT_TRUE(has_event(t.config.db_path, r.run_id, "serial"));
  EXPECT_GE(t.rig->compass().counters().disconnects, 1u);
}

TEST(StationRun, ACleanEndDisarmsTheHeartbeat) {
  TestRig t;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 5; }, 60s));
  EXPECT_NE(read_holding_register(t.rig->modbus_port(), 1, 8), 0) << "armed while the run goes";
  const RunResult r = future.get();
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  EXPECT_EQ(read_holding_register(t.rig->modbus_port(), 1, 8), 0) << "the heartbeat register after the run";
  EXPECT_FALSE(t.rig->world().table_status().moving);
}

TEST(StationRun, WhatTheSerialLineDropsIsRecordedAsCountsPerPhase) {
  TestRig t("SIM-0001", [](drivers::sim::SimRigConfig& sc) {
    sc.compass.faults.bad_checksum_rate = 0.05;
    sc.compass.faults.garbage_rate = 0.05;
    sc.compass.faults.absurd_rate = 0.05;
  });
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  std::vector<std::string> details;
  for (const db::Event& e : store.events(r.run_id)) {
    if (e.kind == "dropped_sentences") details.push_back(e.detail);
  }
  ASSERT_EQ(details.size(), 2u) << "one event per phase";
  EXPECT_EQ(details[0].rfind("calibration: ", 0), 0u) << details[0];
  EXPECT_EQ(details[1].rfind("verification: ", 0), 0u) << details[1];
  for (const std::string& d : details) {
    EXPECT_NE(d.find("bad_checksum "), std::string::npos) << d;
    EXPECT_NE(d.find("implausible "), std::string::npos) << d;
  }
  for (const db::Position& p : store.positions(r.run_id)) {
    for (const db::Sample& x : p.samples) EXPECT_LT(std::abs(x.mag_raw_uT[0]), 1e4);
  }
}

TEST(StationRun, ATableThatFaultsOnEveryMoveStopsResumableAndTheRunResumes) {
  TestRig t;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  // A stalled axis: every fault clears, and the next move faults again (following error).
  t.rig->world().set_stall(true);
  const bool ended = future.wait_for(120s) == std::future_status::ready;
  t.rig->world().set_stall(false);  // lets a run that did not give up finish
  ASSERT_TRUE(ended) << "the run kept clearing a table that faults on every move";
  const RunResult r = future.get();
  EXPECT_EQ(r.exit_code, kExitAborted) << r.message;
  EXPECT_NE(r.message.find("table fault 2 (following error) at each of 3 attempts"), std::string::npos) << r.message;
  EXPECT_NE(r.message.find("--resume"), std::string::npos) << r.message;
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    EXPECT_EQ(store.run(r.run_id)->state, db::RunState::interrupted);
  }
  std::ostringstream again;
  const RunResult resumed = run_quietly(t.config, "SIM-0001", again, true);
  ASSERT_EQ(resumed.exit_code, kExitPass) << resumed.message << "\n" << again.str();
  EXPECT_EQ(resumed.run_id, r.run_id);
  expect_complete_run(t.config.db_path, r.run_id, t.config);
}

TEST(StationRun, ATableThatStopsAnsweringAbortsResumableWithinTheReconnectTimeout) {
  TestRig t;
  t.config.turntable.reconnect_timeout_s = 2;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  // Connections are accepted, requests never answered: reconnecting succeeds every time, yet
  // no request completes.
  t.rig->modbus_server().set_no_reply_for(600s);
  const bool ended = future.wait_for(60s) == std::future_status::ready;
  t.rig->modbus_server().clear_faults();  // lets a run that did not give up finish
  ASSERT_TRUE(ended) << "the run kept reconnecting to a table that never answers";
  const RunResult r = future.get();
  EXPECT_EQ(r.exit_code, kExitAborted) << r.message;
  EXPECT_NE(r.message.find("no completed request"), std::string::npos) << r.message;
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  EXPECT_EQ(store.run(r.run_id)->state, db::RunState::interrupted);
  int retries = 0;
  int lost = 0;
  for (const db::Event& e : store.events(r.run_id)) {
    retries += e.kind == "retry" ? 1 : 0;
    lost += e.kind == "connection_lost" ? 1 : 0;
  }
  EXPECT_LE(retries, 2 * t.config.turntable.link.retries);  // one outage: the retries once per link
  EXPECT_LE(lost, 2);
  EXPECT_GE(lost, 1);
}

TEST(StationRun, ATransientDeviceFailureOfAReadIsRetried) {
  TestRig t;
  t.config.encoder.link.backoff_initial_ms = 300;  // a wide window to lift the fault in
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  const std::uint64_t before = t.rig->modbus_server().counters().exceptions;
  // Every encoder read answers with exception 4 (server device failure) until lifted.
  t.rig->modbus_server().set_exception_on_register(2, 6, 4, drivers::sim::RegisterKind::input);
  const bool hit = wait_until([&] { return t.rig->modbus_server().counters().exceptions > before; }, 60s);
  t.rig->modbus_server().clear_faults();
  ASSERT_TRUE(hit);
  const RunResult r = future.get();
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  EXPECT_NE(log.str().find("encoder read: device failure (attempt 1 of"), std::string::npos) << log.str();
}

TEST(StationRun, APersistentDeviceFailureAbortsResumableAndTheRunResumes) {
  TestRig t;
  t.config.encoder.link.retries = 2;
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  t.rig->modbus_server().set_exception_on_register(2, 6, 4, drivers::sim::RegisterKind::input);
  const RunResult r = future.get();
  t.rig->modbus_server().clear_faults();
  EXPECT_EQ(r.exit_code, kExitAborted) << r.message << "\n" << log.str();
  EXPECT_NE(r.message.find("device failure (Modbus exception 4) after 2 retries"), std::string::npos) << r.message;
  EXPECT_NE(r.message.find("can be continued with --resume"), std::string::npos) << r.message;
  std::size_t samples_before = 0;
  std::size_t positions_before = 0;
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    samples_before = store.sample_count(r.run_id);
    positions_before = store.positions(r.run_id).size();
    ASSERT_GT(positions_before, 0u);
  }
  // A resume under another schedule is refused before the table moves, and leaves the run as
  // it was: its stored positions would not be the schedule's.
  StationConfig other = t.config;
  for (drivers::AxisAngles& p : other.schedule.positions) p.heading_deg = std::fmod(p.heading_deg + 7.0, 360.0);
  const std::uint64_t commands_before = t.rig->world().commands_taken();
  std::ostringstream refused_log;
  const RunResult refused = run_quietly(other, "SIM-0001", refused_log, true);
  EXPECT_EQ(refused.exit_code, kExitError) << refused.message;
  EXPECT_NE(refused.message.find("cannot resume run " + std::to_string(r.run_id)), std::string::npos)
      << refused.message;
  EXPECT_NE(refused.message.find("schedule differs"), std::string::npos) << refused.message;
  EXPECT_NE(refused.message.find("can be continued with --resume"), std::string::npos) << refused.message;
  EXPECT_EQ(t.rig->world().commands_taken(), commands_before) << "the table was commanded";
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    EXPECT_EQ(store.run(r.run_id)->state, db::RunState::interrupted);
    EXPECT_EQ(store.sample_count(r.run_id), samples_before);
    EXPECT_EQ(store.positions(r.run_id).size(), positions_before);
    EXPECT_TRUE(store.calibrations(r.run_id).empty());
  }
  std::ostringstream again;
  const RunResult resumed = run_quietly(t.config, "SIM-0001", again, true);
  ASSERT_EQ(resumed.exit_code, kExitPass) << resumed.message << "\n" << again.str();
  EXPECT_EQ(resumed.run_id, r.run_id);
  expect_complete_run(t.config.db_path, r.run_id, t.config);
}

TEST(StationRun, AStalledStoreDoesNotStarveTheHeartbeat) {
  TestRig t;
  t.config.turntable.heartbeat_period_ms = 100;
  { db::RunStore::open(t.config.db_path); }  // the store exists: another writer's lock stalls every write
  sqlite3* other = nullptr;
  ASSERT_EQ(sqlite3_open(t.config.db_path.c_str(), &other), SQLITE_OK);
  ASSERT_EQ(sqlite3_exec(other, "BEGIN IMMEDIATE", nullptr, nullptr, nullptr), SQLITE_OK);
  std::ostringstream log;
  auto future = std::async(std::launch::async, [&] { return run_quietly(t.config, "SIM-0001", log); });
  // Connected, heartbeat started; the run now waits for the store to begin the run.
  ASSERT_TRUE(wait_until([&] { return t.rig->modbus_server().counters().heartbeats >= 1; }, 60s));
  const std::uint64_t beats = t.rig->modbus_server().counters().heartbeats;
  // The store stays locked longer than the table's 2 s watchdog (and less than the store's 5 s
  // busy timeout): the heartbeat must go on meanwhile.
  EXPECT_FALSE(wait_until([&] { return t.rig->world().table_status().heartbeat_lost; }, 2500ms))
      << "the table lost its heartbeat while the store was stalled";
  EXPECT_GE(t.rig->modbus_server().counters().heartbeats, beats + 5);
  {
    db::RunStore reader = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    EXPECT_TRUE(reader.runs().empty()) << "the store was not stalled";
  }
  ASSERT_EQ(sqlite3_exec(other, "ROLLBACK", nullptr, nullptr, nullptr), SQLITE_OK);
  sqlite3_close(other);
  const RunResult r = future.get();
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  EXPECT_FALSE(has_event(t.config.db_path, r.run_id, "fault")) << log.str();
}

TEST(StationEngine, TwoStationsOnOneIoContextAndOneStoreBothFinish) {
  TestRig a("SIM-0001");
  TestRig b("SIM-0002");
  b.config.station_id = "line1-st2";
  db::RunStore store = db::RunStore::open(a.config.db_path);
  db::RecordWriter writer(store);  // one writer per store, shared by its stations
  std::ostringstream log_a;
  std::ostringstream log_b;
  RunOutput out_a(OutputMode::plain, log_a);
  RunOutput out_b(OutputMode::plain, log_b);
  boost::asio::io_context io;  // one thread for both stations, heartbeats included
  StationEngine station_a(io.get_executor(), a.config, store, writer, out_a);
  StationEngine station_b(io.get_executor(), b.config, store, writer, out_b);
  UnitRequest unit_a;
  unit_a.unit_serial = "SIM-0001";
  UnitRequest unit_b;
  unit_b.unit_serial = "SIM-0002";
  std::optional<RunResult> result_a;
  std::optional<RunResult> result_b;
  boost::asio::co_spawn(io, station_a.run_unit(unit_a), [&](std::exception_ptr e, RunResult r) {
    EXPECT_FALSE(e);
    result_a = r;
  });
  boost::asio::co_spawn(io, station_b.run_unit(unit_b), [&](std::exception_ptr e, RunResult r) {
    EXPECT_FALSE(e);
    result_b = r;
  });
  io.run();
  ASSERT_TRUE(result_a && result_b);
  ASSERT_EQ(result_a->exit_code, kExitPass) << result_a->message << "\n" << log_a.str();
  ASSERT_EQ(result_b->exit_code, kExitPass) << result_b->message << "\n" << log_b.str();
  EXPECT_NE(result_a->run_id, result_b->run_id);
  expect_complete_run(a.config.db_path, result_a->run_id, a.config);
  expect_complete_run(a.config.db_path, result_b->run_id, b.config);
  EXPECT_EQ(store.run(result_b->run_id)->station_id, "line1-st2");
  EXPECT_EQ(read_holding_register(a.rig->modbus_port(), 1, 8), 0);
  EXPECT_EQ(read_holding_register(b.rig->modbus_port(), 1, 8), 0);
}

}  // namespace
}  // namespace compass::rig::test
