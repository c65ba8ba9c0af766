// The simulated Modbus server as any client sees it, driven with plain libmodbus: the heartbeat
// disarm of the contract, the idle timeout that keeps idle and slowloris sockets from holding
// every connection slot, and the accept-and-close fault.
#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <modbus/modbus.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <array>
#include <atomic>
#include <chrono>
#include <memory>
#include <optional>
#include <thread>
#include <vector>

#include "modbus_test_support.hpp"

namespace compass::drivers {
namespace {

using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

/// A plain libmodbus TCP client of one unit.
class Client {
 public:
  explicit Client(std::uint16_t port, int unit_id = 1, std::chrono::seconds response_timeout = 5s)
      : ctx_(modbus_new_tcp("127.0.0.1", port)) {
    modbus_set_slave(ctx_, unit_id);
    modbus_set_response_timeout(ctx_, static_cast<std::uint32_t>(response_timeout.count()), 0);
    connected_ = modbus_connect(ctx_) == 0;
  }
  ~Client() {
    modbus_close(ctx_);
    modbus_free(ctx_);
  }
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  bool connected() const { return connected_; }
  bool write(int address, std::uint16_t value) { return modbus_write_register(ctx_, address, value) == 1; }
  /// Status bits and fault code (input registers 0 and 1).
  std::optional<std::array<std::uint16_t, 2>> status() {
    std::array<std::uint16_t, 2> r{};
    if (modbus_read_input_registers(ctx_, 0, 2, r.data()) != 2) return std::nullopt;
    return r;
  }

 private:
  modbus_t* ctx_;
  bool connected_ = false;
};

bool faulted_with_heartbeat_lost(const std::array<std::uint16_t, 2>& s) {
  return (s[0] & table_status_bit::fault) != 0 && (s[0] & table_status_bit::heartbeat_lost) != 0 &&
         s[1] == static_cast<std::uint16_t>(TableFault::heartbeat_lost);
}

bool no_fault(const std::array<std::uint16_t, 2>& s) {
  return (s[0] & (table_status_bit::fault | table_status_bit::heartbeat_lost)) == 0 && s[1] == 0;
}

TEST(SimModbusServer, HeartbeatZeroDisarmsTheWatchdogAndANonzeroValueArmsItAgain) {
  sim::SimWorldConfig w;
  w.clock = sim::SimClock::stepped;  // the 2 s watchdog on sim time: exact under any load
  w.command_latency_ms = 0;
  sim::SimWorld world(w);
  sim::SimModbusServer server({}, world);
  server.start();
  Client c(server.port());
  ASSERT_TRUE(c.connected());
  constexpr int kHeartbeat = 8;
  constexpr int kCommand = 7;

  // armed -> lost -> fault 5
  ASSERT_TRUE(c.write(kHeartbeat, 1));
  EXPECT_TRUE(world.heartbeat_armed());
  world.advance(1990ms);
  EXPECT_TRUE(no_fault(c.status().value()));
  world.advance(20ms);
  EXPECT_TRUE(faulted_with_heartbeat_lost(c.status().value()));
  // writing 0 does not clear a latched loss; clear fault does, and leaves the watchdog disarmed
  ASSERT_TRUE(c.write(kHeartbeat, 0));
  EXPECT_TRUE(faulted_with_heartbeat_lost(c.status().value()));
  ASSERT_TRUE(c.write(kCommand, 4));
  EXPECT_TRUE(no_fault(c.status().value()));
  EXPECT_FALSE(world.heartbeat_armed());

  // armed -> 0 (a clean end of the session) -> no fault, however long nothing is written
  ASSERT_TRUE(c.write(kHeartbeat, 2));
  EXPECT_TRUE(world.heartbeat_armed());
  world.advance(1000ms);
  ASSERT_TRUE(c.write(kHeartbeat, 0));
  EXPECT_FALSE(world.heartbeat_armed());
  world.advance(2500ms);
  EXPECT_TRUE(no_fault(c.status().value()));
  world.advance(60s);
  EXPECT_TRUE(no_fault(c.status().value()));

  // the next nonzero value arms it again, even the value it had before the disarm
  ASSERT_TRUE(c.write(kHeartbeat, 2));
  EXPECT_TRUE(world.heartbeat_armed());
  world.advance(1990ms);
  EXPECT_TRUE(no_fault(c.status().value()));
  world.advance(20ms);
  EXPECT_TRUE(faulted_with_heartbeat_lost(c.status().value()));
  EXPECT_EQ(server.counters().heartbeats, 5u);  // every write of register 8 counted, zeros included
}

/// Connects a raw TCP socket to the server (blocking); -1 on failure.
int connect_socket(std::uint16_t port) {
  const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_port = htons(port);
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (fd >= 0 && ::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0) return fd;
  if (fd >= 0) ::close(fd);
  return -1;
}

/// True once the peer closed `fd` (end of file or reset), within `timeout`.
bool closed_by_peer(int fd, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  while (Clock::now() < deadline) {
    pollfd p{fd, POLLIN, 0};
    if (::poll(&p, 1, 50) > 0) {
      char byte;
      const auto n = ::recv(fd, &byte, 1, MSG_DONTWAIT);
      if (n == 0 || (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK)) return true;
    }
  }
  return false;
}

/// A request that does not end: a write of 123 registers (246 data bytes) whose data comes one
/// byte every 50 ms (well within libmodbus's 0.5 s byte timeout, so 12 s for the request),
/// until the server closes the socket.
class Slowloris {
 public:
  explicit Slowloris(int fd) : fd_(fd) {
    thread_ = std::thread([this] {
      const std::uint8_t header[] = {0x00, 0x01, 0x00, 0x00, 0x00, 0xFD, 0x01, 0x10, 0x00, 0x00, 0x00, 0x7B, 0xF6};
      if (::send(fd_, header, sizeof header, MSG_NOSIGNAL) != static_cast<ssize_t>(sizeof header)) return;
      while (!stop_) {
        const std::uint8_t byte = 0x03;
        if (::send(fd_, &byte, 1, MSG_NOSIGNAL) != 1) {
          cut_off_ = true;
          return;
        }
        std::this_thread::sleep_for(50ms);
      }
    });
  }
  ~Slowloris() {
    stop_ = true;
    thread_.join();
    ::close(fd_);
  }
  int fd() const { return fd_; }
  /// True once the server cut it off while it was still sending.
  bool cut_off() const { return cut_off_; }

 private:
  int fd_;
  std::thread thread_;
  std::atomic<bool> stop_{false};
  std::atomic<bool> cut_off_{false};
};

TEST(SimModbusServer, IdleAndSlowlorisSocketsDoNotDenyANewClient) {
  sim::SimWorld world(test::Station::quiet_world());
  sim::SimServerConfig sc;
  sc.idle_timeout_ms = 300;  // the default is 10 s; the rule is the same
  ASSERT_EQ(sc.max_connections, 16);
  sim::SimModbusServer server(sc, world);
  server.start();
  // 16 sockets that never send and 4 that trickle a request that never ends: 20 > 16 slots
  std::vector<int> idle;
  for (int i = 0; i < 16; ++i) {
    idle.push_back(connect_socket(server.port()));
    ASSERT_GE(idle.back(), 0);
  }
  std::vector<std::unique_ptr<Slowloris>> slow;
  for (int i = 0; i < 4; ++i) {
    const int fd = connect_socket(server.port());
    ASSERT_GE(fd, 0);
    slow.push_back(std::make_unique<Slowloris>(fd));
  }
  // A new client is served, however busy the machine (without an idle timeout, never).
  bool served = false;
  const auto deadline = Clock::now() + 30s;
  while (!served && Clock::now() < deadline) {
    Client c(server.port(), 1, 2s);
    served = c.connected() && c.status().has_value();
    if (!served) std::this_thread::sleep_for(20ms);
  }
  EXPECT_TRUE(served) << "the idle sockets still hold every slot";
  for (int fd : idle) EXPECT_TRUE(closed_by_peer(fd, 30s));
  for (const auto& s : slow) {
    EXPECT_TRUE(closed_by_peer(s->fd(), 30s));
    const auto cut_deadline = Clock::now() + 30s;
    while (!s->cut_off() && Clock::now() < cut_deadline) std::this_thread::sleep_for(10ms);
    EXPECT_TRUE(s->cut_off()) << "a slowloris socket was not cut off while still sending";
  }
  const auto counters = server.counters();
  EXPECT_GE(counters.connections_accepted, 17u);     // the 16 slots were taken ...
  EXPECT_GE(counters.idle_connections_closed, 16u);  // ... and given back by the idle timeout
  for (int fd : idle) ::close(fd);
}

TEST(SimModbusServer, AReplyDelayLongerThanTheIdleTimeoutIsNotIdleness) {
  sim::SimWorld world(test::Station::quiet_world());
  sim::SimServerConfig sc;
  sc.idle_timeout_ms = 1000;
  sc.faults.reply_delay = 1500ms;  // the connection waits for its reply, it is not idle
  sim::SimModbusServer server(sc, world);
  server.start();
  Client c(server.port(), 1, 10s);
  ASSERT_TRUE(c.connected());
  EXPECT_TRUE(c.status().has_value());
  EXPECT_EQ(server.counters().idle_connections_closed, 0u);
}

TEST(SimModbusServer, ADropForOneFunctionCodeLeavesTheOthersAlone) {
  sim::SimWorld world(test::Station::quiet_world());
  sim::SimModbusServer server({}, world);
  server.start();
  Client heartbeat(server.port());
  Client reader(server.port());
  ASSERT_TRUE(heartbeat.connected() && reader.connected());
  server.drop_connection_after(1, 4);  // one more read, then the next read's connection closes
  for (int i = 0; i < 5; ++i) EXPECT_TRUE(heartbeat.write(8, static_cast<std::uint16_t>(i + 1)));  // writes: not counted
  EXPECT_TRUE(reader.status().has_value());
  EXPECT_FALSE(reader.status().has_value());  // dropped
  EXPECT_TRUE(heartbeat.write(8, 9));         // the writer's connection is untouched
  EXPECT_EQ(server.counters().dropped_connections, 1u);
  server.stop();
}

TEST(SimModbusServer, AcceptAndCloseForNConnectionsAlwaysOrWhenTheSlotsAreFull) {
  sim::SimWorld world(test::Station::quiet_world());
  sim::SimServerConfig sc;
  sc.faults.accept_and_close = 2;  // from the configuration: the first two connections
  sim::SimModbusServer server(sc, world);
  server.start();
  const auto attempt = [&] {
    Client c(server.port());
    return c.connected() && c.status().has_value();  // the TCP connect itself succeeds
  };
  EXPECT_FALSE(attempt());
  EXPECT_FALSE(attempt());
  EXPECT_TRUE(attempt());
  EXPECT_EQ(server.counters().connections_closed_on_accept, 2u);
  EXPECT_EQ(server.counters().connections_accepted, 1u);

  server.close_on_accept(-1);  // every connection
  for (int i = 0; i < 5; ++i) EXPECT_FALSE(attempt());
  EXPECT_EQ(server.counters().connections_closed_on_accept, 7u);
  // the station's driver sees it as a lost connection, every time
  test::Station st;  // its own server, same fault
  st.server.close_on_accept(-1);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  for (int i = 0; i < 3; ++i) EXPECT_EQ(test::run(st.io, table->async_read_status()).error, Errc::connection_lost);
  st.server.close_on_accept(0);
  EXPECT_TRUE(test::run(st.io, table->async_read_status()));
  server.close_on_accept(0);
  EXPECT_TRUE(attempt());

  // slots full: with one slot held by a live client, the next connection is closed at once
  sim::SimServerConfig one;
  one.max_connections = 1;
  sim::SimModbusServer small(one, world);
  small.start();
  Client holder(small.port());
  ASSERT_TRUE(holder.status().has_value());
  Client second(small.port());
  EXPECT_TRUE(second.connected());
  EXPECT_FALSE(second.status().has_value());
  EXPECT_EQ(small.counters().connections_closed_on_accept, 1u);
  EXPECT_TRUE(holder.status().has_value());  // the live client is untouched
}

}  // namespace
}  // namespace compass::drivers
