// The Modbus drivers over RTU against the simulated table and encoder: the simulator's RTU line
// (SimServerConfig::rtu, a pty per unit bridged to the client's pty like a multi-drop RS-485
// bus), so the driver's serial path, CRC and unit-id handling run for real on both sides. For
// corrupted replies a second bridge sits between the driver's own pty and the simulator's line,
// as a noisy cable would.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <modbus/modbus.h>
#include <poll.h>
#include <pty.h>
#include <sys/stat.h>
#include <termios.h>
#include <unistd.h>

#include <atomic>
#include <cmath>
#include <filesystem>
#include <string>
#include <thread>

#include <boost/asio/detached.hpp>

#include "compass/drivers/sim/sim_rig.hpp"
#include "modbus_test_support.hpp"

namespace compass::drivers {
namespace {

using test::run;

/// A simulated rig without compass, serving table and encoder over RTU (and TCP).
struct RtuRig {
  explicit RtuRig(std::string link_path = {}) : rig(make_config(std::move(link_path))) { rig.start(); }

  static sim::SimRigConfig make_config(std::string link_path) {
    sim::SimRigConfig c;
    c.enable_compass = false;
    c.world.time_scale = 10.0;
    c.world.encoder.noise_counts = 0.0;
    c.world.start_angles.heading_deg = 123.456;
    c.server.rtu.enabled = true;
    c.server.rtu.link_path = std::move(link_path);
    return c;
  }

  sim::SimRig rig;
};

ModbusEndpoint rtu_endpoint(const std::string& path, int unit) {
  ModbusEndpoint e;
  e.transport = ModbusTransport::rtu;
  e.device = path;
  e.baud = 115200;
  e.parity = 'N';
  e.unit_id = unit;
  e.response_timeout_ms = 300;
  return e;
}

TurntableConfig rtu_table(const std::string& path) {
  TurntableConfig c;
  c.endpoint = rtu_endpoint(path, 1);
  return c;
}

EncoderConfig rtu_encoder(const std::string& path) {
  EncoderConfig c;
  c.endpoint = rtu_endpoint(path, 2);
  return c;
}

/// Reads one holding register over the rig's TCP server (the same register bank as RTU's).
int tcp_holding(const sim::SimRig& rig, int address) {
  modbus_t* ctx = modbus_new_tcp("127.0.0.1", rig.modbus_port());
  modbus_set_slave(ctx, 1);
  std::uint16_t value = 0;
  const bool ok = modbus_connect(ctx) == 0 && modbus_read_registers(ctx, address, 1, &value) == 1;
  modbus_close(ctx);
  modbus_free(ctx);
  return ok ? value : -1;
}

TEST(ModbusRtu, ReadsStatusAndWritesHeartbeatOverASerialLine) {
  RtuRig r;
  const std::string path = r.rig.modbus_rtu_path();
  ASSERT_EQ(path.rfind("/dev/pts/", 0), 0u) << path;
  boost::asio::io_context io;
  auto table = make_modbus_turntable(io.get_executor(), rtu_table(path));
  for (int i = 0; i < 7; ++i) {
    ASSERT_FALSE(run(io, table->async_move_to({123.456, 0.0, 0.0})));  // where it is; taken: counter +1
  }
  Result<TableStatus> s;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(10);
  do {
    s = run(io, table->async_read_status());
    ASSERT_TRUE(s) << s.error.message();
  } while (!s.value.in_position && std::chrono::steady_clock::now() < deadline);
  EXPECT_TRUE(s.value.homed);
  EXPECT_TRUE(s.value.in_position);
  EXPECT_EQ(s.value.command_counter, 7);
  EXPECT_DOUBLE_EQ(s.value.motor.heading_deg, 123.456);
  ASSERT_FALSE(run(io, table->async_heartbeat()));
  ASSERT_FALSE(run(io, table->async_heartbeat()));
  EXPECT_EQ(tcp_holding(r.rig, 8), 2);  // written over RTU, read over TCP: one register bank
  const auto c = r.rig.modbus_server().counters();
  EXPECT_EQ(c.heartbeats, 2u);
  EXPECT_EQ(c.commands, 7u);
}

TEST(ModbusRtu, OtherUnitIdTimesOut) {
  RtuRig r;
  boost::asio::io_context io;
  TurntableConfig c = rtu_table(r.rig.modbus_rtu_path());
  c.endpoint.unit_id = 5;  // nobody answers unit 5 on this line
  auto absent = make_modbus_turntable(io.get_executor(), c);
  EXPECT_EQ(run(io, absent->async_read_status()).error, Errc::timeout);
  EXPECT_EQ(r.rig.modbus_server().counters().requests, 0u);  // neither slave took it
  auto table = make_modbus_turntable(io.get_executor(), rtu_table(r.rig.modbus_rtu_path()));
  const auto s = run(io, table->async_read_status());
  EXPECT_TRUE(s) << s.error.message();
}

TEST(ModbusRtu, MovesTheSimulatedTableAndReadsTheEncoder) {
  const auto link = std::filesystem::temp_directory_path() / ("compass-rtu-" + std::to_string(::getpid()));
  {
    RtuRig r(link.string());
    ASSERT_EQ(r.rig.modbus_rtu_path(), link.string());
    ASSERT_EQ(std::filesystem::read_symlink(link).string(), r.rig.modbus_server().rtu_pty_path());
    boost::asio::io_context io;
    auto table = make_modbus_turntable(io.get_executor(), rtu_table(link.string()));
    auto encoder = make_modbus_encoder(io.get_executor(), rtu_encoder(link.string()));
    ASSERT_FALSE(run(io, table->async_move_to({90.0, -30.0, 0.0})));
    Result<TableStatus> s;
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(20);
    do {
      s = run(io, table->async_read_status());
      ASSERT_TRUE(s) << s.error.message();
    } while (!(s.value.in_position && !s.value.moving) && std::chrono::steady_clock::now() < deadline);
    EXPECT_TRUE(s.value.in_position);
    EXPECT_NEAR(s.value.motor.heading_deg, 90.0, 0.006);
    EXPECT_NEAR(s.value.motor.pitch_deg, -30.0, 0.006);
    const auto e = run(io, encoder->async_read());
    ASSERT_TRUE(e) << e.error.message();
    EXPECT_TRUE(e.value.valid);
    EXPECT_NEAR(e.value.angles.heading_deg, 90.0, 0.006);
    EXPECT_NEAR(e.value.angles.pitch_deg, -30.0, 0.006);
    r.rig.stop();
    EXPECT_FALSE(std::filesystem::is_symlink(link));  // removed at stop
  }
}

TEST(ModbusRtu, NoReplyTimesOutThenTheLineRecovers) {
  RtuRig r;
  boost::asio::io_context io;
  auto encoder = make_modbus_encoder(io.get_executor(), rtu_encoder(r.rig.modbus_rtu_path()));
  ASSERT_TRUE(run(io, encoder->async_read()));
  r.rig.modbus_server().set_no_reply(1);
  const auto lost = run(io, encoder->async_read());
  EXPECT_EQ(lost.error, Errc::timeout);
  EXPECT_TRUE(is_retryable(lost.error));
  const auto again = run(io, encoder->async_read());
  ASSERT_TRUE(again) << again.error.message();
  EXPECT_NEAR(again.value.angles.heading_deg, 123.456, 0.001);
  EXPECT_EQ(r.rig.modbus_server().counters().ignored, 1u);

  r.rig.modbus_server().set_exception(6, 1);  // busy, once
  EXPECT_EQ(run(io, encoder->async_read()).error, Errc::busy);
  EXPECT_TRUE(run(io, encoder->async_read()));
}

TEST(ModbusRtu, TableAndEncoderShareOneLineConcurrently) {
  RtuRig r;
  boost::asio::io_context io;
  auto table = make_modbus_turntable(io.get_executor(), rtu_table(r.rig.modbus_rtu_path()));
  auto encoder = make_modbus_encoder(io.get_executor(), rtu_encoder(r.rig.modbus_rtu_path()));
  int table_ok = 0;
  int encoder_ok = 0;
  auto poll_table = [&]() -> boost::asio::awaitable<void> {
    for (int i = 0; i < 30; ++i) {
      const auto s = co_await table->async_read_status();
      if (s && s.value.homed) ++table_ok;
      if (i % 5 == 0 && !co_await table->async_heartbeat()) ++table_ok;
    }
  };
  auto poll_encoder = [&]() -> boost::asio::awaitable<void> {
    for (int i = 0; i < 30; ++i) {
      const auto e = co_await encoder->async_read();
      if (e && std::abs(e.value.angles.heading_deg - 123.456) < 0.001) ++encoder_ok;
    }
  };
  boost::asio::co_spawn(io, poll_table(), boost::asio::detached);
  boost::asio::co_spawn(io, poll_encoder(), boost::asio::detached);
  io.run();
  EXPECT_EQ(table_ok, 36);  // two masters on one bus take turns: no exchange is lost
  EXPECT_EQ(encoder_ok, 30);
  EXPECT_EQ(r.rig.modbus_server().counters().heartbeats, 6u);
}

/// A pty for the driver, bridged byte for byte to the simulator's RTU line, corrupting every
/// n-th chunk coming back from the simulator.
class NoisyCable {
 public:
  NoisyCable(const std::string& line_path, unsigned corrupt_every) : corrupt_every_(corrupt_every) {
    char name[128] = {};
    if (::openpty(&master_, &slave_, name, nullptr, nullptr) == 0) path_ = name;
    line_ = ::open(line_path.c_str(), O_RDWR | O_NOCTTY);
    if (line_ >= 0) {
      termios t{};
      ::tcgetattr(line_, &t);
      ::cfmakeraw(&t);
      ::tcsetattr(line_, TCSANOW, &t);
    }
    bridge_ = std::thread([this] { bridge(); });
  }
  ~NoisyCable() {
    stop_ = true;
    bridge_.join();
    for (int fd : {master_, slave_, line_}) {
      if (fd >= 0) ::close(fd);
    }
  }
  bool ready() const { return !path_.empty() && line_ >= 0; }
  const std::string& client_path() const { return path_; }

 private:
  void bridge() {
    std::uint64_t n = 0;
    while (!stop_) {
      pollfd p[2] = {{master_, POLLIN, 0}, {line_, POLLIN, 0}};
      if (::poll(p, 2, 20) <= 0) continue;
      std::uint8_t buf[512];
      if (p[0].revents & POLLIN) {
        const auto k = ::read(master_, buf, sizeof buf);
        if (k > 0) [[maybe_unused]] auto w = ::write(line_, buf, static_cast<std::size_t>(k));
      }
      if (p[1].revents & POLLIN) {
        const auto k = ::read(line_, buf, sizeof buf);
        if (k > 0) {
          if (corrupt_every_ != 0 && ++n % corrupt_every_ == 0) buf[k - 1] ^= 0x5A;  // break the CRC
          [[maybe_unused]] auto w = ::write(master_, buf, static_cast<std::size_t>(k));
        }
      }
    }
  }

  int master_ = -1;
  int slave_ = -1;
  int line_ = -1;
  std::string path_;
  unsigned corrupt_every_;
  std::atomic<bool> stop_{false};
  std::thread bridge_;
};

TEST(ModbusRtu, BadCrcIsAProtocolErrorAndTheLineRecovers) {
  RtuRig r;
  boost::asio::io_context io;
  auto setup = make_modbus_turntable(io.get_executor(), rtu_table(r.rig.modbus_rtu_path()));
  for (int i = 0; i < 7; ++i) ASSERT_FALSE(run(io, setup->async_stop()));
  setup.reset();
  NoisyCable cable(r.rig.modbus_rtu_path(), 2);  // every second reply chunk is corrupted
  ASSERT_TRUE(cable.ready());
  auto table = make_modbus_turntable(io.get_executor(), rtu_table(cable.client_path()));
  int ok = 0;
  int garbled = 0;
  for (int i = 0; i < 8; ++i) {
    auto s = run(io, table->async_read_status());
    if (s) {
      ++ok;
      EXPECT_EQ(s.value.command_counter, 7);  // a good reply is never a corrupted one
    } else {
      EXPECT_TRUE(s.error == Errc::protocol_error || s.error == Errc::timeout) << s.error.message();
      EXPECT_TRUE(is_retryable(s.error));
      if (s.error == Errc::protocol_error) ++garbled;
    }
  }
  EXPECT_GT(ok, 0);
  EXPECT_GT(garbled, 0);
}

}  // namespace
}  // namespace compass::drivers
