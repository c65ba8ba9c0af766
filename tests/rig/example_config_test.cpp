// The shipped example (docs/examples/): `compass-rig run --config station.toml` against
// `compass-rig sim --config sim.toml`, both as processes, certifies the simulated unit, with
// the store and the reports where the example's relative paths say (beside the file), and
// only the endpoints changed as docs/examples/README.md says (a free Modbus port, a private
// compass link, so that the test never collides with anything else on the machine).
#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/db/run_store.hpp"
#include "rig_test_support.hpp"

#if !defined(COMPASS_RIG_BINARY) || !defined(COMPASS_SOURCE_DIR)
#error "COMPASS_RIG_BINARY and COMPASS_SOURCE_DIR must be defined"
#endif

namespace compass::rig::test {
namespace {

namespace fs = std::filesystem;

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

/// Replaces every `from` in `text` by `to`; returns how many there were.
int replace_all(std::string& text, const std::string& from, const std::string& to) {
  int n = 0;
  for (auto p = text.find(from); p != std::string::npos; p = text.find(from, p + to.size()), ++n)
    text.replace(p, from.size(), to);
  return n;
}

pid_t spawn(std::vector<std::string> args, const fs::path& cwd, int out_fd, const fs::path& err) {
  const pid_t pid = ::fork();
  if (pid == 0) {
    if (::chdir(cwd.c_str()) != 0) ::_exit(126);
    const int e = ::open(err.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(out_fd, 1);
    ::dup2(e, 2);
    std::string binary = COMPASS_RIG_BINARY;
    std::vector<char*> argv{binary.data()};
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    ::execv(binary.c_str(), argv.data());
    ::_exit(127);
  }
  return pid;
}

int wait_exit(pid_t pid) {
  int status = 0;
  ::waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

TEST(ExampleConfiguration, RunsAgainstTheSimulatorToPass) {
  TempDir dir;
  const fs::path examples = fs::path(COMPASS_SOURCE_DIR) / "docs" / "examples";
  const fs::path station_dir = dir.path / "station";
  fs::create_directories(station_dir);
  fs::copy(examples, station_dir, fs::copy_options::recursive);
  fs::create_directories(dir.path / "elsewhere");
  fs::create_directories(dir.path / "locks");
  ::setenv("COMPASS_RIG_LOCK_DIR", (dir.path / "locks").c_str(), 1);
  const std::string link = (dir.path / "compass-link").string();

  std::string sim = slurp(station_dir / "sim.toml");
  ASSERT_EQ(replace_all(sim, "link_path = \"/tmp/compass-rig-example-compass\"", "link_path = \"" + link + "\""), 1);
  std::ofstream(station_dir / "sim.toml", std::ios::binary | std::ios::trunc) << sim;

  int pipe_fds[2];
  ASSERT_EQ(::pipe(pipe_fds), 0);
  const pid_t sim_pid = spawn({"sim", "--config", (station_dir / "sim.toml").string(), "--port", "0", "--print-json"},
                              dir.path, pipe_fds[1], dir.path / "sim.err");
  ::close(pipe_fds[1]);
  std::string line;
  char c = 0;
  while (::read(pipe_fds[0], &c, 1) == 1 && c != '\n') line += c;  // ready once the line is there
  ::close(pipe_fds[0]);
  const auto ready = nlohmann::json::parse(line, nullptr, false);
  if (ready.is_discarded()) {
    ::kill(sim_pid, SIGKILL);
    wait_exit(sim_pid);
    FAIL() << "sim did not start: " << line << slurp(dir.path / "sim.err");
  }
  EXPECT_EQ(ready["compass_pty"], link);
  EXPECT_EQ(ready["compass_serial"], "SIM-0001");
  const int port = ready["modbus"]["port"].get<int>();

  std::string station = slurp(station_dir / "station.toml");
  EXPECT_EQ(replace_all(station, "port = 1502", "port = " + std::to_string(port)), 2);  // turntable, encoder
  EXPECT_EQ(replace_all(station, "port = \"/tmp/compass-rig-example-compass\"", "port = \"" + link + "\""), 1);
  std::ofstream(station_dir / "station.toml", std::ios::binary | std::ios::trunc) << station;

  const int out = ::open((dir.path / "run.out").c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  const pid_t run_pid = spawn({"run", "--config", (station_dir / "station.toml").string(), "--unit", "SIM-0001",
                               "--plain"},
                              dir.path / "elsewhere", out, dir.path / "run.err");
  ::close(out);
  const int run_code = wait_exit(run_pid);
  ::kill(sim_pid, SIGTERM);
  EXPECT_EQ(wait_exit(sim_pid), 0) << slurp(dir.path / "sim.err");
  ASSERT_EQ(run_code, kExitPass) << slurp(dir.path / "run.out") << slurp(dir.path / "run.err");

  // [store] db and report_dir are relative to the configuration's directory, not the cwd.
  EXPECT_FALSE(fs::exists(dir.path / "elsewhere" / "station.db"));
  ASSERT_TRUE(fs::exists(station_dir / "station.db"));
  const auto store = db::RunStore::open(station_dir / "station.db", db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  ASSERT_EQ(runs.size(), 1u);
  EXPECT_EQ(runs[0].state, db::RunState::completed);
  EXPECT_EQ(store.positions(runs[0].id, db::Phase::verification).size(), 18u);  // verify-positions.csv
  EXPECT_TRUE(fs::exists(station_dir / "reports" / ("SIM-0001-run" + std::to_string(runs[0].id) + ".html")));
  ::unsetenv("COMPASS_RIG_LOCK_DIR");
}

}  // namespace
}  // namespace compass::rig::test
