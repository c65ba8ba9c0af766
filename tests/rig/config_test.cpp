// Station configuration: strict TOML reading, defaults, schedules and the travel check.
#include <filesystem>
#include <fstream>
#include <string>

#include <gtest/gtest.h>

#include "compass/rig/station_config.hpp"
#include "config/toml_reader.hpp"

namespace compass::rig {
namespace {

using config::ConfigError;

std::string error_of(const std::string& text) {
  try {
    (void)parse_station_config(text, "station.toml");
  } catch (const ConfigError& e) {
    return e.what();
  }
  return "(no error)";
}

bool starts_with(const std::string& s, const std::string& prefix) { return s.rfind(prefix, 0) == 0; }

struct TempDir {
  std::filesystem::path path;
  TempDir() {
    path = std::filesystem::temp_directory_path() /
           ("compass-config-test-" + std::to_string(::getpid()) + "-" + std::to_string(counter()++));
    std::filesystem::create_directories(path);
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path, ec);
  }
  static int& counter() {
    static int c = 0;
    return c;
  }
  std::filesystem::path write(const std::string& name, const std::string& text) const {
    std::ofstream(path / name) << text;
    return path / name;
  }
};

TEST(StationConfig, EmptyFileGivesTheDocumentedDefaults) {
  const StationConfig c = parse_station_config("", "station.toml");
  EXPECT_EQ(c.station_id, "line1-st1");
  EXPECT_EQ(c.turntable.link.transport, "tcp");
  EXPECT_EQ(c.turntable.link.host, "127.0.0.1");
  EXPECT_EQ(c.turntable.link.port, 1502);
  EXPECT_EQ(c.turntable.link.unit_id, 1);
  EXPECT_EQ(c.encoder.link.unit_id, 2);
  EXPECT_EQ(c.encoder.counts_per_rev, 4194304u);
  EXPECT_EQ(c.compass.port, "/dev/ttyUSB0");
  EXPECT_EQ(c.compass.baud, 115200);
  EXPECT_EQ(c.schedule.preset, "paper46");
  EXPECT_EQ(c.schedule.positions.size(), 46u);
  EXPECT_EQ(c.schedule.samples_per_position, 10);
  EXPECT_EQ(c.verify.preset, "level36+tilt30");
  EXPECT_EQ(c.verify.positions.size(), 60u);
  EXPECT_DOUBLE_EQ(c.max_heading_error_deg, 0.5);
  EXPECT_DOUBLE_EQ(c.north_offset_deg, 0.0);
  EXPECT_EQ(c.method, "automatic");
  EXPECT_LE(c.turntable.heartbeat_period_ms, 500);
}

TEST(StationConfig, ReadsTheInterfaceKeys) {
  const StationConfig c = parse_station_config(R"(
[station]
id = "line2-st4"
[turntable]
transport = "tcp"
host = "10.0.0.5"
port = 5020
unit_id = 3
[encoder]
transport = "rtu"
device = "/dev/ttyS3"
baud = 38400
parity = "N"
unit_id = 9
counts_per_rev = 1048576
[compass]
port = "tcp://10.0.0.6:4001"
baud = 57600
[schedule]
preset = "paper46"
samples_per_position = 4
[verify]
preset = "level36"
[limits]
max_heading_error_deg = 0.3
[site]
north_offset_deg = -2.5
)",
                                               "station.toml");
  EXPECT_EQ(c.station_id, "line2-st4");
  EXPECT_EQ(c.turntable.link.host, "10.0.0.5");
  EXPECT_EQ(c.turntable.link.port, 5020);
  EXPECT_EQ(c.turntable.link.unit_id, 3);
  EXPECT_EQ(c.encoder.link.transport, "rtu");
  EXPECT_EQ(c.encoder.link.device, "/dev/ttyS3");
  EXPECT_EQ(c.encoder.link.baud, 38400);
  EXPECT_EQ(c.encoder.link.parity, 'N');
  EXPECT_EQ(c.encoder.link.unit_id, 9);
  EXPECT_EQ(c.encoder.counts_per_rev, 1048576u);
  EXPECT_EQ(c.compass.port, "tcp://10.0.0.6:4001");
  EXPECT_EQ(c.compass.baud, 57600);
  EXPECT_EQ(c.schedule.samples_per_position, 4);
  EXPECT_EQ(c.verify.positions.size(), 36u);
  EXPECT_DOUBLE_EQ(c.max_heading_error_deg, 0.3);
  EXPECT_DOUBLE_EQ(c.north_offset_deg, -2.5);
}

TEST(StationConfig, WrongTypeNamesFileSectionAndKey) {
  const std::string e = error_of("[turntable]\nport = \"abc\"\n");
  EXPECT_TRUE(starts_with(e, "station.toml: [turntable] port: expected an integer in 1..65535, got \"abc\"")) << e;
  EXPECT_EQ(e.find('\n'), std::string::npos);
}

TEST(StationConfig, OutOfRangeNamesTheKey) {
  EXPECT_TRUE(starts_with(error_of("[turntable]\nport = 70000\n"), "station.toml: [turntable] port: expected an integer in 1..65535, got 70000"));
  EXPECT_TRUE(starts_with(error_of("[schedule]\nsamples_per_position = 0\n"),
                          "station.toml: [schedule] samples_per_position: expected an integer in 1..10000, got 0"));
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_heading_error_deg = -1\n"),
                          "station.toml: [limits] max_heading_error_deg: expected a number in 0..180, got -1"));
  EXPECT_TRUE(starts_with(error_of("[turntable]\nheartbeat_period_ms = 1500\n"),
                          "station.toml: [turntable] heartbeat_period_ms: expected an integer in 20..500"));
  EXPECT_TRUE(starts_with(error_of("[turntable]\ntransport = \"udp\"\n"),
                          "station.toml: [turntable] transport: expected one of \"tcp\", \"rtu\", got \"udp\""));
  EXPECT_TRUE(starts_with(error_of("[calibration]\nmethod = \"magic\"\n"), "station.toml: [calibration] method: expected one of"));
}

TEST(StationConfig, AGuardBandIsFixedOrPredictedAndOnlyEverOneOfThem) {
  EXPECT_EQ(parse_station_config("", "station.toml").guard_band.kind, GuardBandConfig::Kind::none);
  const StationConfig fixed = parse_station_config("[limits]\nmax_heading_error_deg = 0.5\nguard_band_deg = 0.05\n", "s.toml");
  EXPECT_EQ(fixed.guard_band.kind, GuardBandConfig::Kind::fixed);
  EXPECT_EQ(fixed.guard_band.fixed_deg, 0.05);
  const StationConfig predicted = parse_station_config("[limits]\nguard_band = \"predicted\"\nguard_band_sigmas = 3\n", "s.toml");
  EXPECT_EQ(predicted.guard_band.kind, GuardBandConfig::Kind::predicted);
  EXPECT_EQ(predicted.guard_band.sigmas, 3.0);
  EXPECT_EQ(parse_station_config("[limits]\nguard_band = \"predicted\"\n", "s.toml").guard_band.sigmas, 2.0);
  EXPECT_EQ(error_of("[limits]\nguard_band_deg = 0.1\nguard_band = \"predicted\"\n"),
            "station.toml: [limits] guard_band: give either guard_band_deg or guard_band = \"predicted\", not both (line 3)");
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_heading_error_deg = 0.5\nguard_band_deg = 0.6\n"),
                          "station.toml: [limits] guard_band_deg: expected a number in 0..0.5, got 0.6"));
  EXPECT_TRUE(starts_with(error_of("[limits]\nguard_band = \"half\"\n"),
                          "station.toml: [limits] guard_band: expected one of \"predicted\", got \"half\""));
  EXPECT_EQ(error_of("[limits]\nguard_band_sigmas = 2\n"),
            "station.toml: [limits] guard_band_sigmas: applies only with guard_band = \"predicted\" (line 2)");
}

TEST(StationConfig, LimitsBeyondThePeakAreOptionalAndRecordedInTheEffectiveConfigurationOnlyWhenSet) {
  const StationConfig none = parse_station_config("", "s.toml");
  EXPECT_FALSE(none.limits.any());
  EXPECT_EQ(to_toml(none).find("max_rms_error_deg"), std::string::npos);
  EXPECT_EQ(to_toml(none).find("max_hard_iron_uT"), std::string::npos);
  const StationConfig c = parse_station_config("[limits]\nmax_rms_error_deg = 0.2\nmax_sample_error_deg = 1.5\n"
                                               "max_field_residual_uT = 0.4\nmax_dip_spread_deg = 0.3\nmax_hard_iron_uT = 40\n",
                                               "s.toml");
  EXPECT_EQ(c.limits.max_rms_error_deg, 0.2);
  EXPECT_EQ(c.limits.max_sample_error_deg, 1.5);
  EXPECT_EQ(c.limits.max_field_residual_uT, 0.4);
  EXPECT_EQ(c.limits.max_dip_spread_deg, 0.3);
  EXPECT_EQ(c.limits.max_hard_iron_uT, 40.0);
  const StationConfig again = parse_station_config(to_toml(c), "s.toml");
  EXPECT_EQ(again.limits.max_rms_error_deg, 0.2);
  EXPECT_EQ(again.limits.max_sample_error_deg, 1.5);
  EXPECT_EQ(again.limits.max_field_residual_uT, 0.4);
  EXPECT_EQ(again.limits.max_dip_spread_deg, 0.3);
  EXPECT_EQ(again.limits.max_hard_iron_uT, 40.0);
  const StationConfig one = parse_station_config("[limits]\nmax_dip_spread_deg = 0.3\n", "s.toml");
  EXPECT_TRUE(one.limits.any());
  EXPECT_FALSE(one.limits.max_rms_error_deg.has_value());
  EXPECT_FALSE(one.limits.max_hard_iron_uT.has_value());

  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_dip_spread_deg = -1\n"),
                          "station.toml: [limits] max_dip_spread_deg: expected a number in 0..90, got -1"));
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_rms_error_deg = 200\n"),
                          "station.toml: [limits] max_rms_error_deg: expected a number in 0..180, got 200"));
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_sample_error_deg = \"big\"\n"),
                          "station.toml: [limits] max_sample_error_deg: expected a number"));
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_field_residual_uT = nan\n"),
                          "station.toml: [limits] max_field_residual_uT: expected a number in 0..1000"));
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_hard_iron_uT = 1e9\n"),
                          "station.toml: [limits] max_hard_iron_uT: expected a number in 0..10000, got "));
  for (const char* bad : {"[limits]\nmax_dip_spread_deg = -1\n", "[limits]\nmax_hard_iron_uT = [1]\n"}) {
    const std::string e = error_of(bad);
    EXPECT_EQ(e.find('\n'), std::string::npos) << e;
  }
  EXPECT_TRUE(starts_with(error_of("[limits]\nmax_rms_error_dg = 0.2\n"), "station.toml: [limits] max_rms_error_dg: unknown key"));
}

TEST(StationConfig, UnknownKeysAndSectionsAreErrors) {
  const std::string key = error_of("[turntable]\nprot = 1502\n");
  EXPECT_TRUE(starts_with(key, "station.toml: [turntable] prot: unknown key")) << key;
  const std::string section = error_of("[turntabel]\nport = 1502\n");
  EXPECT_TRUE(starts_with(section, "station.toml: [turntabel]: unknown section")) << section;
  const std::string top = error_of("port = 1502\n");
  EXPECT_TRUE(starts_with(top, "station.toml: port: unknown key")) << top;
}

TEST(StationConfig, SyntaxErrorNamesFileAndLine) {
  const std::string e = error_of("[station]\nid = \"a\"\nport = = 3\n");
  EXPECT_TRUE(starts_with(e, "station.toml:3: TOML syntax error")) << e;
}

TEST(StationConfig, SchedulePositionOutsideTravelIsRefused) {
  const std::string e = error_of("[turntable]\npitch_min_deg = -60\npitch_max_deg = 60\n");
  EXPECT_TRUE(starts_with(e, "station.toml: [schedule] preset: position 1 (heading 6, pitch -90, roll 0) is outside the turntable travel"))
      << e;
  const std::string v = error_of("[turntable]\npitch_min_deg = -20\n[schedule]\npreset = \"level36\"\n[verify]\npreset = \"three-axis\"\n");
  EXPECT_NE(v.find("is outside the turntable travel"), std::string::npos) << v;
}

TEST(StationConfig, InvertedTravelIsRefused) {
  EXPECT_TRUE(starts_with(error_of("[turntable]\npitch_min_deg = 30\npitch_max_deg = 10\n"),
                          "station.toml: [turntable] pitch_max_deg: must be at least pitch_min_deg"));
}

TEST(StationConfig, VerificationMustNotReuseCalibrationPositions) {
  const std::string e = error_of("[verify]\npreset = \"paper46\"\n");
  EXPECT_TRUE(starts_with(e, "station.toml: [verify] preset: position 1")) << e;
  EXPECT_NE(e.find("also a calibration position"), std::string::npos);
}

TEST(StationConfig, PresetAndFileTogetherAreRefused) {
  EXPECT_TRUE(starts_with(error_of("[schedule]\npreset = \"paper46\"\nfile = \"p.csv\"\n"),
                          "station.toml: [schedule] file: give either preset or file, not both"));
}

TEST(StationConfig, SameUnitIdOnOneServerIsRefused) {
  EXPECT_NE(error_of("[encoder]\nunit_id = 1\n").find("[encoder] unit_id"), std::string::npos);
}

TEST(StationConfig, PositionsFileRelativeToTheConfiguration) {
  TempDir dir;
  dir.write("verify.csv", "heading_deg,pitch_deg,roll_deg\n15,0,0\n# comment\n375,30,0\n-45,-30,0\n");
  const auto cfg = dir.write("station.toml", "[verify]\nfile = \"verify.csv\"\nsamples_per_position = 2\n");
  const StationConfig c = load_station_config(cfg);
  ASSERT_EQ(c.verify.positions.size(), 3u);
  EXPECT_DOUBLE_EQ(c.verify.positions[1].heading_deg, 15.0);  // wrapped into [0, 360)
  EXPECT_DOUBLE_EQ(c.verify.positions[1].pitch_deg, 30.0);
  EXPECT_DOUBLE_EQ(c.verify.positions[2].heading_deg, 315.0);
  EXPECT_EQ(c.verify.samples_per_position, 2);
}

TEST(StationConfig, BadPositionsFileNamesFileAndLine) {
  TempDir dir;
  const auto csv = dir.write("p.csv", "heading_deg,pitch_deg\n10,0\n20,abc\n");
  try {
    (void)read_positions_csv(csv);
    FAIL() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_EQ(std::string(e.what()), csv.string() + ":3: pitch_deg: expected a number, got \"abc\"");
  }
  const auto outside = dir.write("o.csv", "heading_deg,pitch_deg,roll_deg\n10,95,0\n");
  const auto cfg = dir.write("s.toml", "[verify]\nfile = \"o.csv\"\n");
  try {
    (void)load_station_config(cfg);
    FAIL() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("[verify] file: position 1 (heading 10, pitch 95, roll 0) is outside"),
              std::string::npos)
        << e.what();
  }
}

TEST(StationConfig, APositionsFileIsARegularFile) {
  TempDir dir;
  // A FIFO or /dev/zero would never end (reading forever or waiting for a writer).
  for (const char* path : {"/dev/zero", "/dev/null"}) {
    const std::string e = error_of(std::string("[verify]\nfile = \"") + path + "\"\n");
    EXPECT_EQ(e, std::string(path) + ": not a regular file, not a positions file") << e;
  }
  std::filesystem::create_directories(dir.path / "d");
  const auto cfg = dir.write("s.toml", "[verify]\nfile = \"d\"\n");
  try {
    (void)load_station_config(cfg);
    FAIL() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_EQ(std::string(e.what()), (dir.path / "d").string() + ": is a directory, not a positions file");
  }
}

TEST(StationConfig, MessagesQuoteWhatTheFileHoldsOnOneLine) {
  // A quoted key may hold a line break; a value, anything: the message stays one line.
  const std::string key = error_of("[turntable]\n\"a\\nb\\u001b[31m\" = 1\n");
  EXPECT_EQ(key, "station.toml: [turntable] \"a\\nb\\u001b[31m\": unknown key (line 2)");
  const std::string section = error_of("[\"x\\ry\"]\nz = 1\n");
  EXPECT_EQ(section, "station.toml: [\"x\\ry\"]: unknown section (line 1)");
  const std::string value = error_of("[turntable]\ntransport = \"tcp\\n" + std::string(200, 'x') + "\"\n");
  EXPECT_EQ(value.find('\n'), std::string::npos) << value;
  EXPECT_NE(value.find("got \"tcp\\n" + std::string(76, 'x') + "...\""), std::string::npos) << value;
}

TEST(StationConfig, NonAsciiTextIsKeptInStringsAndRefusedElsewhere) {
  // toml++ 3.3 classifies a non-ASCII character where whitespace may stand with a table that
  // reaches __builtin_unreachable (found by fuzzing): such text never reaches it.
  const StationConfig c = parse_station_config(
      "[station]\nid = \"Pr\xc3\xbc" "fstand-\xd0\x99\"\n"
      "description = \"\"\"\nZweiter\xe2\x80\x83Stand \\\n   \xc2\xa7 \"\"\"\n"
      "operator = 'J\xc3\xb6rg' # Pr\xc3\xbc" "fer \xd0\x99\n",
      "station.toml");
  EXPECT_EQ(c.station_id, "Pr\xc3\xbc" "fstand-\xd0\x99");
  EXPECT_EQ(c.station_description, "Zweiter\xe2\x80\x83Stand \xc2\xa7 ");
  EXPECT_EQ(c.operator_name, "J\xc3\xb6rg");
  EXPECT_EQ(error_of("[station]\nid = \"a\" \xd0\x99\n"),
            "station.toml:2: TOML syntax error: a non-ASCII character outside a string or comment");
  EXPECT_EQ(error_of("[station]\n\xd0\x99 = 1\n"),
            "station.toml:2: TOML syntax error: a non-ASCII character outside a string or comment");
  EXPECT_EQ(error_of("[station]\nid = \"a\xff\"\n"), "station.toml:2: TOML syntax error: invalid UTF-8 in a string");
}

TEST(StationConfig, EffectiveConfigurationReadsBackTheSame) {
  StationConfig c = parse_station_config("[turntable]\nport = 1600\nsettle_time_ms = 123\nin_position_window_deg = 0.02\n"
                                         "[site]\nnorth_offset_deg = 1.25\n[calibration]\nmethod = \"cia\"\n",
                                         "a.toml");
  const std::string text = to_toml(c);
  const StationConfig back = parse_station_config(text, "effective.toml");
  EXPECT_EQ(back.turntable.link.port, 1600);
  EXPECT_EQ(back.turntable.settle_time_ms, 123);
  EXPECT_DOUBLE_EQ(back.turntable.in_position_window_deg, 0.02);
  EXPECT_DOUBLE_EQ(back.north_offset_deg, 1.25);
  EXPECT_EQ(back.method, "cia");
  const std::string again = to_toml(back);
  EXPECT_EQ(again.substr(again.find('\n')), text.substr(text.find('\n')));  // all but the "from" comment
}

TEST(StationConfig, CompassPlausibilityLimitsHaveDefaultsAndAreRead) {
  const drivers::PlausibilityLimits d = parse_station_config("", "station.toml").compass.plausibility;
  EXPECT_DOUBLE_EQ(d.max_abs_mag_uT, 10000.0);
  EXPECT_DOUBLE_EQ(d.max_abs_accel_mps2, 1000.0);
  EXPECT_DOUBLE_EQ(d.min_temperature_c, -100.0);
  EXPECT_DOUBLE_EQ(d.max_temperature_c, 200.0);
  const StationConfig c = parse_station_config(
      "[compass]\nmax_abs_mag_uT = 2000\nmax_abs_accel_mps2 = 200.5\nmin_temperature_c = -40\nmax_temperature_c = 85\n",
      "station.toml");
  const StationConfig back = parse_station_config(to_toml(c), "effective.toml");
  for (const StationConfig* k : {&c, &back}) {
    EXPECT_DOUBLE_EQ(k->compass.plausibility.max_abs_mag_uT, 2000.0);
    EXPECT_DOUBLE_EQ(k->compass.plausibility.max_abs_accel_mps2, 200.5);
    EXPECT_DOUBLE_EQ(k->compass.plausibility.min_temperature_c, -40.0);
    EXPECT_DOUBLE_EQ(k->compass.plausibility.max_temperature_c, 85.0);
  }
  EXPECT_TRUE(starts_with(error_of("[compass]\nmax_abs_mag_uT = 0\n"),
                          "station.toml: [compass] max_abs_mag_uT: expected a number in 1..1000000, got 0"))
      << error_of("[compass]\nmax_abs_mag_uT = 0\n");
  EXPECT_TRUE(starts_with(error_of("[compass]\nmin_temperature_c = 50\nmax_temperature_c = 40\n"),
                          "station.toml: [compass] max_temperature_c: must be above min_temperature_c (50), got 40"));
}

TEST(TomlReader, TypedGettersCheckTypesAndRecordKnownKeys) {
  auto doc = config::TomlDocument::parse_string("[sim]\nscale = 20\nname = \"x\"\nfast = true\nextra = 1\n[sim.compass]\nrate = 2.5\n",
                                                "sim.toml");
  auto s = doc.section("sim");
  EXPECT_DOUBLE_EQ(s.get_double("scale", 1.0, 1.0, 100.0), 20.0);  // integers are numbers
  EXPECT_EQ(s.get_string("name", ""), "x");
  EXPECT_TRUE(s.get_bool("fast", false));
  EXPECT_EQ(s.get_int("absent", 7, 0, 10), 7);
  auto sub = s.subsection("compass");
  EXPECT_DOUBLE_EQ(sub.get_double("rate", 1.0, 0.0, 10.0), 2.5);
  sub.check_unknown();
  try {
    s.check_unknown();
    FAIL() << "extra not reported";
  } catch (const ConfigError& e) {
    EXPECT_TRUE(starts_with(e.what(), "sim.toml: [sim] extra: unknown key")) << e.what();
  }
  try {
    (void)s.get_bool("name", false);
    FAIL();
  } catch (const ConfigError& e) {
    EXPECT_TRUE(starts_with(e.what(), "sim.toml: [sim] name: expected true or false, got \"x\"")) << e.what();
  }
}

}  // namespace
}  // namespace compass::rig

namespace compass::rig {
namespace {

TEST(StationConfig, SweepKeysHaveDocumentedDefaultsAndAreWrittenBack) {
  const StationConfig d = parse_station_config("", "station.toml");
  EXPECT_EQ(d.schedule.mode, "stop-and-go");
  EXPECT_FALSE(d.schedule.sweep());
  EXPECT_EQ(d.schedule.sweep_pitches_deg, (std::vector<double>{-40.0, 0.0, 40.0}));
  EXPECT_DOUBLE_EQ(d.schedule.sweep_rate_deg_s, 20.0);
  EXPECT_FALSE(d.compass.latency_ms.has_value());

  const StationConfig c = parse_station_config(
      "[compass]\nlatency_ms = 25\n[schedule]\nmode = \"sweep\"\nsweep_pitches_deg = [-30, 0, 0, 30.5]\n"
      "sweep_rate_deg_s = 12.5\n",
      "station.toml");
  EXPECT_TRUE(c.schedule.sweep());
  EXPECT_EQ(c.schedule.sweep_pitches_deg, (std::vector<double>{-30.0, 0.0, 0.0, 30.5}));
  EXPECT_DOUBLE_EQ(c.schedule.sweep_rate_deg_s, 12.5);
  ASSERT_TRUE(c.compass.latency_ms.has_value());
  EXPECT_DOUBLE_EQ(*c.compass.latency_ms, 25.0);
  const StationConfig back = parse_station_config(to_toml(c), "effective.toml");
  EXPECT_EQ(back.schedule.mode, "sweep");
  EXPECT_EQ(back.schedule.sweep_pitches_deg, c.schedule.sweep_pitches_deg);
  EXPECT_DOUBLE_EQ(back.schedule.sweep_rate_deg_s, 12.5);
  EXPECT_EQ(back.compass.latency_ms, c.compass.latency_ms);

  // a slower table lowers the default rate with it
  const StationConfig slow = parse_station_config("[turntable]\nmax_rate_deg_per_s = 8\n", "station.toml");
  EXPECT_DOUBLE_EQ(slow.schedule.sweep_rate_deg_s, 8.0);
}

TEST(StationConfig, SweepKeysOutOfBoundsAreOneLineErrorsWithTheirLine) {
  EXPECT_EQ(error_of("[schedule]\nmode = \"spin\"\n").find("station.toml: [schedule] mode: expected one of"), 0u);
  EXPECT_EQ(error_of("[schedule]\nsweep_rate_deg_s = 30\n"),
            "station.toml: [schedule] sweep_rate_deg_s: must be at most the table's heading rate limit (20 deg/s: "
            "[turntable] max_rate_deg_per_s and heading_rate_deg_per_s), got 30 (line 2)");
  EXPECT_NE(error_of("[turntable]\nheading_rate_deg_per_s = 10\n[schedule]\nsweep_rate_deg_s = 15\n")
                .find("heading rate limit (10 deg/s"),
            std::string::npos);
  EXPECT_EQ(error_of("[schedule]\nsweep_rate_deg_s = 0\n").find("station.toml: [schedule] sweep_rate_deg_s: expected"), 0u);
  EXPECT_EQ(error_of("[schedule]\n\nsweep_pitches_deg = [0]\n"),
            "station.toml: [schedule] sweep_pitches_deg: expected at least 2 rings (the directions alternate, so both "
            "are turned), got 1 (line 3)");
  EXPECT_EQ(error_of("[turntable]\npitch_max_deg = 30\n[schedule]\npreset = \"level36\"\nsweep_pitches_deg = [0, 40]\n"
                     "[verify]\npreset = \"three-axis\"\n"),
            "station.toml: [schedule] sweep_pitches_deg: ring 2 at pitch 40 is outside the turntable travel: pitch "
            "-90..30 (line 5)");
  EXPECT_EQ(error_of("[schedule]\nsweep_pitches_deg = [0, \"a\"]\n").find("station.toml: [schedule] sweep_pitches_deg: "
                                                                          "expected an array of numbers"),
            0u);
  EXPECT_NE(error_of("[turntable]\nheading_min_deg = -270\nheading_max_deg = 270\n[schedule]\nmode = \"sweep\"\n")
                .find("[schedule] mode: the sweep turns the heading axis through whole turns"),
            std::string::npos);
  EXPECT_EQ(error_of("[compass]\nlatency_ms = -1\n").find("station.toml: [compass] latency_ms: expected"), 0u);
  EXPECT_EQ(error_of("[verify]\nmode = \"sweep\"\n").find("station.toml: [verify] mode: unknown key"), 0u)
      << error_of("[verify]\nmode = \"sweep\"\n");
}

}  // namespace
}  // namespace compass::rig
