// `compass-rig verify`: a certificate matches the samples it rests on until one of them changes.
#include <filesystem>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <sqlite3.h>

#include "compass/db/run_store.hpp"
#include "compass/rig/cli.hpp"
#include "db/test_support.hpp"

namespace compass::rig {
namespace {

namespace fs = std::filesystem;
using db::test::begin_test_run;
using db::test::expected_position;

int run_cli_args(std::vector<std::string> args) {
  args.insert(args.begin(), "compass-rig");
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  return run_cli(static_cast<int>(argv.size()), argv.data());
}

/// A store with one certified run of two positions; returns its path.
fs::path make_certified_store(const db::test::TempDir& dir) {
  const fs::path path = dir / "line.db";
  db::RunStore store = db::RunStore::open(path);
  const db::RunId run = begin_test_run(store);
  store.record_position(run, expected_position(db::Phase::calibration, 0, 5));
  store.record_position(run, expected_position(db::Phase::verification, 0, 5));
  db::Calibration calibration;
  calibration.run_id = run;
  calibration.method = "cia";
  const db::CalibrationId calibration_id = store.store_calibration(calibration);
  db::Certificate certificate;
  certificate.run_id = run;
  certificate.calibration_id = calibration_id;
  certificate.verdict = db::Verdict::pass;
  certificate.limit_deg = 0.5;
  certificate.samples_sha256 = store.samples_sha256(run);
  store.store_certificate(certificate);
  store.set_run_state(run, db::RunState::completed);
  return path;
}

/// What a forger would have to do: remove the guard triggers and rewrite one raw reading.
void tamper_with_one_sample(const fs::path& path) {
  sqlite3* raw = nullptr;
  ASSERT_EQ(sqlite3_open(path.c_str(), &raw), SQLITE_OK);
  char* error = nullptr;
  const int rc = sqlite3_exec(raw,
                              "DROP TRIGGER samples_no_update;"
                              "UPDATE samples SET mag_x_uT = mag_x_uT + 0.001 WHERE ordinal = 0 AND "
                              "position_id = (SELECT min(position_id) FROM samples);",
                              nullptr, nullptr, &error);
  const std::string message = error ? error : "";
  sqlite3_free(error);
  sqlite3_close(raw);
  ASSERT_EQ(rc, SQLITE_OK) << message;
}

TEST(VerifyCommand, AcceptsCertificatesWhoseSamplesAreUnchanged) {
  db::test::TempDir dir;
  const fs::path path = make_certified_store(dir);
  const std::string before = db::test::read_bytes(path);
  EXPECT_EQ(run_cli_args({"verify", "--db", path.string()}), 0);
  EXPECT_EQ(run_cli_args({"verify", "--db", path.string(), "--unit", "U-0001"}), 0);
  EXPECT_EQ(db::test::read_bytes(path), before) << "verify must not modify the store";
}

TEST(VerifyCommand, ReportsACertificateWhoseSamplesWereAltered) {
  db::test::TempDir dir;
  const fs::path path = make_certified_store(dir);
  tamper_with_one_sample(path);
  EXPECT_EQ(run_cli_args({"verify", "--db", path.string()}), 3);
}

TEST(VerifyCommand, RefusesAFileThatIsNotARunStoreWithoutTouchingIt) {
  db::test::TempDir dir;
  const fs::path path = dir / "notes.db";
  db::test::write_bytes(path, "this is not a database\n");
  EXPECT_EQ(run_cli_args({"verify", "--db", path.string()}), 1);
  EXPECT_EQ(db::test::read_bytes(path), "this is not a database\n");
}

TEST(VerifyCommand, RefusesAnUnknownUnit) {
  db::test::TempDir dir;
  const fs::path path = make_certified_store(dir);
  EXPECT_EQ(run_cli_args({"verify", "--db", path.string(), "--unit", "NOPE"}), 1);
}

}  // namespace
}  // namespace compass::rig
