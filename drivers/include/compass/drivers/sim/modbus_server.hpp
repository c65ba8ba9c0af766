// The simulated turntable controller (unit 1) and encoder (unit 2) as a real Modbus TCP server,
// and optionally as two slaves on a simulated Modbus RTU line (a pty).
//
// In: Modbus requests from any number of clients on 127.0.0.1:port, and with `rtu.enabled` from
// the one RTU master on the client side of a pty (rtu_path()). Out: replies built from
// the SimWorld (status, positions, counts) and register writes passed on to it (setpoints,
// mailbox command, max rate, heartbeat), before the write is acknowledged, as a device takes
// a write before it answers. Requests for other unit ids get exception 11
// (gateway target failed to respond). Communication faults (no reply, delayed reply,
// exception replies, dropped connections) are injected by configuration and at run time.
// One listener thread accepts; every connection is served on its own thread, so a delayed
// reply holds up only its own client. The RTU line is a multi-drop bus: a bridge thread copies
// the master's bytes to one pty per unit, where a libmodbus RTU server for that unit id answers
// (frames for other ids are ignored, as a slave on RS-485 does, so an absent id times out) and
// its replies are copied back. TCP and RTU requests share the register bank, the fault knobs
// and the counters; on RTU a "dropped connection" is a request left unanswered.
// Over TCP a connection that sends no complete request for idle_timeout_ms is closed (so idle
// or slowloris sockets cannot hold every slot), and one accepted while all max_connections
// slots are taken is closed at once, as the accept_and_close fault does on demand.
//
// Thread safety: start()/stop() from the owning thread; every other member function may be
// called from any thread at any time.
#pragma once

#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <string>

#include "compass/drivers/modbus.hpp"
#include "compass/drivers/sim/sim_world.hpp"

namespace compass::drivers::sim {

/// Which register table a request reads or writes.
enum class RegisterKind { holding, input, bits };

/// Communication faults. Counts are of requests received (all units, all connections) from the
/// moment the fault is set; each fault expires by itself once its count is used up.
struct ModbusFaults {
  int no_reply_requests = 0;            ///< ignore the next N requests (the client times out)
  std::chrono::milliseconds no_reply_for{0};  ///< ignore every request for this long (wall)
  std::chrono::milliseconds reply_delay{0};   ///< answer every request this much later
  std::uint8_t exception_code = 0;      ///< answer with this Modbus exception ...
  int exception_requests = 0;           ///< ... for the next N requests (0 with a code: none)
  int exception_address = -1;           ///< ... or whenever a request touches this register
  int exception_unit_id = 1;            ///< (the unit whose register `exception_address` is)
  RegisterKind exception_kind = RegisterKind::holding;  ///< (and its table)
  int drop_after_requests = -1;         ///< answer N more requests, then close the connection
                                        ///< on which the next one arrives (-1: never)
  int drop_function_code = 0;           ///< only requests with this Modbus function code count
                                        ///< and are dropped (e.g. 4: a status or encoder read,
                                        ///< never a heartbeat write); 0: any request
  int accept_and_close = 0;             ///< close the next N TCP connections as soon as they are
                                        ///< accepted (-1: every one, 0: none)
};

/// The RTU line (in addition to TCP). The client opens rtu_path() with these settings; a pty
/// ignores the baud rate, but libmodbus's framing timeouts follow it.
struct SimRtuConfig {
  bool enabled = false;
  std::string link_path;  ///< when set, a symlink to the client-side pty (replaced, removed at stop)
  int baud = 115200;
  char parity = 'N';      ///< 'N', 'E' or 'O'; 8 data bits, 1 stop bit
};

struct SimServerConfig {
  std::string host = "127.0.0.1";
  std::uint16_t port = 0;       ///< 0 = any free port (see SimModbusServer::port())
  int turntable_unit_id = 1;
  int encoder_unit_id = 2;
  TurntableRegisterMap turntable_registers;
  EncoderRegisterMap encoder_registers;
  int max_connections = 16;   ///< TCP; a connection beyond them is accepted and closed at once
  /// A TCP connection that sends no complete request for this long (wall) is closed; 0 = never.
  /// A controller that stays connected talks at least once a second (its heartbeat).
  int idle_timeout_ms = 10000;
  ModbusFaults faults;
  SimRtuConfig rtu;
};

/// What the server has seen since start(), for tests.
struct ServerCounters {
  std::uint64_t connections_accepted = 0;  ///< TCP connections served
  std::uint64_t connections_closed_on_accept = 0;  ///< accepted and closed at once (fault, slots full)
  std::uint64_t idle_connections_closed = 0;  ///< closed after idle_timeout_ms without a request
  std::uint64_t requests = 0;         ///< complete requests received
  std::uint64_t replies = 0;          ///< normal replies sent
  std::uint64_t exceptions = 0;       ///< exception replies sent
  std::uint64_t ignored = 0;          ///< requests left unanswered on purpose
  std::uint64_t dropped_connections = 0;  ///< connections closed on purpose
  std::uint64_t writes = 0;           ///< write requests to the turntable (fc 6, 16, 23)
  std::uint64_t commands = 0;         ///< non-zero writes to the command register
  std::uint64_t heartbeats = 0;       ///< writes to the heartbeat register
};

class SimModbusServer {
 public:
  SimModbusServer(SimServerConfig config, SimWorld& world);
  ~SimModbusServer();
  SimModbusServer(const SimModbusServer&) = delete;
  SimModbusServer& operator=(const SimModbusServer&) = delete;

  /// Binds and listens; returns once clients can connect. Throws std::runtime_error naming
  /// the address when the port cannot be bound.
  void start();
  /// Closes every connection and joins the threads. Idempotent.
  void stop();

  /// The bound port (valid after start()).
  std::uint16_t port() const noexcept;
  const std::string& host() const noexcept;
  /// The RTU device a client opens (link_path when configured, else the pty, /dev/pts/N);
  /// empty when RTU is disabled or the server is not started.
  std::string rtu_path() const;
  /// The client-side pty itself (/dev/pts/N); empty when RTU is disabled or not started.
  std::string rtu_pty_path() const;
  const SimServerConfig& config() const noexcept;

  // ---- fault knobs ----
  void set_faults(const ModbusFaults& faults);
  ModbusFaults faults() const;
  void set_no_reply(int requests);
  void set_no_reply_for(std::chrono::milliseconds duration);
  void set_reply_delay(std::chrono::milliseconds delay);
  void set_exception(std::uint8_t code, int requests);
  void set_exception_on_register(int unit_id, int address, std::uint8_t code,
                                 RegisterKind kind = RegisterKind::holding);
  /// Answers `requests` more requests (with `function_code`, or any when 0), then closes the
  /// connection of the next one.
  void drop_connection_after(int requests, int function_code = 0);
  /// Closes the next `connections` TCP connections as soon as they are accepted (-1: every
  /// one, 0: none).
  void close_on_accept(int connections);
  void clear_faults();

  ServerCounters counters() const;
  /// Connections currently open.
  int open_connections() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace compass::drivers::sim
