// Where the paths of a station configuration lead: every relative path written in the file
// ([schedule]/[verify] file, [store] db and report_dir) is relative to the file's directory,
// whatever the current directory; a configuration path that is not a file is refused.
#include <unistd.h>

#include <algorithm>
#include <filesystem>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "compass/rig/cli.hpp"
#include "config/toml_reader.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

namespace fs = std::filesystem;

TEST(ConfigPaths, RelativePathsInTheFileAreRelativeToItsDirectory) {
  TempDir dir;
  fs::create_directories(dir.path / "conf");
  std::ofstream(dir.path / "conf" / "verify.csv") << kVerifyCsv;
  std::ofstream(dir.path / "conf" / "station.toml") << "[verify]\nfile = \"verify.csv\"\n"
                                                      "[store]\ndb = \"runs/line.db\"\nreport_dir = \"reports\"\n";
  const fs::path cwd = fs::current_path();
  fs::current_path(dir.path);  // the file is named relative to here: conf/station.toml
  StationConfig c;
  EXPECT_NO_THROW(c = load_station_config("conf/station.toml"));
  fs::current_path(cwd);
  EXPECT_EQ(c.db_path, fs::path("conf/runs/line.db"));
  EXPECT_EQ(c.report_dir, fs::path("conf/reports"));
  EXPECT_EQ(c.verify.positions.size(), 18u);

  // Absolute paths stay as written; without [store] db the default is in the current directory.
  std::ofstream(dir.path / "conf" / "absolute.toml") << "[store]\ndb = \"/srv/rig/line.db\"\nreport_dir = \"/srv/rig/r\"\n";
  const StationConfig a = load_station_config(dir.path / "conf" / "absolute.toml");
  EXPECT_EQ(a.db_path, fs::path("/srv/rig/line.db"));
  EXPECT_EQ(a.report_dir, fs::path("/srv/rig/r"));
  std::ofstream(dir.path / "conf" / "empty.toml") << "";
  const StationConfig e = load_station_config(dir.path / "conf" / "empty.toml");
  EXPECT_EQ(e.db_path, fs::path("compass-rig.db"));
  EXPECT_TRUE(e.report_dir.empty());
}

TEST(ConfigPaths, ADirectoryIsNotAConfiguration) {
  TempDir dir;
  try {
    load_station_config(dir.path);
    ADD_FAILURE() << "a directory was read as a configuration";
  } catch (const config::ConfigError& e) {
    EXPECT_EQ(std::string(e.what()), dir.path.string() + ": is a directory, not a configuration file");
  }
  // Through the command line: one line, exit 1, no store created.
  std::vector<std::string> args{"compass-rig", "run", "--config", dir.path.string(), "--unit", "SN1",
                                "--db", (dir.path / "x.db").string()};
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  ::testing::internal::CaptureStderr();
  const int code = run_cli(static_cast<int>(argv.size()), argv.data());
  const std::string err = ::testing::internal::GetCapturedStderr();
  EXPECT_EQ(code, 1);
  EXPECT_EQ(err, "compass-rig: " + dir.path.string() + ": is a directory, not a configuration file\n");
  EXPECT_FALSE(fs::exists(dir.path / "x.db"));
  EXPECT_THROW(load_station_config(dir.path / "missing.toml"), config::ConfigError);
}

}  // namespace
}  // namespace compass::rig::test
