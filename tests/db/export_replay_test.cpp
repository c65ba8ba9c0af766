// `compass-rig export` and `compass-rig replay` end to end on a real store file holding a unit
// recorded from calib's forward model.
#include <sqlite3.h>

#include <fstream>
#include <iostream>
#include <sstream>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/calib/attitude.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/cli.hpp"
#include "recorded_unit.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

/// One completed run of unit SIM-42 with an original certificate that claims FAIL at 9.9 deg.
class RecordedUnit : public ::testing::Test {
 protected:
  void SetUp() override {
    file_ = dir_ / "line.db";
    auto store = RunStore::open(file_);
    run_ = record_unit(store, "SIM-42", 99);
  }

  test::TempDir dir_;
  std::filesystem::path file_;
  RunId run_ = 0;
};

// Many units in small batches go through the reader thread (several batches in flight) and
// must give exactly what one batch gives: the same output, one replayed certificate per run
// with the same figures.
TEST(ReplayManyUnits, SmallBatchesThroughTheReaderMatchOneBatch) {
  test::TempDir dir;
  const auto small_batches = dir / "small.db";
  constexpr int kUnits = 7;
  {
    auto store = RunStore::open(small_batches);
    for (int u = 0; u < kUnits; ++u) record_unit(store, "SIM-" + std::to_string(u), 100 + static_cast<std::uint64_t>(u));
  }
  const auto one_batch = dir / "one.db";
  std::filesystem::copy_file(small_batches, one_batch);
  const auto a = cli({"replay", "--db", small_batches.string(), "--batch", "2"});
  const auto b = cli({"replay", "--db", one_batch.string()});
  ASSERT_EQ(a.exit_code, 0) << a.err;
  ASSERT_EQ(b.exit_code, 0) << b.err;
  EXPECT_NE(a.out.find("replayed 7 run(s): 7 verdict change(s)"), std::string::npos) << a.out;
  EXPECT_EQ(a.out, b.out);
  const auto sa = RunStore::open(small_batches, RunStore::Mode::read_only);
  const auto sb = RunStore::open(one_batch, RunStore::Mode::read_only);
  const auto runs = sa.runs();
  ASSERT_EQ(runs.size(), static_cast<std::size_t>(kUnits));
  for (const auto& run : runs) {
    const auto ca = sa.certificates(run.id);
    const auto cb = sb.certificates(run.id);
    ASSERT_EQ(ca.size(), 2u) << run.unit_serial;  // the original and one replay
    ASSERT_EQ(cb.size(), 2u) << run.unit_serial;
    EXPECT_EQ(ca[1].source, Source::replay);
    EXPECT_EQ(ca[1].verdict, Verdict::pass) << run.unit_serial;
    EXPECT_EQ(ca[1].peak_error_deg, cb[1].peak_error_deg) << run.unit_serial;
    EXPECT_EQ(ca[1].rms_error_deg, cb[1].rms_error_deg) << run.unit_serial;
    EXPECT_EQ(ca[1].samples_sha256, ca[0].samples_sha256) << run.unit_serial;
  }
  EXPECT_NE(cli({"replay", "--db", small_batches.string(), "--batch", "0"}).exit_code, 0);
}

TEST_F(RecordedUnit, ExportCsvIsTheLosslessCalibrationSweepRelativeToMagneticNorth) {
  const auto r = cli({"export", "--db", file_.string(), "--unit", "SIM-42", "--format", "csv"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  std::istringstream in(r.out);
  std::string line;
  std::getline(in, line);
  EXPECT_EQ(line, "heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az");
  const auto positions = RunStore::open(file_, RunStore::Mode::read_only).positions(run_, Phase::calibration);
  std::size_t rows = 0;
  for (const auto& p : positions) {
    for (const auto& s : p.samples) {
      ASSERT_TRUE(std::getline(in, line));
      std::vector<double> v;
      std::stringstream ls(line);
      for (std::string cell; std::getline(ls, cell, ',');) v.push_back(std::stod(cell));
      ASSERT_EQ(v.size(), 9u);
      EXPECT_NEAR(calib::wrap_deg_180(v[0] - (p.truth_heading_deg + kNorthOffsetDeg)), 0.0, 1e-12);
      EXPECT_EQ(v[1], p.truth_pitch_deg);
      for (int k = 0; k < 3; ++k) {
        EXPECT_EQ(v[3 + static_cast<std::size_t>(k)], s.mag_raw_uT[static_cast<std::size_t>(k)]);
        EXPECT_EQ(v[6 + static_cast<std::size_t>(k)], s.accel_raw_mps2[static_cast<std::size_t>(k)]);
      }
      ++rows;
    }
  }
  EXPECT_EQ(rows, 46u * kSamplesPerPosition);
  EXPECT_FALSE(std::getline(in, line)) << "verification samples must not be exported";
}

TEST_F(RecordedUnit, ExportJsonAndCHeaderCarryTheCertificateAndCoefficients) {
  const auto out = dir_ / "cert.json";
  const auto r = cli({"export", "--db", file_.string(), "--unit", "SIM-42", "--format", "json", "--output", out.string()});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const auto j = nlohmann::json::parse(test::read_bytes(out));
  EXPECT_EQ(j["unit"]["serial"], "SIM-42");
  EXPECT_EQ(j["run"]["id"], run_);
  EXPECT_EQ(j["certificate"]["verdict"], "fail");
  EXPECT_EQ(j["certificate"]["peak_error_deg"], 9.9);
  EXPECT_EQ(j["calibration"]["mag"]["offset"][2], 3.0);
  EXPECT_EQ(j["calibration"]["mag"]["matrix"][1][1], 1.0);
  const auto h = cli({"export", "--db", file_.string(), "--unit", "SIM-42", "--format", "c-header"});
  ASSERT_EQ(h.exit_code, 0) << h.err;
  EXPECT_NE(h.out.find("#ifndef COMPASS_CAL_SIM_42_H"), std::string::npos);
  EXPECT_NE(h.out.find("SIM-42"), std::string::npos);
  EXPECT_NE(h.out.find("static const double compass_mag_offset_uT[3] = {1, 2, 3};"), std::string::npos) << h.out;
  EXPECT_NE(h.out.find("#endif"), std::string::npos);
}

TEST_F(RecordedUnit, ExportErrorsAreOneLineAndLeaveNoFile) {
  const auto out = dir_ / "nothing.csv";
  for (const std::vector<std::string>& args :
       {std::vector<std::string>{"export", "--db", file_.string(), "--unit", "NOPE", "--format", "csv", "--output", out.string()},
        std::vector<std::string>{"export", "--db", file_.string(), "--unit", "SIM-42", "--run", "999", "--format", "csv",
                                 "--output", out.string()},
        std::vector<std::string>{"export", "--db", (dir_ / "absent.db").string(), "--unit", "SIM-42", "--format", "csv",
                                 "--output", out.string()}}) {
    const auto r = cli(args);
    EXPECT_EQ(r.exit_code, 1);
    EXPECT_EQ(r.err.rfind("compass-rig: ", 0), 0u) << r.err;
    EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << r.err;
  }
  for (const auto& e : std::filesystem::directory_iterator(dir_.path()))
    EXPECT_EQ(e.path().filename().string().find("nothing"), std::string::npos) << e.path();
  EXPECT_FALSE(std::filesystem::exists(dir_ / "absent.db"));
  // A foreign file is refused and left alone.
  const auto text = dir_ / "notes.txt";
  test::write_bytes(text, "hello\n");
  EXPECT_EQ(cli({"export", "--db", text.string(), "--unit", "SIM-42", "--format", "csv"}).exit_code, 1);
  EXPECT_EQ(test::read_bytes(text), "hello\n");
}

TEST_F(RecordedUnit, ReplayStoresNewRowsAndReportsTheVerdictChange) {
  const auto r = cli({"replay", "--db", file_.string()});
  ASSERT_EQ(r.exit_code, 0) << r.out << r.err;
  EXPECT_NE(r.out.find("SIM-42 run " + std::to_string(run_) + ":"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("verdict FAIL -> PASS"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("peak 9.9000 -> "), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("replayed 1 run(s): 1 verdict change(s)"), std::string::npos) << r.out;
  auto store = RunStore::open(file_, RunStore::Mode::read_only);
  const auto certs = store.certificates(run_);
  ASSERT_EQ(certs.size(), 2u);
  EXPECT_EQ(certs[0].source, Source::run);
  EXPECT_EQ(certs[0].peak_error_deg, 9.9);  // the original is untouched
  EXPECT_EQ(certs[1].source, Source::replay);
  EXPECT_EQ(certs[1].verdict, Verdict::pass);
  EXPECT_LT(certs[1].peak_error_deg, 0.5);
  EXPECT_EQ(certs[1].samples_sha256, store.samples_sha256(run_));
  const auto cal = store.calibration(certs[1].calibration_id);
  ASSERT_TRUE(cal);
  EXPECT_EQ(cal->source, Source::replay);
  EXPECT_EQ(cal->method, "reference");  // the run's own method
  // Replaying again with the same method reproduces the replayed figures exactly.
  const auto again = cli({"replay", "--db", file_.string(), "--unit", "SIM-42"});
  ASSERT_EQ(again.exit_code, 0);
  const auto certs2 = RunStore::open(file_, RunStore::Mode::read_only).certificates(run_);
  ASSERT_EQ(certs2.size(), 3u);
  EXPECT_EQ(certs2[2].peak_error_deg, certs[1].peak_error_deg);
}

TEST_F(RecordedUnit, ReplayDetectsSamplesChangedSinceCertification) {
  ASSERT_NO_FATAL_FAILURE(tamper_with_a_sample(file_));
  const auto r = cli({"replay", "--db", file_.string(), "--unit", "SIM-42"});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.out.find("SAMPLES CHANGED since certification"), std::string::npos) << r.out;
}

TEST_F(RecordedUnit, ReplayRefusesAnUnknownMethodOrUnit) {
  EXPECT_EQ(cli({"replay", "--db", file_.string(), "--method", "magic"}).exit_code, 1);
  EXPECT_EQ(cli({"replay", "--db", file_.string(), "--unit", "NOPE"}).exit_code, 1);
  EXPECT_EQ(RunStore::open(file_, RunStore::Mode::read_only).certificates(run_).size(), 1u);
}

}  // namespace
}  // namespace compass::db
