// The Modbus drivers over RTU: a libmodbus RTU server on one pty, the driver on another, the two
// masters bridged byte for byte (as a null-modem cable would), so the driver's serial path, CRC
// and unit-id handling run for real.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <modbus/modbus.h>
#include <poll.h>
#include <pty.h>
#include <termios.h>
#include <unistd.h>

#include <atomic>
#include <string>
#include <thread>

#include "compass/drivers/register_codec.hpp"
#include "modbus_test_support.hpp"

namespace compass::drivers {
namespace {

using test::run;

struct Pty {
  int master = -1;
  int slave = -1;
  std::string path;
  Pty() {
    char name[128] = {};
    if (::openpty(&master, &slave, name, nullptr, nullptr) == 0) path = name;
  }
  ~Pty() {
    if (master >= 0) ::close(master);
    if (slave >= 0) ::close(slave);
  }
};

/// Two ptys joined master to master, and an RTU server (unit 1) on the second one.
class RtuBench {
 public:
  explicit RtuBench(std::uint8_t corrupt_every = 0) : corrupt_every_(corrupt_every) {
    map_ = modbus_mapping_new_start_address(0, 0, 0, 0, 0, 9, 0, 9);
    const auto heading = encode_i32(123456, WordOrder::high_word_first);
    map_->tab_input_registers[0] = 0x05;  // homed, in position
    map_->tab_input_registers[2] = 7;
    map_->tab_input_registers[3] = heading[0];
    map_->tab_input_registers[4] = heading[1];
    server_ = modbus_new_rtu(b_.path.c_str(), 115200, 'N', 8, 1);
    modbus_set_slave(server_, 1);
    ready_ = modbus_connect(server_) == 0;
    bridge_ = std::thread([this] { bridge(); });
    serve_ = std::thread([this] { serve(); });
  }
  ~RtuBench() {
    stop_ = true;
    bridge_.join();
    serve_.join();
    modbus_close(server_);
    modbus_free(server_);
    modbus_mapping_free(map_);
  }
  bool ready() const { return ready_ && !a_.path.empty() && !b_.path.empty(); }
  const std::string& client_path() const { return a_.path; }
  std::uint16_t holding(int address) const { return map_->tab_registers[address]; }

 private:
  void bridge() {
    std::uint64_t n = 0;
    while (!stop_) {
      pollfd p[2] = {{a_.master, POLLIN, 0}, {b_.master, POLLIN, 0}};
      if (::poll(p, 2, 20) <= 0) continue;
      std::uint8_t buf[512];
      if (p[0].revents & POLLIN) {
        const auto k = ::read(a_.master, buf, sizeof buf);
        if (k > 0) [[maybe_unused]] auto w = ::write(b_.master, buf, static_cast<std::size_t>(k));
      }
      if (p[1].revents & POLLIN) {
        const auto k = ::read(b_.master, buf, sizeof buf);
        if (k > 0) {
          if (corrupt_every_ != 0 && ++n % corrupt_every_ == 0) buf[k - 1] ^= 0x5A;  // break the CRC
          [[maybe_unused]] auto w = ::write(a_.master, buf, static_cast<std::size_t>(k));
        }
      }
    }
  }
  void serve() {
    std::uint8_t query[MODBUS_RTU_MAX_ADU_LENGTH];
    const int fd = modbus_get_socket(server_);
    while (!stop_) {
      pollfd p{fd, POLLIN, 0};
      if (::poll(&p, 1, 20) <= 0) continue;
      const int rc = modbus_receive(server_, query);
      if (rc > 0) modbus_reply(server_, query, rc, map_);
    }
  }

  Pty a_;
  Pty b_;
  std::uint8_t corrupt_every_;
  modbus_t* server_ = nullptr;
  modbus_mapping_t* map_ = nullptr;
  bool ready_ = false;
  std::atomic<bool> stop_{false};
  std::thread bridge_;
  std::thread serve_;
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

TEST(ModbusRtu, ReadsStatusAndWritesHeartbeatOverASerialLine) {
  RtuBench bench;
  ASSERT_TRUE(bench.ready());
  boost::asio::io_context io;
  TurntableConfig c;
  c.endpoint = rtu_endpoint(bench.client_path(), 1);
  auto table = make_modbus_turntable(io.get_executor(), c);
  auto s = run(io, table->async_read_status());
  ASSERT_TRUE(s) << s.error.message();
  EXPECT_TRUE(s.value.homed);
  EXPECT_TRUE(s.value.in_position);
  EXPECT_EQ(s.value.command_counter, 7);
  EXPECT_DOUBLE_EQ(s.value.motor.heading_deg, 123.456);
  ASSERT_FALSE(run(io, table->async_heartbeat()));
  ASSERT_FALSE(run(io, table->async_heartbeat()));
  EXPECT_EQ(bench.holding(8), 2);
}

TEST(ModbusRtu, OtherUnitIdTimesOut) {
  RtuBench bench;
  ASSERT_TRUE(bench.ready());
  boost::asio::io_context io;
  TurntableConfig c;
  c.endpoint = rtu_endpoint(bench.client_path(), 5);  // nobody answers unit 5 on this line
  auto table = make_modbus_turntable(io.get_executor(), c);
  EXPECT_EQ(run(io, table->async_read_status()).error, Errc::timeout);
}

TEST(ModbusRtu, BadCrcIsAProtocolErrorAndTheLineRecovers) {
  RtuBench bench(2);  // every second reply chunk from the server is corrupted
  ASSERT_TRUE(bench.ready());
  boost::asio::io_context io;
  TurntableConfig c;
  c.endpoint = rtu_endpoint(bench.client_path(), 1);
  auto table = make_modbus_turntable(io.get_executor(), c);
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
