// The samples CSV / Calibration JSON files and `compass-rig calibrate`, driven through run_cli().
#include <algorithm>
#include <fstream>
#include <iterator>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include <unistd.h>

#include <fmt/format.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "calibration_io.hpp"
#include "compass/calib/certify.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/rig/cli.hpp"

namespace compass::rig {
namespace {

namespace fs = std::filesystem;

class TempDir {
 public:
  TempDir() {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    path_ = fs::temp_directory_path() /
            ("compass-cal-" + std::to_string(::getpid()) + "-" + info->test_suite_name() + "-" + info->name());
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  fs::path operator/(const std::string& name) const { return path_ / name; }
  std::size_t file_count() const {
    return static_cast<std::size_t>(std::distance(fs::directory_iterator(path_), fs::directory_iterator()));
  }

 private:
  fs::path path_;
};

void write_text(const fs::path& path, const std::string& text) {
  std::ofstream out(path, std::ios::binary);
  out << text;
}

std::string read_text(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

struct CliResult {
  int exit_code;
  std::string out;
  std::string err;
};

CliResult run(std::vector<std::string> args) {
  args.insert(args.begin(), "compass-rig");
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  ::testing::internal::CaptureStdout();
  ::testing::internal::CaptureStderr();
  const int code = run_cli(static_cast<int>(argv.size()), argv.data());
  CliResult r{code, ::testing::internal::GetCapturedStdout(), ::testing::internal::GetCapturedStderr()};
  return r;
}

// Samples of a random model (seeded) on a schedule.
std::vector<calib::Sample> dataset(std::uint64_t seed, double sigma = 0.0, int per_position = 1,
                                   const std::vector<calib::Attitude>& schedule = calib::paper46_schedule()) {
  std::mt19937_64 rng(seed);
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = sigma;
  const calib::SensorErrorModel model = calib::random_error_model(rng, bounds);
  std::vector<calib::Sample> out;
  for (std::size_t p = 0; p < schedule.size(); ++p) {
    for (int k = 0; k < per_position; ++k) {
      const auto r = calib::simulate_reading(model, calib::SiteField{}, schedule[p], sigma > 0.0 ? &rng : nullptr);
      out.push_back({r.mag_uT, r.accel_mps2, schedule[p], static_cast<int>(p)});
    }
  }
  return out;
}

std::string expect_error(const std::string& csv, CsvReadOptions options = {}) {
  std::istringstream in(csv);
  try {
    parse_samples_csv(in, "s.csv", options);
  } catch (const InputError& e) {
    const std::string what = e.what();
    EXPECT_EQ(what.find('\n'), std::string::npos);
    return what;
  }
  ADD_FAILURE() << "no error for:\n" << csv;
  return {};
}

std::string rows(int n, const std::string& row) {
  std::string out;
  for (int i = 0; i < n; ++i) out += row + "\n";
  return out;
}

TEST(SamplesCsv, ReadsColumnsByNameInAnyOrderAndIgnoresExtras) {
  const std::string csv =
      "note,az,ay,ax,mz,my,mx,roll_deg,pitch_deg,heading_deg\n" + rows(6, "a,-9.8,0.1,0.2,40,-3,20,0,30,90") +
      rows(6, "b,-9.7,0.1,0.2,41,-3,20,0,30,120");
  std::istringstream in(csv);
  const SamplesTable t = parse_samples_csv(in, "s.csv");
  ASSERT_EQ(t.samples.size(), 12u);
  EXPECT_TRUE(t.has_truth);
  const calib::Sample& s = t.samples[0];
  EXPECT_EQ(s.mag_raw_uT, Eigen::Vector3d(20.0, -3.0, 40.0));
  EXPECT_EQ(s.accel_raw_mps2, Eigen::Vector3d(0.2, 0.1, -9.8));
  ASSERT_TRUE(s.truth.has_value());
  EXPECT_EQ(s.truth->heading_deg, 90.0);
  EXPECT_EQ(s.truth->pitch_deg, 30.0);
  EXPECT_EQ(t.samples[5].position_index, 0);
  EXPECT_EQ(t.samples[6].position_index, 1);
  EXPECT_EQ(t.lines[0], 2u);
  EXPECT_EQ(t.lines[11], 13u);
}

TEST(SamplesCsv, AngleColumnsAreOptionalForReferenceFreeMethods) {
  const std::string csv = "mx,my,mz,ax,ay,az\n" + rows(10, "20,-3,40,0.2,0.1,-9.8");
  std::istringstream in(csv);
  const SamplesTable t = parse_samples_csv(in, "s.csv", {TruthColumns::if_present, 10});
  EXPECT_FALSE(t.has_truth);
  EXPECT_FALSE(t.samples[0].truth.has_value());
  // Ignored angle columns are never read, whatever they hold.
  std::istringstream junk("heading_deg,mx,my,mz,ax,ay,az\n" + rows(10, "north,20,-3,40,0.2,0.1,-9.8"));
  EXPECT_FALSE(parse_samples_csv(junk, "s.csv", {TruthColumns::ignore, 10}).has_truth);
  EXPECT_NE(expect_error(csv, {TruthColumns::required, 10}).find("s.csv:1: missing column 'heading_deg'"),
            std::string::npos);
}

TEST(SamplesCsv, BadInputNamesFileLineAndProblem) {
  const std::string header = "heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az\n";
  const std::string good = "0,0,0,20,-3,40,0.2,0.1,-9.8";
  EXPECT_EQ(expect_error(header + rows(3, good) + "0,0,0,20,abc,40,0.2,0.1,-9.8\n" + rows(10, good)),
            "s.csv:5: column 'my' is not a number (\"abc\")");
  EXPECT_EQ(expect_error(header + rows(3, good) + "0,0,0,20,,40,0.2,0.1,-9.8\n" + rows(10, good)),
            "s.csv:5: column 'my' is not a number (\"\")");
  EXPECT_EQ(expect_error(header + "0,0,0,20,-3,nan,0.2,0.1,-9.8\n" + rows(10, good)),
            "s.csv:2: column 'mz' is not a finite number (\"nan\")");
  EXPECT_EQ(expect_error(header + rows(2, good) + "0,0,0,inf,-3,40,0.2,0.1,-9.8\n" + rows(10, good)),
            "s.csv:4: column 'mx' is not a finite number (\"inf\")");
  EXPECT_EQ(expect_error(header + rows(2, good) + "0,0,0,1e999,-3,40,0.2,0.1,-9.8\n" + rows(10, good)),
            "s.csv:4: column 'mx' is out of range (\"1e999\")");
  EXPECT_EQ(expect_error(header + rows(6, good) + "0,0,0,20,-3,40,0.2,0.1\n" + rows(10, good)),
            "s.csv:8: expected 9 cells as in the header, found 8");
  EXPECT_EQ(expect_error(header + rows(6, good) + "0,0,0,20,-3,40,0.2,0.1,-9.8,7\n"),
            "s.csv:8: expected 9 cells as in the header, found 10");
  EXPECT_EQ(expect_error(""), "s.csv:1: empty file, expected a header line such as " + std::string(kSamplesCsvHeader));
  EXPECT_EQ(expect_error("\n\n"), "s.csv:2: empty file, expected a header line such as " + std::string(kSamplesCsvHeader));
  EXPECT_EQ(expect_error(header), "s.csv:1: only 0 sample rows, at least 10 needed");
  EXPECT_EQ(expect_error(header + rows(4, good)), "s.csv:5: only 4 sample rows, at least 10 needed");
  EXPECT_NE(expect_error("heading_deg,pitch_deg,roll_deg,mx,mz,ax,ay,az\n" + rows(10, "0,0,0,1,2,3,4,5"))
                .find("s.csv:1: missing column 'my'"),
            std::string::npos);
  EXPECT_EQ(expect_error("mx,my,mz,ax,ay,az,mx\n" + rows(10, "1,2,3,4,5,6,7")),
            "s.csv:1: column 'mx' appears twice in the header");
  EXPECT_EQ(expect_error(header + "0,95,0,20,-3,40,0.2,0.1,-9.8\n" + rows(10, good)),
            "s.csv:2: column 'pitch_deg' is outside [-90, 90] (\"95\")");
}

TEST(SamplesCsv, AcceptsCrLfBomBlankLinesCommentsAndSpaces) {
  const std::string csv = "\xEF\xBB\xBF# exported\r\nmx, my ,mz,ax,ay,az\r\n" + std::string("\r\n") +
                          rows(10, " +20 ,-3,4e1,0.2,0.1,-9.8\r");
  std::istringstream in(csv);
  const SamplesTable t = parse_samples_csv(in, "s.csv");
  ASSERT_EQ(t.samples.size(), 10u);
  EXPECT_EQ(t.samples[9].mag_raw_uT, Eigen::Vector3d(20.0, -3.0, 40.0));
}

TEST(SamplesCsv, WriterRoundTripsLosslessly) {
  const auto samples = dataset(3, 0.002, 2);
  std::istringstream in(format_samples_csv(samples));
  const SamplesTable t = parse_samples_csv(in, "s.csv");
  ASSERT_EQ(t.samples.size(), samples.size());
  for (std::size_t i = 0; i < samples.size(); ++i) {
    EXPECT_EQ(t.samples[i].mag_raw_uT, samples[i].mag_raw_uT);
    EXPECT_EQ(t.samples[i].accel_raw_mps2, samples[i].accel_raw_mps2);
    EXPECT_EQ(t.samples[i].truth->heading_deg, samples[i].truth->heading_deg);
    EXPECT_EQ(t.samples[i].position_index, samples[i].position_index);
  }
}

TEST(CalibrationJson, HasTheContractKeysAndRoundTrips) {
  const auto samples = dataset(4);
  const calib::CalibrationOutcome out = calib::calibrate(samples, calib::Method::reference);
  ASSERT_EQ(out.status, calib::FitStatus::ok) << out.message;
  const nlohmann::json j = calibration_to_json(out.calibration);
  EXPECT_EQ(j["method"], "reference");
  EXPECT_EQ(j["mag"]["matrix"].size(), 3u);
  EXPECT_EQ(j["mag"]["matrix"][1].size(), 3u);
  EXPECT_EQ(j["mag"]["offset"].size(), 3u);
  EXPECT_EQ(j["accel"]["matrix"].size(), 3u);
  EXPECT_EQ(j["accel"]["columns_observed"], nlohmann::json({true, false, true}));
  EXPECT_TRUE(j["quality"].contains("field_magnitude_mean_uT"));
  EXPECT_TRUE(j["quality"].contains("predicted_heading_sigma_deg"));
  EXPECT_TRUE(j["quality"].contains("reference_dip_deg"));  // an extra metric
  EXPECT_EQ(j["mag"]["matrix"][0][2].get<double>(), out.calibration.mag.matrix(0, 2));
  const calib::Calibration back = calibration_from_json(nlohmann::json::parse(j.dump()));
  EXPECT_EQ(back.method, calib::Method::reference);
  EXPECT_EQ(back.mag.matrix, out.calibration.mag.matrix);
  EXPECT_EQ(back.mag.offset_uT, out.calibration.mag.offset_uT);
  EXPECT_EQ(back.accel.matrix, out.calibration.accel.matrix);
  EXPECT_EQ(back.accel.columns_observed, out.calibration.accel.columns_observed);
  EXPECT_EQ(back.quality.samples_used, out.calibration.quality.samples_used);
  EXPECT_THROW(calibration_from_json(nlohmann::json::parse(R"({"method":"cia","mag":{}})")), InputError);
  EXPECT_THROW(calibration_from_json(nlohmann::json::parse(R"({"method":"magic"})")), InputError);
}

TEST(AtomicWrite, ReplacesTheFileAndLeavesNoTemporary) {
  TempDir dir;
  write_file_atomically(dir / "a.json", "first");
  write_file_atomically(dir / "a.json", "second");
  EXPECT_EQ(read_text(dir / "a.json"), "second");
  EXPECT_EQ(dir.file_count(), 1u);
  EXPECT_THROW(write_file_atomically(dir / "missing-dir" / "a.json", "x"), InputError);
  EXPECT_EQ(dir.file_count(), 1u);
}

TEST(CalibrateCommand, EveryMethodWritesTheCalibrationJson) {
  TempDir dir;
  const auto samples = dataset(5, 0.002, 3);
  write_text(dir / "s.csv", format_samples_csv(samples));
  const std::vector<calib::Sample> verify = dataset(5, 0.0, 1, calib::level36_tilt30_schedule());
  for (const std::string method : {"ellipsoid", "cia-linear", "cia", "cia-joint", "reference"}) {
    const fs::path out = dir / (method + ".json");
    const CliResult r =
        run({"calibrate", "--input", (dir / "s.csv").string(), "--method", method, "--output", out.string()});
    ASSERT_EQ(r.exit_code, 0) << method << ": " << r.err;
    EXPECT_TRUE(r.err.empty()) << r.err;
    EXPECT_NE(r.out.find("method " + method), std::string::npos) << r.out;
    const nlohmann::json j = nlohmann::json::parse(read_text(out));
    EXPECT_EQ(j["method"], method);
    EXPECT_EQ(j["samples"]["total"], samples.size());
    const calib::Calibration cal = calibration_from_json(j);
    // Same model, noise-free verification sweep: the reference-free methods within a few
    // degrees (ellipsoid leaves the misalignment), reference within a fraction of a degree.
    const double peak = calib::certify(cal, verify, 0.0, 1.0).errors.peak_abs_deg;
    EXPECT_LT(peak, method == "reference" ? 0.3 : method == "ellipsoid" ? 6.0 : 2.0) << method;
  }
}

TEST(CalibrateCommand, DefaultMethodIsTheBestForTheData) {
  TempDir dir;
  const auto samples = dataset(6, 0.002, 2);
  write_text(dir / "truth.csv", format_samples_csv(samples));
  std::string stripped = "mx,my,mz,ax,ay,az\n";
  for (const auto& s : samples) {
    stripped += fmt::format("{},{},{},{},{},{}\n", s.mag_raw_uT.x(), s.mag_raw_uT.y(), s.mag_raw_uT.z(),
                            s.accel_raw_mps2.x(), s.accel_raw_mps2.y(), s.accel_raw_mps2.z());
  }
  write_text(dir / "free.csv", stripped);
  ASSERT_EQ(run({"calibrate", "-i", (dir / "truth.csv").string(), "-o", (dir / "a.json").string()}).exit_code, 0);
  EXPECT_EQ(nlohmann::json::parse(read_text(dir / "a.json"))["method"], "reference");
  const CliResult r = run({"calibrate", "-i", (dir / "free.csv").string(), "-o", (dir / "b.json").string()});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(read_text(dir / "b.json"))["method"], "cia-joint");
  // The reference method needs the angle columns.
  const CliResult ref =
      run({"calibrate", "-i", (dir / "free.csv").string(), "-m", "reference", "-o", (dir / "c.json").string()});
  EXPECT_NE(ref.exit_code, 0);
  EXPECT_NE(ref.err.find("missing column 'heading_deg'"), std::string::npos) << ref.err;
  EXPECT_FALSE(fs::exists(dir / "c.json"));
}

// --two-axis-table: cia-joint uses roll 0 on two-axis data (quality cia_joint_roll_known 1),
// never on three-axis data (0, rejected), and without the flag it is never used, not even
// from a file whose roll column is missing or all 0.
TEST(CalibrateCommand, TwoAxisTableFlagIsTheOnlyRollKnownSignal) {
  TempDir dir;
  // Both sensors noisy (sigma 0.002 of the field and of g), one sample per position.
  const auto noisy = [](const std::vector<calib::Attitude>& schedule) {
    std::mt19937_64 rng(8);
    calib::ErrorModelBounds bounds;
    bounds.mag_noise_sigma_rel = 0.002;
    bounds.accel_noise_sigma_mps2 = 0.002 * calib::kStandardGravity_mps2;
    const calib::SensorErrorModel model = calib::random_error_model(rng, bounds);
    std::vector<calib::Sample> out;
    for (std::size_t p = 0; p < schedule.size(); ++p) {
      const auto r = calib::simulate_reading(model, calib::SiteField{}, schedule[p], &rng);
      out.push_back({r.mag_uT, r.accel_mps2, schedule[p], static_cast<int>(p)});
    }
    return out;
  };
  write_text(dir / "two.csv", format_samples_csv(noisy(calib::paper46_schedule())));
  write_text(dir / "three.csv", format_samples_csv(noisy(calib::three_axis_schedule())));
  const auto quality = [&](const std::string& input, bool flag) {
    std::vector<std::string> args{"calibrate", "-i", (dir / input).string(), "-m", "cia-joint", "-o",
                                  (dir / "q.json").string()};
    if (flag) args.push_back("--two-axis-table");
    const CliResult r = run(args);
    EXPECT_EQ(r.exit_code, 0) << r.err;
    return nlohmann::json::parse(read_text(dir / "q.json"))["quality"];
  };
  EXPECT_EQ(quality("two.csv", true)["cia_joint_roll_known"], 1.0);
  const nlohmann::json three = quality("three.csv", true);
  EXPECT_EQ(three["cia_joint_roll_known"], 0.0);
  EXPECT_EQ(three["cia_joint_roll_known_rejected"], 1.0);
  EXPECT_FALSE(quality("two.csv", false).contains("cia_joint_roll_known"));
  EXPECT_FALSE(quality("three.csv", false).contains("cia_joint_roll_known"));
}

TEST(CalibrateCommand, BadInputIsOneLineAndLeavesNoOutput) {
  TempDir dir;
  std::string csv = format_samples_csv(dataset(7));
  // Corrupt line 17 (the header is line 1): replace its 5th cell (my).
  std::istringstream in(csv);
  std::string text, l;
  for (int n = 1; std::getline(in, l); ++n) {
    if (n == 17) {
      std::vector<std::string> cells;
      std::stringstream ss(l);
      for (std::string c; std::getline(ss, c, ',');) cells.push_back(c);
      cells[4] = "abc";
      l.clear();
      for (std::size_t i = 0; i < cells.size(); ++i) l += (i ? "," : "") + cells[i];
    }
    text += l + "\n";
  }
  const fs::path bad = dir / "samples.csv";
  write_text(bad, text);
  write_text(dir / "old.json", "previous");
  const CliResult r = run({"calibrate", "--input", bad.string(), "--output", (dir / "old.json").string()});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_EQ(r.err, "compass-rig: " + bad.string() + ":17: column 'my' is not a number (\"abc\")\n");
  EXPECT_EQ(read_text(dir / "old.json"), "previous");
  EXPECT_EQ(dir.file_count(), 2u);

  const CliResult missing = run({"calibrate", "--input", (dir / "nope.csv").string(), "--output", (dir / "x.json").string()});
  EXPECT_EQ(missing.exit_code, 1);
  EXPECT_NE(missing.err.find("nope.csv: cannot open"), std::string::npos) << missing.err;
  EXPECT_EQ(std::count(missing.err.begin(), missing.err.end(), '\n'), 1);

  const CliResult method = run({"calibrate", "-i", bad.string(), "-m", "magic", "-o", (dir / "x.json").string()});
  EXPECT_EQ(method.exit_code, 1);
  EXPECT_NE(method.err.find("unknown method 'magic'"), std::string::npos);
  EXPECT_FALSE(fs::exists(dir / "x.json"));
  EXPECT_NE(run({"calibrate", "-i", bad.string()}).exit_code, 0);
}

TEST(CalibrateCommand, FailedFitIsOneLineWithTheStatus) {
  TempDir dir;
  write_text(dir / "level.csv", format_samples_csv(dataset(8, 0.0, 1, calib::level36_schedule())));
  const CliResult r =
      run({"calibrate", "-i", (dir / "level.csv").string(), "-m", "cia", "-o", (dir / "out.json").string()});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.err.find("calibration failed (degenerate_coverage)"), std::string::npos) << r.err;
  EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1);
  EXPECT_FALSE(fs::exists(dir / "out.json"));
}

// An edited example CSV: one row with mx = 5000 (issue: every method gave ok with a 336 uT
// field, or failed), and a three-axis recording without its roll column (issue: the default
// method chose reference, status ok, 177 deg heading error).
TEST(CalibrateCommand, GrossSpikeIsRejectedAndWrongTruthIsNotTrusted) {
  TempDir dir;
  const fs::path csv = dir / "example.csv";
  ASSERT_EQ(run({"calibrate", "--generate-example", csv.string(), "--seed", "3"}).exit_code, 0);
  std::istringstream in(read_text(csv));
  std::string spiked;
  std::string line;
  for (int n = 1; std::getline(in, line); ++n) {
    if (n == 103) {  // data row 102: replace mx (4th cell)
      std::vector<std::string> cells;
      std::stringstream ss(line);
      for (std::string c; std::getline(ss, c, ',');) cells.push_back(c);
      cells[3] = "5000";
      line.clear();
      for (std::size_t i = 0; i < cells.size(); ++i) line += (i ? "," : "") + cells[i];
    }
    spiked += line + "\n";
  }
  write_text(dir / "spiked.csv", spiked);
  for (const std::string method : {"ellipsoid", "cia-linear", "cia", "cia-joint", "reference"}) {
    const fs::path out = dir / (method + ".json");
    const CliResult r = run({"calibrate", "-i", (dir / "spiked.csv").string(), "-m", method, "-o", out.string()});
    ASSERT_EQ(r.exit_code, 0) << method << ": " << r.err;
    const nlohmann::json j = nlohmann::json::parse(read_text(out));
    EXPECT_NEAR(j["quality"]["field_magnitude_mean_uT"].get<double>(), 50.0, 3.0) << method;
    const auto& lines = j["samples"]["rejected_lines"];
    EXPECT_NE(std::find(lines.begin(), lines.end(), 103), lines.end()) << method << ": " << lines.dump();
  }

  // Three-axis samples written without the roll column: the angles no longer describe them.
  const auto three = dataset(9, 0.002, 10, calib::three_axis_schedule());
  std::string no_roll = "heading_deg,pitch_deg,mx,my,mz,ax,ay,az\n";
  for (const auto& s : three) {
    no_roll += fmt::format("{},{},{},{},{},{},{},{}\n", s.truth->heading_deg, s.truth->pitch_deg, s.mag_raw_uT.x(),
                           s.mag_raw_uT.y(), s.mag_raw_uT.z(), s.accel_raw_mps2.x(), s.accel_raw_mps2.y(),
                           s.accel_raw_mps2.z());
  }
  write_text(dir / "no-roll.csv", no_roll);
  const CliResult ref =
      run({"calibrate", "-i", (dir / "no-roll.csv").string(), "-m", "reference", "-o", (dir / "r.json").string()});
  EXPECT_EQ(ref.exit_code, 1);
  EXPECT_NE(ref.err.find("calibration failed (implausible)"), std::string::npos) << ref.err;
  EXPECT_EQ(std::count(ref.err.begin(), ref.err.end(), '\n'), 1);
  EXPECT_FALSE(fs::exists(dir / "r.json"));
  const CliResult automatic = run({"calibrate", "-i", (dir / "no-roll.csv").string(), "-o", (dir / "a.json").string()});
  ASSERT_EQ(automatic.exit_code, 0) << automatic.err;
  const nlohmann::json a = nlohmann::json::parse(read_text(dir / "a.json"));
  EXPECT_EQ(a["method"], "cia-joint");
  const calib::Calibration cal = calibration_from_json(a);
  const std::vector<calib::Sample> verify = dataset(9, 0.0, 1, calib::level36_tilt30_schedule());
  EXPECT_LT(calib::certify(cal, verify, 0.0, 1.0).errors.peak_abs_deg, 0.5);
}

TEST(CalibrateCommand, GeneratedExampleCalibratesBackToTheTrueModel) {
  TempDir dir;
  const fs::path csv = dir / "example.csv";
  const CliResult gen = run({"calibrate", "--generate-example", csv.string(), "--seed", "42", "--sigma", "0"});
  ASSERT_EQ(gen.exit_code, 0) << gen.err;
  EXPECT_NE(gen.err.find("true mag.offset"), std::string::npos);
  const CliResult cal = run({"calibrate", "-i", csv.string(), "-m", "reference", "-o", (dir / "c.json").string()});
  ASSERT_EQ(cal.exit_code, 0) << cal.err;
  const nlohmann::json j = nlohmann::json::parse(read_text(dir / "c.json"));
  std::mt19937_64 rng(42);
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.0;
  const calib::SensorErrorModel model = calib::random_error_model(rng, bounds);
  const calib::Calibration c = calibration_from_json(j);
  EXPECT_LT((c.mag.offset_uT - model.mag_offset_uT).norm(), 1e-6);
  EXPECT_LT((c.accel.offset_mps2 - model.accel_bias_mps2).norm(), 1e-9);
  EXPECT_EQ(j["samples"]["total"], 460);
  EXPECT_NE(run({"calibrate", "--generate-example", csv.string(), "--schedule", "nope"}).exit_code, 0);
}

// The interface contract: any bad input gives a non-zero exit and a one-line reason on stderr,
// for every subcommand, command-line errors included.
TEST(CompassRigCli, UsageErrorsOfEverySubcommandAreOneLineAndExitOne) {
  const std::vector<std::vector<std::string>> bad = {
      {},
      {"bogus"},
      {"run"},
      {"run", "--config"},
      {"run", "--unit", "SN1"},
      {"export", "--db", "x.db"},
      {"export", "--db", "x.db", "--unit", "U", "--format", "xml"},
      {"replay", "--db", "x.db", "--batch", "0"},
      {"replay", "--db", "x.db", "--tolerance-deg", "-1"},
      {"report", "--db", "x.db"},
      {"verify"},
      {"sim", "--time-scale", "0"},
      {"sim", "--port", "70000"},
      {"demo", "--no-such-flag"},
  };
  for (const auto& args : bad) {
    std::string joined;
    for (const auto& a : args) joined += " " + a;
    const CliResult r = run(args);
    EXPECT_EQ(r.exit_code, 1) << joined;
    EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << joined << ": " << r.err;
    EXPECT_EQ(r.err.rfind("compass-rig", 0), 0u) << joined << ": " << r.err;
  }
  for (const std::vector<std::string>& help : {std::vector<std::string>{"--help"}, {"report", "--help"}, {"--version"}}) {
    const CliResult r = run(help);
    EXPECT_EQ(r.exit_code, 0) << help.back();
    EXPECT_FALSE(r.out.empty()) << help.back();
  }
}

}  // namespace
}  // namespace compass::rig
