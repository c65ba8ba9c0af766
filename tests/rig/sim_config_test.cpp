// The simulator's TOML file, and `compass-rig sim` as a process: ready line, devices reachable,
// clean exit on SIGTERM/SIGINT.
#include "sim_config.hpp"

#include <gtest/gtest.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/io_context.hpp>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <sys/stat.h>

#include "compass/drivers/modbus.hpp"
#include "config/toml_reader.hpp"

extern char** environ;

namespace compass::rig {
namespace {

using config::ConfigError;

std::string error_of(std::string_view text) {
  try {
    parse_sim_config(text, "sim.toml");
  } catch (const ConfigError& e) {
    return e.what();
  }
  return "";
}

TEST(SimConfig, EmptyFileGivesTheDefaultRigOnPort1502) {
  const auto c = parse_sim_config("", "sim.toml");
  EXPECT_EQ(c.server.port, 1502);
  EXPECT_EQ(c.server.turntable_unit_id, 1);
  EXPECT_EQ(c.server.encoder_unit_id, 2);
  EXPECT_EQ(c.compass.serial, "SIM-0001");
  EXPECT_TRUE(c.enable_compass);
  EXPECT_DOUBLE_EQ(c.world.time_scale, 1.0);
  EXPECT_EQ(c.world.encoder.counts_per_rev, 1u << 22);
  EXPECT_TRUE(c.compass.errors.mag_matrix.isApprox(drivers::sim::default_unit_errors().mag_matrix));
}

TEST(SimConfig, KeysReachTheirFields) {
  const auto c = parse_sim_config(R"(
[sim]
time_scale = 25
[server]
port = 0
word_order = "low_first"
[table]
start_homed = false
start_deg = [10, -5, 0]
heartbeat_timeout_ms = 500
pitch_min_deg = -45
pitch_max_deg = 45
[table.pitch]
max_rate_deg_per_s = 7.5
[encoder]
counts_per_rev = 65536
zero_offset_deg = [1, 2, 3]
[faults]
estop = true
[faults.modbus]
reply_delay_ms = 40
drop_after_requests = 12
drop_function_code = 4
exception_code = 6
exception_address = 8
exception_register = "input"
[compass]
serial = "SIM-0042"
error_seed = 9
[compass.faults]
bad_checksum_rate = 0.25
)",
                                  "sim.toml");
  EXPECT_DOUBLE_EQ(c.world.time_scale, 25.0);
  EXPECT_EQ(c.server.port, 0);
  EXPECT_EQ(c.server.turntable_registers.word_order, drivers::WordOrder::low_word_first);
  EXPECT_EQ(c.server.encoder_registers.word_order, drivers::WordOrder::low_word_first);
  EXPECT_FALSE(c.world.start_homed);
  EXPECT_DOUBLE_EQ(c.world.start_angles.pitch_deg, -5.0);
  EXPECT_EQ(c.world.heartbeat_timeout_ms, 500);
  EXPECT_DOUBLE_EQ(c.world.travel.pitch_min_deg, -45.0);
  EXPECT_DOUBLE_EQ(c.world.pitch.max_rate_deg_per_s, 7.5);
  EXPECT_DOUBLE_EQ(c.world.heading.max_rate_deg_per_s, 20.0);
  EXPECT_EQ(c.world.encoder.counts_per_rev, 65536u);
  EXPECT_DOUBLE_EQ(c.world.encoder.zero_offset_deg.roll_deg, 3.0);
  EXPECT_TRUE(c.world.faults.estop);
  EXPECT_EQ(c.server.faults.reply_delay.count(), 40);
  EXPECT_EQ(c.server.faults.drop_after_requests, 12);
  EXPECT_EQ(c.server.faults.drop_function_code, 4);
  EXPECT_EQ(c.server.faults.exception_code, 6);
  EXPECT_EQ(c.server.faults.exception_address, 8);
  EXPECT_EQ(c.server.faults.exception_kind, drivers::sim::RegisterKind::input);
  EXPECT_EQ(c.compass.serial, "SIM-0042");
  EXPECT_FALSE(c.compass.errors.mag_matrix.isApprox(drivers::sim::default_unit_errors().mag_matrix));
  EXPECT_DOUBLE_EQ(c.compass.faults.bad_checksum_rate, 0.25);
}

TEST(SimConfig, IdleTimeoutAcceptAndCloseEncoderRateLatencyAndAbsurdValues) {
  const auto d = parse_sim_config("", "sim.toml");
  EXPECT_EQ(d.server.idle_timeout_ms, 10000);
  EXPECT_EQ(d.server.faults.accept_and_close, 0);
  EXPECT_DOUBLE_EQ(d.world.encoder.rate_hz, 0.0);
  EXPECT_EQ(d.compass.latency_ms, 0);
  EXPECT_DOUBLE_EQ(d.compass.faults.absurd_rate, 0.0);
  const auto c = parse_sim_config(R"(
[server]
idle_timeout_ms = 2500
[encoder]
rate_hz = 200
[faults.modbus]
accept_and_close = -1
[compass]
latency_ms = 40
[compass.faults]
absurd_rate = 0.05
)",
                                  "sim.toml");
  EXPECT_EQ(c.server.idle_timeout_ms, 2500);
  EXPECT_DOUBLE_EQ(c.world.encoder.rate_hz, 200.0);
  EXPECT_EQ(c.server.faults.accept_and_close, -1);
  EXPECT_EQ(c.compass.latency_ms, 40);
  EXPECT_DOUBLE_EQ(c.compass.faults.absurd_rate, 0.05);
  EXPECT_NE(error_of("[faults.modbus]\naccept_and_close = -2\n").find("accept_and_close"), std::string::npos);
  EXPECT_NE(error_of("[compass]\nlatency_ms = -1\n").find("latency_ms"), std::string::npos);
  EXPECT_NE(error_of("[server]\nidle_timeout_ms = -1\n").find("idle_timeout_ms"), std::string::npos);
}

TEST(SimConfig, RtuTransportKeys) {
  EXPECT_FALSE(parse_sim_config("", "sim.toml").server.rtu.enabled);
  const auto c = parse_sim_config(R"(
[server]
transport = "rtu"
rtu_link = "/tmp/compass-table"
rtu_baud = 19200
rtu_parity = "E"
)",
                                  "sim.toml");
  EXPECT_TRUE(c.server.rtu.enabled);
  EXPECT_EQ(c.server.rtu.link_path, "/tmp/compass-table");
  EXPECT_EQ(c.server.rtu.baud, 19200);
  EXPECT_EQ(c.server.rtu.parity, 'E');
  EXPECT_NE(error_of("[server]\ntransport = \"udp\"\n").find("transport"), std::string::npos);
  EXPECT_NE(error_of("[server]\nrtu_parity = \"X\"\n").find("rtu_parity"), std::string::npos);
}

TEST(SimConfig, UnknownKeysAndBadValuesNameTheKey) {
  EXPECT_NE(error_of("[table]\nmax_rate = 3\n").find("[table] max_rate: unknown key"), std::string::npos)
      << error_of("[table]\nmax_rate = 3\n");
  EXPECT_NE(error_of("[tabel]\n").find("tabel"), std::string::npos);
  EXPECT_NE(error_of("[table.heading]\nrate = 1\n").find("rate"), std::string::npos);
  EXPECT_NE(error_of("[faults.modbus]\ndelay_ms = 1\n").find("delay_ms"), std::string::npos);
  EXPECT_NE(error_of("[server]\nport = 70000\n").find("port"), std::string::npos);
  EXPECT_NE(error_of("[server]\nword_order = \"middle\"\n").find("word_order"), std::string::npos);
  EXPECT_NE(error_of("[sim]\ntime_scale = 0\n").find("time_scale"), std::string::npos);
  EXPECT_NE(error_of("[table]\nstart_deg = [1, 2]\n").find("start_deg"), std::string::npos);
  EXPECT_NE(error_of("[server]\nencoder_unit_id = 1\n").find("encoder_unit_id"), std::string::npos);
  EXPECT_NE(error_of("[table]\npitch_min_deg = 10\npitch_max_deg = 0\n").find("pitch_max_deg"), std::string::npos);
  EXPECT_THROW(load_sim_config("/nonexistent/sim.toml"), ConfigError);
}

// ---- `compass-rig sim` as a process ----

struct SimProcess {
  pid_t pid = -1;
  FILE* out = nullptr;

  explicit SimProcess(std::vector<std::string> args) {
    int fds[2];
    if (::pipe(fds) != 0) return;
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_adddup2(&actions, fds[1], STDOUT_FILENO);
    posix_spawn_file_actions_addclose(&actions, fds[0]);
    std::vector<char*> argv;
    args.insert(args.begin(), COMPASS_RIG_EXE);
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    if (posix_spawn(&pid, COMPASS_RIG_EXE, &actions, nullptr, argv.data(), environ) != 0) pid = -1;
    posix_spawn_file_actions_destroy(&actions);
    ::close(fds[1]);
    out = ::fdopen(fds[0], "r");
  }
  ~SimProcess() {
    if (pid > 0) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, nullptr, 0);
    }
    if (out != nullptr) ::fclose(out);
  }
  /// Blocks until the process prints a line (it does once it listens) or exits.
  std::string line() {
    char buf[1024];
    return std::fgets(buf, sizeof buf, out) != nullptr ? std::string(buf) : std::string();
  }
  int stop(int signal) {
    ::kill(pid, signal);
    int status = 0;
    ::waitpid(pid, &status, 0);
    pid = -1;
    return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  }
};

TEST(SimCommand, PrintsOneJsonLineThenServesUntilSigterm) {
  SimProcess sim({"sim", "--port", "0", "--print-json", "--time-scale", "5"});
  ASSERT_GT(sim.pid, 0);
  const std::string line = sim.line();
  ASSERT_FALSE(line.empty());
  EXPECT_EQ(line.back(), '\n');
  const auto j = nlohmann::json::parse(line);
  EXPECT_EQ(j.at("modbus").at("host"), "127.0.0.1");
  const int port = j.at("modbus").at("port");
  EXPECT_GT(port, 0);
  EXPECT_EQ(j.at("compass_serial"), "SIM-0001");
  const std::string pty = j.at("compass_pty");
  struct stat st {};
  EXPECT_EQ(::stat(pty.c_str(), &st), 0) << pty;

  boost::asio::io_context io;
  drivers::EncoderConfig ec;
  ec.endpoint.port = static_cast<std::uint16_t>(port);
  auto encoder = drivers::make_modbus_encoder(io.get_executor(), ec);
  std::optional<drivers::Result<drivers::EncoderReading>> reading;
  boost::asio::co_spawn(io, encoder->async_read(), [&](std::exception_ptr, drivers::Result<drivers::EncoderReading> r) {
    reading = r;
  });
  io.run();
  ASSERT_TRUE(reading && reading->ok()) << (reading ? reading->error.message() : "no reading");
  EXPECT_NEAR(reading->value.angles.heading_deg, 0.0, 0.01);
  encoder.reset();
  EXPECT_EQ(sim.stop(SIGTERM), 0);
  EXPECT_EQ(sim.line(), "");  // the one line was all it printed
}

TEST(SimCommand, RtuPrintsTheSerialDeviceAndServesTheEncoderOnIt) {
  SimProcess sim({"sim", "--port", "0", "--rtu", "--print-json"});
  ASSERT_GT(sim.pid, 0);
  const auto j = nlohmann::json::parse(sim.line());
  EXPECT_GT(j.at("modbus").at("port").get<int>(), 0);  // TCP still served, keys unchanged
  EXPECT_EQ(j.at("compass_serial"), "SIM-0001");
  const std::string device = j.at("modbus_rtu");
  EXPECT_EQ(device.rfind("/dev/pts/", 0), 0u) << device;

  boost::asio::io_context io;
  drivers::EncoderConfig ec;
  ec.endpoint.transport = drivers::ModbusTransport::rtu;
  ec.endpoint.device = device;
  ec.endpoint.baud = 115200;
  ec.endpoint.parity = 'N';
  auto encoder = drivers::make_modbus_encoder(io.get_executor(), ec);
  std::optional<drivers::Result<drivers::EncoderReading>> reading;
  boost::asio::co_spawn(io, encoder->async_read(), [&](std::exception_ptr, drivers::Result<drivers::EncoderReading> r) {
    reading = r;
  });
  io.run();
  ASSERT_TRUE(reading && reading->ok()) << (reading ? reading->error.message() : "no reading");
  EXPECT_TRUE(reading->value.valid);
  encoder.reset();
  EXPECT_EQ(sim.stop(SIGTERM), 0);
}

TEST(SimCommand, WithoutRtuTheJsonHasNoRtuKey) {
  SimProcess sim({"sim", "--port", "0", "--print-json"});
  ASSERT_GT(sim.pid, 0);
  EXPECT_FALSE(nlohmann::json::parse(sim.line()).contains("modbus_rtu"));
  EXPECT_EQ(sim.stop(SIGTERM), 0);
}

TEST(SimCommand, ExitsCleanlyOnSigint) {
  SimProcess sim({"sim", "--port", "0"});
  ASSERT_GT(sim.pid, 0);
  EXPECT_NE(sim.line().find("modbus tcp://127.0.0.1:"), std::string::npos);
  EXPECT_EQ(sim.stop(SIGINT), 0);
}

}  // namespace
}  // namespace compass::rig
