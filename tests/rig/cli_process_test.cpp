// The compass-rig binary as a child process against an in-process simulated rig: SIGKILL at
// several points and --resume, SIGINT, and configuration errors that must send nothing.
#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <fstream>
#include <sstream>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>

#include <gtest/gtest.h>

#include "rig_test_support.hpp"

#ifndef COMPASS_RIG_BINARY
#error "COMPASS_RIG_BINARY must name the compass-rig executable"
#endif

namespace compass::rig::test {
namespace {

using namespace std::chrono_literals;

struct Child {
  pid_t pid = -1;
  std::filesystem::path out;
  std::filesystem::path err;
};

Child spawn(const std::vector<std::string>& args, const std::filesystem::path& dir, const std::string& tag) {
  Child c;
  c.out = dir / (tag + ".out");
  c.err = dir / (tag + ".err");
  c.pid = ::fork();
  if (c.pid == 0) {
    const int o = ::open(c.out.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    const int e = ::open(c.err.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(o, 1);
    ::dup2(e, 2);
    std::vector<char*> argv;
    std::string binary = COMPASS_RIG_BINARY;
    argv.push_back(binary.data());
    std::vector<std::string> copy = args;
    for (auto& a : copy) argv.push_back(a.data());
    argv.push_back(nullptr);
    ::execv(binary.c_str(), argv.data());
    ::_exit(127);
  }
  return c;
}

int wait_exit(const Child& c) {
  int status = 0;
  ::waitpid(c.pid, &status, 0);
  if (WIFEXITED(status)) return WEXITSTATUS(status);
  if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
  return -1;
}

std::string slurp(const std::filesystem::path& p) {
  std::ifstream in(p);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

std::vector<std::string> run_args(const TestRig& t, const std::filesystem::path& config, bool resume) {
  std::vector<std::string> a{"run", "--config", config.string(), "--unit", "SIM-0001", "--db", t.config.db_path.string(),
                             "--plain"};
  if (resume) a.push_back("--resume");
  return a;
}

TEST(CompassRigProcess, KilledAtSeveralPointsAndResumedCompletesEveryPositionOnce) {
  TestRig t;
  const auto config = t.write_config();
  const std::uint64_t kill_points[] = {6, 30, 55};
  int attempt = 0;
  for (std::uint64_t point : kill_points) {
    Child c = spawn(run_args(t, config, attempt > 0), t.dir.path, "kill" + std::to_string(attempt));
    const bool reached = wait_until([&] { return t.rig->world().commands_taken() >= point; }, 60s);
    ::kill(c.pid, SIGKILL);
    EXPECT_EQ(wait_exit(c), 128 + SIGKILL);
    ASSERT_TRUE(reached) << slurp(c.out) << slurp(c.err);
    ++attempt;
  }
  Child last = spawn(run_args(t, config, true), t.dir.path, "final");
  const int code = wait_exit(last);
  ASSERT_EQ(code, kExitPass) << slurp(last.out) << slurp(last.err);

  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  ASSERT_EQ(runs.size(), 1u);  // every attempt continued the same run
  expect_complete_run(t.config.db_path, runs[0].id, t.config);
  // The table tripped on the lost heartbeat after each kill and the resumed run cleared it.
  EXPECT_TRUE(has_event(t.config.db_path, runs[0].id, "resume"));
}

TEST(CompassRigProcess, SigintStopsTheTableAndLeavesTheRunResumable) {
  TestRig t;
  const auto config = t.write_config();
  Child c = spawn(run_args(t, config, false), t.dir.path, "int");
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  ::kill(c.pid, SIGINT);
  EXPECT_EQ(wait_exit(c), kExitInterrupted) << slurp(c.out) << slurp(c.err);
  // The table decelerates after the stop: it comes to rest short of its goal (a stop drops the
  // goal, so it is never in position), not at it.
  EXPECT_TRUE(wait_until([&] { return !t.rig->world().table_status().moving; }, 30s));
  EXPECT_FALSE(t.rig->world().table_status().in_position);
  {
    db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
    const auto runs = store.runs("SIM-0001");
    ASSERT_EQ(runs.size(), 1u);
    EXPECT_EQ(runs[0].state, db::RunState::interrupted);
  }
  Child resumed = spawn(run_args(t, config, true), t.dir.path, "resume");
  ASSERT_EQ(wait_exit(resumed), kExitPass) << slurp(resumed.out) << slurp(resumed.err);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  expect_complete_run(t.config.db_path, store.runs("SIM-0001").at(0).id, t.config);
}

TEST(CompassRigProcess, ASecondRunOnTheSameTableIsRefusedWhileTheFirstGoesOn) {
  TestRig t;
  const auto config = t.write_config();
  Child first = spawn(run_args(t, config, false), t.dir.path, "first");
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 3; }, 60s)) << slurp(first.err);
  // Another unit, another store: only the table and the compass port are shared.
  Child second = spawn({"run", "--config", config.string(), "--unit", "SIM-0002", "--db",
                        (t.dir.path / "other.db").string(), "--plain"},
                       t.dir.path, "second");
  EXPECT_EQ(wait_exit(second), kExitError);
  const std::string err = slurp(second.err);
  EXPECT_NE(err.find("is in use by another compass-rig run (pid " + std::to_string(first.pid)), std::string::npos) << err;
  EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
  EXPECT_FALSE(std::filesystem::exists(t.dir.path / "other.db"));
  ASSERT_EQ(wait_exit(first), kExitPass) << slurp(first.out) << slurp(first.err);
}

TEST(CompassRigProcess, SigintStopsTheTableThenDisarmsItsHeartbeat) {
  TestRig t;
  const auto config = t.write_config();
  Child c = spawn(run_args(t, config, false), t.dir.path, "int");
  ASSERT_TRUE(wait_until([&] { return t.rig->world().commands_taken() >= 10; }, 60s));
  EXPECT_NE(read_holding_register(t.rig->modbus_port(), 1, 8), 0);
  ::kill(c.pid, SIGINT);
  EXPECT_EQ(wait_exit(c), kExitInterrupted) << slurp(c.out) << slurp(c.err);
  // The stop was commanded before the disarm; the table then decelerates to rest.
  EXPECT_FALSE(t.rig->world().table_status().in_position);
  EXPECT_TRUE(wait_until([&] { return !t.rig->world().table_status().moving; }, 30s));
  EXPECT_EQ(read_holding_register(t.rig->modbus_port(), 1, 8), 0);
}

TEST(CompassRigProcess, AnUnsafeSerialIsRefusedBeforeAnythingIsTouched) {
  TestRig t;
  const auto config = t.write_config();
  const std::string serials[] = {"../../x", "a/b", std::string(900, 'S'), ".hidden", "two words"};
  int k = 0;
  for (const std::string& serial : serials) {
    Child c = spawn({"run", "--config", config.string(), "--unit", serial, "--db", t.config.db_path.string(), "--plain"},
                    t.dir.path, "serial" + std::to_string(k++));
    EXPECT_EQ(wait_exit(c), kExitError);
    const std::string err = slurp(c.err);
    EXPECT_EQ(err.rfind("compass-rig: --unit: the serial number '", 0), 0u) << err;
    EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
    EXPECT_EQ(err.find("--resume"), std::string::npos) << err;
  }
  Child demo = spawn({"demo", "--unit", "../x", "--db", (t.dir.path / "demo.db").string()}, t.dir.path, "demo-serial");
  EXPECT_EQ(wait_exit(demo), kExitError);
  EXPECT_EQ(slurp(demo.err).rfind("compass-rig: --unit: the serial number '../x' has '/'", 0), 0u) << slurp(demo.err);
  EXPECT_FALSE(std::filesystem::exists(t.dir.path / "demo.db"));
  EXPECT_FALSE(std::filesystem::exists(t.config.db_path));
  EXPECT_EQ(t.rig->modbus_server().counters().connections_accepted, 0u);
  EXPECT_EQ(t.rig->compass().counters().commands_received, 0u);
}

TEST(CompassRigProcess, AReaderThatGoesAwayEndsTheOutputNotTheRun) {
  TestRig t;
  const auto config = t.write_config();
  int fds[2];
  ASSERT_EQ(::pipe(fds), 0);
  const auto err_path = t.dir.path / "pipe.err";
  const auto head_path = t.dir.path / "head.out";
  std::vector<std::string> args = run_args(t, config, false);
  args.back() = "--json";
  const pid_t run = ::fork();
  if (run == 0) {  // compass-rig run --json | ...
    ::dup2(fds[1], 1);
    ::close(fds[0]);
    ::close(fds[1]);
    const int e = ::open(err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(e, 2);
    std::string binary = COMPASS_RIG_BINARY;
    std::vector<char*> argv{binary.data()};
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    ::execv(binary.c_str(), argv.data());
    ::_exit(127);
  }
  const pid_t head = ::fork();
  if (head == 0) {  // ... | head -n 3
    ::dup2(fds[0], 0);
    ::close(fds[0]);
    ::close(fds[1]);
    const int o = ::open(head_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(o, 1);
    ::execlp("head", "head", "-n", "3", static_cast<char*>(nullptr));
    ::_exit(127);
  }
  ::close(fds[0]);
  ::close(fds[1]);
  int status = 0;
  ASSERT_EQ(::waitpid(head, &status, 0), head);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0);
  ASSERT_EQ(::waitpid(run, &status, WNOHANG), 0) << "the run ended before its reader went away";
  ASSERT_EQ(::waitpid(run, &status, 0), run);
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), kExitPass) << slurp(err_path);
  const std::string shown = slurp(head_path);
  EXPECT_EQ(std::count(shown.begin(), shown.end(), '\n'), 3);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  ASSERT_EQ(runs.size(), 1u);
  expect_complete_run(t.config.db_path, runs[0].id, t.config);
  EXPECT_FALSE(t.rig->world().table_status().moving);
}

TEST(CompassRigProcess, AWrongUnitIsReportedOnce) {
  TestRig t("SIM-0042");
  const auto config = t.write_config();
  for (const char* mode : {"--plain", "--json", "--quiet"}) {
    std::vector<std::string> args = run_args(t, config, false);
    args.back() = mode;
    Child c = spawn(args, t.dir.path, std::string("wrong") + mode);
    EXPECT_EQ(wait_exit(c), kExitError);
    const std::string out = slurp(c.out);
    const std::string err = slurp(c.err);
    auto count = [](const std::string& text) {
      std::size_t n = 0;
      for (auto at = text.find("refusing to run"); at != std::string::npos; at = text.find("refusing to run", at + 1)) ++n;
      return n;
    };
    EXPECT_EQ(count(err), 1u) << err;
    EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
    // The log leaves it to the error line; json has the one event record for programs.
    EXPECT_EQ(count(out), std::string(mode) == "--json" ? 1u : 0u) << mode << "\n" << out;
  }
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto events = store.events();
  ASSERT_EQ(events.size(), 3u);  // one per attempt, nothing else
  for (const db::Event& e : events) EXPECT_EQ(e.kind, "identity_mismatch");
}

TEST(CompassRigProcess, AnInterruptedDemoGivesTheDemosAdviceNotResume) {
  TempDir dir;
  const auto db_path = dir.path / "demo.db";
  for (int attempt = 0; attempt < 2; ++attempt) {
    Child c = spawn({"demo", "--db", db_path.string(), "--plain"}, dir.path, "demo" + std::to_string(attempt));
    // Interrupt it once its run has begun (the second one has superseded the first by then).
    const bool begun = wait_until(
        [&] {
          if (!std::filesystem::exists(db_path)) return false;
          db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
          return store.runs().size() == static_cast<std::size_t>(attempt + 1);
        },
        60s);
    ::kill(c.pid, SIGINT);
    EXPECT_EQ(wait_exit(c), kExitInterrupted) << slurp(c.err);
    ASSERT_TRUE(begun) << slurp(c.out) << slurp(c.err);
    const std::string err = slurp(c.err);
    EXPECT_EQ(err.find("--resume"), std::string::npos) << err;
    EXPECT_NE(err.find("stays interrupted in"), std::string::npos) << err;
    const std::string out = slurp(c.out);
    EXPECT_EQ(out.find("--resume"), std::string::npos) << out;
  }
  db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
  bool superseded = false;
  for (const db::Event& e : store.events()) {
    if (e.kind != "superseded") continue;
    superseded = true;
    EXPECT_EQ(e.detail.find("--resume"), std::string::npos) << e.detail;
  }
  EXPECT_TRUE(superseded);
}

struct BadConfig {
  std::string extra;
  std::string expected;  ///< in the one-line error
};

TEST(CompassRigProcess, ConfigurationErrorsNameTheKeyAndSendNothing) {
  TestRig t;
  const BadConfig cases[] = {
      {"\n[turntable]\nprot = 1502\n", "[turntable] prot: unknown key"},
      {"\n[extras]\nx = 1\n", "[extras]: unknown section"},
      {"\n[limits]\nmax_heading_error_deg = \"tight\"\n", "[limits] max_heading_error_deg: expected a number"},
      {"\n[compass]\nstream_rate_hz = 0\n", "[compass] stream_rate_hz: expected an integer in 1..1000, got 0"},
  };
  int k = 0;
  for (const BadConfig& bad : cases) {
    // Appending a section that already exists is a TOML error too; use fresh sections only.
    std::string text = to_toml(t.config);
    if (bad.extra.find("[turntable]") != std::string::npos) {
      text.replace(text.find("[turntable]\n"), 12, "[turntable]\nprot = 1502\n");
    } else if (bad.extra.find("[limits]") != std::string::npos) {
      text.replace(text.find("max_heading_error_deg = "), 24, "max_heading_error_deg = \"tight\" #");
    } else if (bad.extra.find("[compass]") != std::string::npos) {
      text.replace(text.find("stream_rate_hz = "), 17, "stream_rate_hz = 0 #");
    } else {
      text += bad.extra;
    }
    const auto path = t.dir.write("bad" + std::to_string(k) + ".toml", text);
    Child c = spawn(run_args(t, path, false), t.dir.path, "bad" + std::to_string(k));
    EXPECT_NE(wait_exit(c), 0);
    const std::string err = slurp(c.err);
    EXPECT_NE(err.find(bad.expected), std::string::npos) << err;
    EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
    ++k;
  }
  // A setpoint outside the travel: refused before the table is touched.
  {
    const auto csv = t.dir.write("outside.csv", "heading_deg,pitch_deg,roll_deg\n10,0,0\n20,75,0\n");
    std::string text = to_toml(t.config);
    const auto pos = text.find("[verify]\n");
    const auto end = text.find("samples_per_position", pos);
    text.replace(pos, end - pos, "[verify]\nfile = \"" + csv.string() + "\"\n");
    text.replace(text.find("pitch_max_deg = "), 16, "pitch_max_deg = 60 #");
    const auto path = t.dir.write("travel.toml", text);
    Child c = spawn(run_args(t, path, false), t.dir.path, "travel");
    EXPECT_NE(wait_exit(c), 0);
    const std::string err = slurp(c.err);
    EXPECT_NE(err.find("is outside the turntable travel"), std::string::npos) << err;
  }
  EXPECT_EQ(t.rig->modbus_server().counters().writes, 0u);
  EXPECT_EQ(t.rig->modbus_server().counters().connections_accepted, 0u);
  EXPECT_FALSE(std::filesystem::exists(t.config.db_path));
}

/// A TCP peer on 127.0.0.1 that accepts every connection and closes it at once (as a Modbus
/// server with every connection slot taken does), counting the connections.
class AcceptAndClose {
 public:
  AcceptAndClose() {
    fd_ = ::socket(AF_INET, SOCK_STREAM, 0);
    const int one = 1;
    ::setsockopt(fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (::bind(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(fd_, 64) != 0) {
      throw std::runtime_error("cannot listen on 127.0.0.1");
    }
    socklen_t len = sizeof a;
    ::getsockname(fd_, reinterpret_cast<sockaddr*>(&a), &len);
    port_ = ntohs(a.sin_port);
    thread_ = std::thread([this] {
      while (!stop_) {
        pollfd p{fd_, POLLIN, 0};
        if (::poll(&p, 1, 20) <= 0) continue;
        const int c = ::accept(fd_, nullptr, nullptr);
        if (c < 0) continue;
        ++accepted_;
        ::close(c);
      }
    });
  }
  ~AcceptAndClose() {
    stop_ = true;
    thread_.join();
    ::close(fd_);
  }
  std::uint16_t port() const { return port_; }
  int accepted() const { return accepted_; }

 private:
  int fd_ = -1;
  std::uint16_t port_ = 0;
  std::atomic<int> accepted_{0};
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

/// Connection attempts a backoff schedule allows within `window` (the first one immediate).
int attempts_within(std::chrono::milliseconds window, std::chrono::milliseconds initial, std::chrono::milliseconds max) {
  int n = 1;
  std::chrono::milliseconds t{0};
  for (std::chrono::milliseconds d = initial; t + d <= window; d = std::min(d * 2, max)) {
    t += d;
    ++n;
  }
  return n;
}

/// A TCP proxy in front of a Modbus TCP server that passes one request and its reply per
/// connection, then closes it: every connection works once, then drops (a flapping link).
class OneReplyPerConnection {
 public:
  explicit OneReplyPerConnection(std::uint16_t server_port) : server_port_(server_port) {
    fd_ = ::socket(AF_INET, SOCK_STREAM, 0);
    const int one = 1;
    ::setsockopt(fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (::bind(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(fd_, 64) != 0) {
      throw std::runtime_error("cannot listen on 127.0.0.1");
    }
    socklen_t len = sizeof a;
    ::getsockname(fd_, reinterpret_cast<sockaddr*>(&a), &len);
    port_ = ntohs(a.sin_port);
    thread_ = std::thread([this] {
      while (!stop_) {
        pollfd p{fd_, POLLIN, 0};
        if (::poll(&p, 1, 20) <= 0) continue;
        const int c = ::accept(fd_, nullptr, nullptr);
        if (c < 0) continue;
        ++accepted_;
        connections_.emplace_back([this, c] {  // each connection on its own, as a server does
          if (pass_one(c)) ++passed_;
          ::close(c);
        });
      }
    });
  }
  ~OneReplyPerConnection() {
    stop_ = true;
    thread_.join();
    for (auto& t : connections_) t.join();
    ::close(fd_);
  }
  std::uint16_t port() const { return port_; }
  int accepted() const { return accepted_; }
  int passed() const { return passed_; }

 private:
  /// Reads exactly n bytes (2 s at most).
  static bool read_exactly(int fd, std::uint8_t* out, std::size_t n) {
    std::size_t got = 0;
    while (got < n) {
      pollfd p{fd, POLLIN, 0};
      if (::poll(&p, 1, 2000) <= 0) return false;
      const ssize_t r = ::read(fd, out + got, n - got);
      if (r <= 0) return false;
      got += static_cast<std::size_t>(r);
    }
    return true;
  }
  /// One Modbus TCP frame: the 7-byte header (its length field counts the unit id and the PDU).
  static bool read_frame(int fd, std::vector<std::uint8_t>& frame) {
    frame.assign(7, 0);
    if (!read_exactly(fd, frame.data(), 7)) return false;
    const std::size_t length = (static_cast<std::size_t>(frame[4]) << 8) | frame[5];
    if (length < 2 || length > 260) return false;
    frame.resize(6 + length);
    return read_exactly(fd, frame.data() + 7, length - 1);
  }
  bool pass_one(int client) const {
    std::vector<std::uint8_t> request;
    if (!read_frame(client, request)) return false;
    const int server = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons(server_port_);
    std::vector<std::uint8_t> reply;
    const bool ok = ::connect(server, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0 &&
                    ::write(server, request.data(), request.size()) == static_cast<ssize_t>(request.size()) &&
                    read_frame(server, reply) &&
                    ::write(client, reply.data(), reply.size()) == static_cast<ssize_t>(reply.size());
    ::close(server);
    return ok;
  }

  std::uint16_t server_port_;
  int fd_ = -1;
  std::uint16_t port_ = 0;
  std::atomic<int> accepted_{0};
  std::atomic<int> passed_{0};
  std::atomic<bool> stop_{false};
  std::vector<std::thread> connections_;  ///< touched by thread_ only, until it is joined
  std::thread thread_;
};

TEST(CompassRigProcess, ALinkThatDropsAfterEveryReplyBacksOffAndStopsTheRunResumable) {
  TestRig t;
  OneReplyPerConnection flapping(t.rig->modbus_port());
  t.config.turntable.link.port = flapping.port();
  t.config.encoder.link.port = flapping.port();
  t.config.turntable.reconnect_timeout_s = 4;
  const auto config = t.write_config();
  std::vector<std::string> args = run_args(t, config, false);
  args.back() = "--json";
  const auto t0 = std::chrono::steady_clock::now();
  Child c = spawn(args, t.dir.path, "flap");
  int status = 0;
  bool ended = false;
  while (std::chrono::steady_clock::now() - t0 < 90s) {
    if (::waitpid(c.pid, &status, WNOHANG) == c.pid) {
      ended = true;
      break;
    }
    std::this_thread::sleep_for(10ms);
  }
  const double elapsed_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (!ended) {
    ::kill(c.pid, SIGKILL);
    ::waitpid(c.pid, &status, 0);
  }
  ASSERT_TRUE(ended) << "still running after 90 s; " << flapping.accepted() << " connections";
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), kExitAborted) << slurp(c.err);
  EXPECT_NE(slurp(c.err).find("unstable"), std::string::npos) << slurp(c.err);
  EXPECT_GT(flapping.passed(), 3);  // the link did work, once per connection
  // Backing off: connections at most at the heartbeat's period and the backoff's cap.
  EXPECT_LT(flapping.accepted(), 25 * static_cast<int>(elapsed_s) + 10);
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto events = store.events();
  EXPECT_LT(events.size(), 50u);
  std::cout << "one reply per connection: exit " << WEXITSTATUS(status) << " after " << elapsed_s << " s, "
            << flapping.accepted() << " connections, " << events.size() << " events\n";
}

TEST(CompassRigProcess, APeerThatAcceptsAndDropsEveryConnectionStopsTheRunResumableWithinTheTimeout) {
  TestRig t;
  AcceptAndClose peer;
  t.config.turntable.link.port = peer.port();
  t.config.encoder.link.port = peer.port();
  t.config.turntable.reconnect_timeout_s = 3;
  const auto config = t.write_config();
  std::vector<std::string> args = run_args(t, config, false);
  args.back() = "--json";  // instead of --plain
  const auto t0 = std::chrono::steady_clock::now();
  Child c = spawn(args, t.dir.path, "hot");
  // Wait for it to end (a hot loop never ends by itself: give up long after the bound).
  int status = 0;
  rusage usage{};
  bool ended = false;
  while (std::chrono::steady_clock::now() - t0 < 60s) {
    if (::wait4(c.pid, &status, WNOHANG, &usage) == c.pid) {
      ended = true;
      break;
    }
    std::this_thread::sleep_for(10ms);
  }
  const double elapsed_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (!ended) {
    ::kill(c.pid, SIGKILL);
    ::waitpid(c.pid, &status, 0);
  }
  ASSERT_TRUE(ended) << "still running after 60 s; " << peer.accepted() << " connections";
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), kExitAborted) << slurp(c.err);
  const std::string err = slurp(c.err);
  EXPECT_NE(err.find("no completed request"), std::string::npos) << err;
  EXPECT_NE(err.find("--resume"), std::string::npos) << err;
  // Within reconnect_timeout_s and a few seconds (connecting, stopping, closing).
  EXPECT_LT(elapsed_s, t.config.turntable.reconnect_timeout_s + 8.0);
  // Not spinning: the child used a small part of the time on the CPU.
  const double cpu_s = static_cast<double>(usage.ru_utime.tv_sec + usage.ru_stime.tv_sec) +
                       1e-6 * static_cast<double>(usage.ru_utime.tv_usec + usage.ru_stime.tv_usec);
  EXPECT_LT(cpu_s, 0.5 * elapsed_s) << "cpu " << cpu_s << " s in " << elapsed_s << " s";
  // Connections: the three first ones, the main link's backoff schedule over the outage, the
  // heartbeat's (at most one a period), and a few while the run ends.
  const std::chrono::milliseconds window{1000 * t.config.turntable.reconnect_timeout_s + 1000};
  const int bound = 3 +
                    attempts_within(window, std::chrono::milliseconds{t.config.turntable.link.backoff_initial_ms},
                                    std::chrono::milliseconds{t.config.turntable.link.backoff_max_ms}) +
                    static_cast<int>(window.count() / t.config.turntable.heartbeat_period_ms) + 1 + 4;
  EXPECT_LE(peer.accepted(), bound);
  EXPECT_GE(peer.accepted(), 4);  // it did try again
  // Few events, in the store and in the output.
  db::RunStore store = db::RunStore::open(t.config.db_path, db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  ASSERT_EQ(runs.size(), 1u);
  EXPECT_EQ(runs[0].state, db::RunState::interrupted);
  const auto events = store.events();
  EXPECT_LT(events.size(), 50u);
  EXPECT_EQ(std::count_if(events.begin(), events.end(), [](const db::Event& e) { return e.kind == "connection_lost"; }), 1);
  std::istringstream out(slurp(c.out));
  int lines = 0;
  for (std::string line; std::getline(out, line);) {
    ++lines;
    EXPECT_TRUE(nlohmann::json::accept(line)) << line;
  }
  EXPECT_LT(lines, 50);
  std::cout << "accept-and-close peer: exit " << WEXITSTATUS(status) << " after " << elapsed_s << " s (timeout "
            << t.config.turntable.reconnect_timeout_s << " s), cpu " << cpu_s << " s, " << peer.accepted()
            << " connections (bound " << bound << "), " << events.size() << " events, " << lines << " output lines\n";
}

}  // namespace
}  // namespace compass::rig::test
