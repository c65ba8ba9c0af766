// `compass-rig run` on a real terminal (a pty from forkpty) and on a pipe: the progress bar with
// its percentage and ETA and the coloured verdict appear only on a terminal, NO_COLOR removes
// the colour and nothing else, a pipe gets no escape code at all, and an interrupted run prints
// a resume command that, run as printed, completes the run.
#include <fcntl.h>
#include <pty.h>
#include <signal.h>
#include <sys/wait.h>
#include <termios.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <fstream>
#include <mutex>
#include <optional>
#include <regex>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "rig_test_support.hpp"

#ifndef COMPASS_RIG_BINARY
#error "COMPASS_RIG_BINARY must name the compass-rig executable"
#endif

namespace compass::rig::test {
namespace {

using namespace std::chrono_literals;

/// The child's environment change: NO_COLOR unset (nullopt) or set to the value.
struct Env {
  std::optional<std::string> no_color;
};

[[noreturn]] void exec_binary(const std::vector<std::string>& args, const Env& env) {
  if (env.no_color) {
    ::setenv("NO_COLOR", env.no_color->c_str(), 1);
  } else {
    ::unsetenv("NO_COLOR");
  }
  std::string binary = COMPASS_RIG_BINARY;
  std::vector<std::string> copy = args;
  std::vector<char*> argv{binary.data()};
  for (auto& a : copy) argv.push_back(a.data());
  argv.push_back(nullptr);
  ::execv(binary.c_str(), argv.data());
  ::_exit(127);
}

/// compass-rig with `args` on a fresh pty (stdin, stdout and stderr), its output read by a
/// thread of its own until the child closes the terminal.
class PtyChild {
 public:
  PtyChild(const std::vector<std::string>& args, const Env& env) {
    winsize size{};
    size.ws_row = 40;
    size.ws_col = 160;
    pid_ = ::forkpty(&master_, nullptr, nullptr, &size);
    if (pid_ == 0) exec_binary(args, env);
    if (pid_ > 0) {
      reader_ = std::thread([this] {
        char buf[4096];
        for (;;) {
          const ssize_t n = ::read(master_, buf, sizeof buf);
          if (n > 0) {
            std::lock_guard lock(mutex_);
            output_.append(buf, static_cast<std::size_t>(n));
          } else if (n < 0 && errno == EINTR) {
            continue;
          } else {
            break;  // EIO: the child's side is closed
          }
        }
      });
    }
  }
  ~PtyChild() {
    if (pid_ > 0 && !exited_) {
      ::kill(pid_, SIGKILL);
      wait();
    }
    if (reader_.joinable()) reader_.join();
    if (master_ >= 0) ::close(master_);
  }
  bool started() const { return pid_ > 0; }
  pid_t pid() const { return pid_; }
  int wait() {
    int status = 0;
    ::waitpid(pid_, &status, 0);
    exited_ = true;
    if (reader_.joinable()) reader_.join();
    if (WIFEXITED(status)) return WEXITSTATUS(status);
    if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
    return -1;
  }
  std::string output() {
    std::lock_guard lock(mutex_);
    return output_;
  }

 private:
  pid_t pid_ = -1;
  int master_ = -1;
  bool exited_ = false;
  std::thread reader_;
  std::mutex mutex_;
  std::string output_;
};

std::string slurp(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

std::vector<std::string> run_args(const TestRig& t, const std::filesystem::path& config) {
  return {"run", "--config", config.string(), "--unit", "SIM-0001", "--db", t.config.db_path.string()};
}

const std::string kGreenPass = "\033[1;32mPASS\033[0m";

TEST(TerminalOutput, OnATerminalTheRunDrawsAProgressBarWithPercentageAndEtaAndColoursTheVerdict) {
  TestRig t;
  const auto config = t.write_config();
  PtyChild c(run_args(t, config), Env{});
  ASSERT_TRUE(c.started());
  ASSERT_EQ(c.wait(), kExitPass) << c.output();
  const std::string out = c.output();
  // The bar: 20 cells, a percentage, the phase, the ETA; redrawn in place.
  EXPECT_NE(out.find("\r\033[K["), std::string::npos) << out.substr(0, 2000);
  EXPECT_NE(out.find("[--------------------]   0% connect"), std::string::npos) << out.substr(0, 2000);
  // Every bar drawn is 20 cells filled in step with its percentage, and it moves on.
  const std::regex bar(R"(\[(#*)(-*)\] +([0-9]+)% )");
  std::set<int> percentages;
  for (auto it = std::sregex_iterator(out.begin(), out.end(), bar); it != std::sregex_iterator(); ++it) {
    const int percent = std::stoi((*it)[3].str());
    EXPECT_EQ((*it)[1].length() + (*it)[2].length(), 20) << it->str();
    EXPECT_EQ((*it)[1].length(), percent / 5) << it->str();
    EXPECT_LE(percent, 100);
    percentages.insert(percent);
  }
  EXPECT_GE(percentages.size(), 5u);
  ASSERT_FALSE(percentages.empty());
  EXPECT_GE(*percentages.rbegin(), 50);
  EXPECT_NE(out.find(" calibration "), std::string::npos);
  EXPECT_NE(out.find(" ETA 0"), std::string::npos);
  EXPECT_NE(out.find("unit SIM-0001  " + kGreenPass), std::string::npos) << out.substr(out.size() > 3000 ? out.size() - 3000 : 0);
}

TEST(TerminalOutput, NoColorRemovesTheColourButNotTheBarAndAnEmptyNoColorDoesNot) {
  TestRig t;
  const auto config = t.write_config();
  {
    PtyChild c(run_args(t, config), Env{"1"});
    ASSERT_TRUE(c.started());
    ASSERT_EQ(c.wait(), kExitPass) << c.output();
    const std::string out = c.output();
    EXPECT_NE(out.find("[--------------------]   0% connect"), std::string::npos) << out.substr(0, 2000);
    EXPECT_EQ(out.find("\033[1;3"), std::string::npos) << out;
    EXPECT_EQ(out.find("\033[0m"), std::string::npos);
    EXPECT_NE(out.find("unit SIM-0001  PASS"), std::string::npos);
  }
  {
    PtyChild c(run_args(t, config), Env{""});  // set but empty: colour as usual
    ASSERT_TRUE(c.started());
    ASSERT_EQ(c.wait(), kExitPass) << c.output();
    EXPECT_NE(c.output().find("unit SIM-0001  " + kGreenPass), std::string::npos);
  }
}

TEST(TerminalOutput, ToAPipeThereIsNoBarNoColourAndNoEscapeCodeAtAll) {
  TestRig t;
  const auto config = t.write_config();
  const auto out_path = t.dir.path / "pipe.out", err_path = t.dir.path / "pipe.err";
  int fds[2];
  ASSERT_EQ(::pipe(fds), 0);
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::dup2(fds[1], 1);
    ::close(fds[0]);
    ::close(fds[1]);
    const int e = ::open(err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(e, 2);
    exec_binary(run_args(t, config), Env{});
  }
  ::close(fds[1]);
  std::string out;
  char buf[4096];
  for (ssize_t n; (n = ::read(fds[0], buf, sizeof buf)) != 0;) {
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) break;
    out.append(buf, static_cast<std::size_t>(n));
  }
  ::close(fds[0]);
  int status = 0;
  ASSERT_EQ(::waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFEXITED(status));
  ASSERT_EQ(WEXITSTATUS(status), kExitPass) << out << slurp(err_path);
  EXPECT_EQ(out.find('\033'), std::string::npos) << out;
  EXPECT_EQ(out.find('\r'), std::string::npos);
  EXPECT_EQ(out.find("% connect"), std::string::npos);
  EXPECT_NE(out.find(" info    position: calibration 1/"), std::string::npos) << out.substr(0, 2000);
  EXPECT_NE(out.find("unit SIM-0001  PASS"), std::string::npos);
}

/// The command after "to continue the run: " up to the end of its line.
std::string resume_command_in(const std::string& out) {
  const std::string tag = "to continue the run: ";
  const auto at = out.rfind(tag);
  if (at == std::string::npos) return {};
  const auto end = out.find_first_of("\r\n", at);
  return out.substr(at + tag.size(), end == std::string::npos ? std::string::npos : end - at - tag.size());
}

TEST(TerminalOutput, AnInterruptedRunPrintsTheResumeCommandAndThatCommandCompletesTheRun) {
  TestRig t;
  // A configuration path with a space and a quote: the command must quote it for the shell.
  const auto dir = t.dir.path / "st it's";
  std::filesystem::create_directories(dir);
  const auto config = dir / "station.toml";
  std::filesystem::copy_file(t.write_config(), config);
  std::string command;
  {
    PtyChild c(run_args(t, config), Env{});
    ASSERT_TRUE(c.started());
    ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s)) << c.output();
    ::kill(c.pid(), SIGINT);
    ASSERT_EQ(c.wait(), kExitInterrupted) << c.output();
    const std::string out = c.output();
    command = resume_command_in(out);
    ASSERT_FALSE(command.empty()) << out.substr(out.size() > 3000 ? out.size() - 3000 : 0);
    EXPECT_EQ(command.find(std::string(COMPASS_RIG_BINARY)), 0u) << command;
    EXPECT_NE(command.find(" run --config '"), std::string::npos) << command;
    EXPECT_NE(command.find("'\\''"), std::string::npos) << command;
    EXPECT_NE(command.find(" --unit SIM-0001 --db "), std::string::npos) << command;
    EXPECT_EQ(command.substr(command.size() - 9), " --resume") << command;
    // The reason line comes first, the command after it.
    EXPECT_LT(out.find("can be continued with --resume"), out.rfind("to continue the run: ")) << out;
  }
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    ASSERT_EQ(store.runs("SIM-0001").at(0).state, db::RunState::interrupted);
  }
  // Run exactly what was printed, through the shell, to a file (not a terminal).
  const auto out_path = t.dir.path / "resumed.out";
  const std::string line = command + " > '" + out_path.string() + "' 2>&1";
  const int status = std::system(line.c_str());
  ASSERT_TRUE(WIFEXITED(status));
  ASSERT_EQ(WEXITSTATUS(status), kExitPass) << line << "\n" << slurp(out_path);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  ASSERT_EQ(runs.size(), 1u);  // the same run, continued
  expect_complete_run(t.config.db_path, runs[0].id, t.config);
  const std::string resumed = slurp(out_path);
  EXPECT_NE(resumed.find("resuming run"), std::string::npos) << resumed;
  EXPECT_EQ(resumed.find("to continue the run"), std::string::npos);
}

}  // namespace
}  // namespace compass::rig::test
