// The simulated table and encoder served over Modbus TCP and RTU (libmodbus server API).
#include "compass/drivers/sim/modbus_server.hpp"

#include <arpa/inet.h>
#include <fcntl.h>
#include <modbus/modbus.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <termios.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <list>
#include <mutex>
#include <stdexcept>
#include <system_error>
#include <string>
#include <thread>

#include "compass/drivers/register_codec.hpp"

namespace compass::drivers::sim {

namespace {

using Clock = std::chrono::steady_clock;

struct ModbusFree {
  void operator()(modbus_t* ctx) const {
    if (ctx != nullptr) modbus_free(ctx);
  }
};
struct MappingFree {
  void operator()(modbus_mapping_t* m) const {
    if (m != nullptr) modbus_mapping_free(m);
  }
};
using ContextPtr = std::unique_ptr<modbus_t, ModbusFree>;
using MappingPtr = std::unique_ptr<modbus_mapping_t, MappingFree>;

int max_end(std::initializer_list<std::pair<std::uint16_t, int>> fields) {
  int end = 0;
  for (const auto& [address, width] : fields) end = std::max(end, address + width);
  return end;
}

void put32(std::uint16_t* regs, std::uint16_t address, std::uint32_t value, WordOrder order) {
  const auto words = encode_u32(value, order);
  regs[address] = words[0];
  regs[address + 1] = words[1];
}

/// The register range a write request changes (fc 6, 16, 23); count 0 for anything else.
struct WriteRange {
  int address = 0;
  int count = 0;
  RegisterKind kind = RegisterKind::holding;
};

WriteRange write_range(const std::uint8_t* query, int header, int length) {
  const auto u16 = [&](int offset) {
    return offset + 1 < length ? (query[offset] << 8) | query[offset + 1] : 0;
  };
  switch (query[header]) {
    case MODBUS_FC_WRITE_SINGLE_REGISTER: return {u16(header + 1), 1};
    case MODBUS_FC_WRITE_MULTIPLE_REGISTERS: return {u16(header + 1), u16(header + 3)};
    case MODBUS_FC_WRITE_AND_READ_REGISTERS: return {u16(header + 5), u16(header + 7)};
    default: return {};
  }
}

/// The register range any request touches (reads and writes).
WriteRange touched_range(const std::uint8_t* query, int header, int length) {
  const auto u16 = [&](int offset) {
    return offset + 1 < length ? (query[offset] << 8) | query[offset + 1] : 0;
  };
  switch (query[header]) {
    case MODBUS_FC_READ_HOLDING_REGISTERS:
    case MODBUS_FC_WRITE_MULTIPLE_REGISTERS:
      return {u16(header + 1), u16(header + 3)};
    case MODBUS_FC_READ_INPUT_REGISTERS:
      return {u16(header + 1), u16(header + 3), RegisterKind::input};
    case MODBUS_FC_READ_COILS:
    case MODBUS_FC_READ_DISCRETE_INPUTS:
    case MODBUS_FC_WRITE_MULTIPLE_COILS:
      return {u16(header + 1), u16(header + 3), RegisterKind::bits};
    case MODBUS_FC_WRITE_SINGLE_REGISTER:
      return {u16(header + 1), 1};
    case MODBUS_FC_WRITE_SINGLE_COIL:
      return {u16(header + 1), 1, RegisterKind::bits};
    case MODBUS_FC_WRITE_AND_READ_REGISTERS: {
      // either block counts
      const int ra = u16(header + 1);
      const int rc = u16(header + 3);
      const int wa = u16(header + 5);
      const int wc = u16(header + 7);
      const int lo = std::min(ra, wa);
      return {lo, std::max(ra + rc, wa + wc) - lo};
    }
    default: return {};
  }
}

/// One pty: the master end (the bridge's) and the slave end's path. `slave` stays open when the
/// pty is kept for a client, so that the master reads nothing but data between its sessions.
struct Pty {
  int master = -1;
  int slave = -1;
  std::string path;

  Pty() = default;
  Pty(const Pty&) = delete;
  Pty& operator=(const Pty&) = delete;
  ~Pty() { close(); }

  void open(bool keep_slave) {
    master = ::posix_openpt(O_RDWR | O_NOCTTY | O_CLOEXEC);
    if (master < 0) throw std::system_error(errno, std::generic_category(), "sim server: posix_openpt");
    char name[128] = {};
    if (::grantpt(master) != 0 || ::unlockpt(master) != 0 || ::ptsname_r(master, name, sizeof name) != 0)
      throw std::system_error(errno, std::generic_category(), "sim server: pty");
    path = name;
    const int fd = ::open(name, O_RDWR | O_NOCTTY | O_CLOEXEC);
    if (fd < 0) throw std::system_error(errno, std::generic_category(), "sim server: open " + path);
    termios t{};
    ::tcgetattr(fd, &t);
    ::cfmakeraw(&t);  // no echo, no line editing, before any client sees the line
    ::tcsetattr(fd, TCSANOW, &t);
    if (keep_slave) {
      slave = fd;
    } else {
      ::close(fd);
    }
  }
  void close() {
    if (slave >= 0) ::close(slave);
    if (master >= 0) ::close(master);
    slave = master = -1;
  }
};

void write_all(int fd, const std::uint8_t* data, std::size_t size) {
  while (size > 0) {
    const auto n = ::write(fd, data, size);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) return;  // a full pty: the bytes are lost, as on a line nobody listens to
    data += n;
    size -= static_cast<std::size_t>(n);
  }
}

}  // namespace

struct SimModbusServer::Impl {
  Impl(SimServerConfig c, SimWorld& w) : config(std::move(c)), world(w) {}

  SimServerConfig config;
  SimWorld& world;
  ContextPtr listen_ctx;
  int listen_fd = -1;
  int wake[2] = {-1, -1};
  std::uint16_t bound_port = 0;
  std::thread listener;

  struct Connection {
    std::thread thread;
    std::atomic<bool> finished{false};
    // guarded by the server's mutex:
    int fd = -1;                    ///< -1 once shut down (idle) or closed by its thread
    Clock::time_point last_request;  ///< accepted, or the last complete request handled
    bool busy = false;              ///< handling a request (a reply delay is not idleness)
  };

  mutable std::mutex mutex;  // everything below
  ModbusFaults faults;
  Clock::time_point no_reply_until{};
  ServerCounters counters;
  MappingPtr table_map;
  MappingPtr encoder_map;
  std::list<std::unique_ptr<Connection>> connections;
  int open = 0;

  // The RTU line: the client's pty, one pty per unit with its RTU server, and their threads.
  Pty rtu_client;
  Pty rtu_units[2];
  ContextPtr rtu_ctx[2];
  std::thread rtu_bridge;
  std::thread rtu_serve[2];
  bool rtu_link_made = false;

  void set_faults_locked(const ModbusFaults& f) {
    faults = f;
    no_reply_until = f.no_reply_for.count() > 0 ? Clock::now() + f.no_reply_for : Clock::time_point{};
  }

  bool stopping() const {
    pollfd p{wake[0], POLLIN, 0};
    return ::poll(&p, 1, 0) > 0;
  }

  /// Blocks until `fd` has data (or was closed); false when the server is stopping.
  bool wait_readable(int fd) const {
    for (;;) {
      pollfd p[2] = {{fd, POLLIN, 0}, {wake[0], POLLIN, 0}};
      if (::poll(p, 2, -1) >= 0) return p[1].revents == 0;
      if (errno != EINTR) return false;
    }
  }

  /// Waits up to `delay` (wall); false when the server is stopping.
  bool wait_for(std::chrono::milliseconds delay) const {
    pollfd p{wake[0], POLLIN, 0};
    return ::poll(&p, 1, static_cast<int>(delay.count())) == 0;
  }

  void sync_table_inputs() {
    const TurntableRegisterMap& r = config.turntable_registers;
    const TableStatus t = world.table_status();
    std::uint16_t bits = 0;
    if (t.homed) bits |= table_status_bit::homed;
    if (t.moving) bits |= table_status_bit::moving;
    if (t.in_position) bits |= table_status_bit::in_position;
    if (t.fault) bits |= table_status_bit::fault;
    if (t.estop) bits |= table_status_bit::estop;
    if (t.heartbeat_lost) bits |= table_status_bit::heartbeat_lost;
    std::uint16_t* in = table_map->tab_input_registers;
    in[r.status] = bits;
    in[r.fault_code] = static_cast<std::uint16_t>(t.fault_code);
    in[r.command_counter] = t.command_counter;
    const double u = r.angle_units_per_deg;
    put32(in, r.heading, static_cast<std::uint32_t>(angle_to_raw(t.motor.heading_deg, u)), r.word_order);
    put32(in, r.pitch, static_cast<std::uint32_t>(angle_to_raw(t.motor.pitch_deg, u)), r.word_order);
    put32(in, r.roll, static_cast<std::uint32_t>(angle_to_raw(t.motor.roll_deg, u)), r.word_order);
    table_map->tab_registers[r.command] = world.pending_command();
  }

  void sync_encoder_inputs() {
    const EncoderRegisterMap& r = config.encoder_registers;
    const EncoderCounts e = world.encoder_counts();
    std::uint16_t* in = encoder_map->tab_input_registers;
    put32(in, r.heading, e.heading, r.word_order);
    put32(in, r.pitch, e.pitch, r.word_order);
    put32(in, r.roll, e.roll, r.word_order);
    std::uint16_t bits = 0;
    if (e.valid) bits |= encoder_status_bit::valid;
    if (e.overspeed) bits |= encoder_status_bit::overspeed;
    if (e.battery_low) bits |= encoder_status_bit::battery_low;
    in[r.status] = bits;
  }

  /// The holding registers a valid write request (fc 6, 16, 23) sets, stored into the map
  /// before the reply (modbus_reply stores the same values again), so that the world has taken
  /// a write by the time the client sees it acknowledged, as a real device has. Count 0 for
  /// anything modbus_reply would refuse.
  WriteRange store_table_writes(const std::uint8_t* query, int header, int length) {
    const auto u16 = [&](int offset) { return (query[offset] << 8) | query[offset + 1]; };
    const WriteRange w = write_range(query, header, length);
    const int registers = table_map->nb_registers;
    if (w.count <= 0 || w.address + w.count > registers) return {};
    int first = 0;  // offset of the first value in the query
    switch (query[header]) {
      case MODBUS_FC_WRITE_SINGLE_REGISTER:
        first = header + 3;
        break;
      case MODBUS_FC_WRITE_MULTIPLE_REGISTERS:
        if (length <= header + 5 || w.count > MODBUS_MAX_WRITE_REGISTERS || query[header + 5] != 2 * w.count) return {};
        first = header + 6;
        break;
      case MODBUS_FC_WRITE_AND_READ_REGISTERS: {
        if (length <= header + 9) return {};
        const int read_address = u16(header + 1);
        const int read_count = u16(header + 3);
        if (read_count < 1 || read_count > MODBUS_MAX_WR_READ_REGISTERS || read_address + read_count > registers ||
            w.count > MODBUS_MAX_WR_WRITE_REGISTERS || query[header + 9] != 2 * w.count)
          return {};
        first = header + 10;
        break;
      }
      default:
        return {};
    }
    if (first + 2 * w.count > length) return {};
    for (int i = 0; i < w.count; ++i) {
      table_map->tab_registers[w.address + i] = static_cast<std::uint16_t>(u16(first + 2 * i));
    }
    return w;
  }

  void apply_table_writes(WriteRange w) {
    const TurntableRegisterMap& r = config.turntable_registers;
    if (w.count <= 0 || w.address + w.count > table_map->nb_registers) return;  // refused by modbus_reply
    ++counters.writes;
    const std::uint16_t* hold = table_map->tab_registers;
    const auto written = [&](int address) { return address >= w.address && address < w.address + w.count; };
    if (written(r.max_rate)) world.set_max_rate(raw_to_rate(hold[r.max_rate], r.rate_units_per_deg_per_s));
    if (written(r.heartbeat)) {
      ++counters.heartbeats;
      world.write_heartbeat(hold[r.heartbeat]);
    }
    if (written(r.command) && hold[r.command] != 0) {
      ++counters.commands;
      RawSetpoints sp;
      sp.heading = decode_i32(hold + r.heading_setpoint, r.word_order);
      sp.pitch = decode_i32(hold + r.pitch_setpoint, r.word_order);
      sp.roll = decode_i32(hold + r.roll_setpoint, r.word_order);
      sp.units_per_deg = r.angle_units_per_deg;
      world.post_command(hold[r.command], sp);
    }
  }

  enum class Outcome { keep, close };

  Outcome handle(modbus_t* ctx, const std::uint8_t* query, int length) {
    const int header = modbus_get_header_length(ctx);
    if (length <= header) return Outcome::keep;
    const int unit = query[header - 1];
    std::chrono::milliseconds delay{0};
    {
      std::lock_guard lock(mutex);
      ++counters.requests;
      const bool droppable = faults.drop_function_code == 0 || query[header] == faults.drop_function_code;
      if (droppable && faults.drop_after_requests == 0) {
        faults.drop_after_requests = -1;
        ++counters.dropped_connections;
        return Outcome::close;
      }
      if (droppable && faults.drop_after_requests > 0) --faults.drop_after_requests;
      if (faults.no_reply_requests > 0) {
        --faults.no_reply_requests;
        ++counters.ignored;
        return Outcome::keep;
      }
      if (Clock::now() < no_reply_until) {
        ++counters.ignored;
        return Outcome::keep;
      }
      delay = faults.reply_delay;
    }
    if (delay.count() > 0 && !wait_for(delay)) return Outcome::close;

    std::lock_guard lock(mutex);
    const bool is_table = unit == config.turntable_unit_id;
    const bool is_encoder = unit == config.encoder_unit_id;
    int exception = 0;
    if (!is_table && !is_encoder) {
      exception = MODBUS_EXCEPTION_GATEWAY_TARGET;
    } else if (faults.exception_code != 0 && faults.exception_requests > 0) {
      --faults.exception_requests;
      exception = faults.exception_code;
    } else if (faults.exception_code != 0 && faults.exception_address >= 0 && unit == faults.exception_unit_id) {
      const WriteRange t = touched_range(query, header, length);
      if (t.kind == faults.exception_kind && faults.exception_address >= t.address &&
          faults.exception_address < t.address + t.count) {
        exception = faults.exception_code;
      }
    }
    if (exception != 0) {
      ++counters.exceptions;
      if (modbus_reply_exception(ctx, query, static_cast<unsigned>(exception)) < 0) return Outcome::close;
      return Outcome::keep;
    }
    if (is_table) {
      sync_table_inputs();
      apply_table_writes(store_table_writes(query, header, length));
    } else {
      sync_encoder_inputs();
    }
    if (modbus_reply(ctx, query, length, is_table ? table_map.get() : encoder_map.get()) < 0) return Outcome::close;
    ++counters.replies;
    return Outcome::keep;
  }

  void serve(int fd, Connection* self) {
    ContextPtr ctx(modbus_new_tcp("127.0.0.1", bound_port));
    if (ctx) {
      modbus_set_socket(ctx.get(), fd);
      std::uint8_t query[MODBUS_TCP_MAX_ADU_LENGTH];
      while (wait_readable(fd)) {
        const int rc = modbus_receive(ctx.get(), query);  // an idle shutdown makes it fail
        if (rc < 0) break;  // closed by the peer or garbled framing
        if (rc == 0) continue;
        mark(self, true);
        const Outcome outcome = handle(ctx.get(), query, rc);
        mark(self, false);
        if (outcome == Outcome::close) break;
      }
    }
    std::lock_guard lock(mutex);  // the idle reaper shuts connections down under it
    ::shutdown(fd, SHUT_RDWR);
    ::close(fd);
    self->fd = -1;
    --open;
    self->finished = true;
  }

  void mark(Connection* c, bool busy) {
    std::lock_guard lock(mutex);
    c->busy = busy;
    c->last_request = Clock::now();
  }

  /// Shuts down every connection idle for idle_timeout_ms (its serving thread then ends);
  /// returns how long until the next one may be due (at most 1 s).
  std::chrono::milliseconds close_idle() {
    std::chrono::milliseconds next{1000};
    if (config.idle_timeout_ms <= 0) return next;
    const auto timeout = std::chrono::milliseconds(config.idle_timeout_ms);
    const auto now = Clock::now();
    std::lock_guard lock(mutex);
    for (auto& c : connections) {
      if (c->fd < 0 || c->busy) continue;
      const auto due = c->last_request + timeout;
      if (now >= due) {
        ::shutdown(c->fd, SHUT_RDWR);
        c->fd = -1;  // shut down once; the serving thread closes the descriptor
        ++counters.idle_connections_closed;
      } else {
        next = std::min(next, std::chrono::ceil<std::chrono::milliseconds>(due - now));
      }
    }
    return next;
  }

  void reap_finished() {
    std::lock_guard lock(mutex);
    for (auto it = connections.begin(); it != connections.end();) {
      if ((*it)->finished) {
        (*it)->thread.join();
        it = connections.erase(it);
      } else {
        ++it;
      }
    }
  }

  /// Copies each frame of the master to the line of the unit it addresses (both for broadcast,
  /// none for an absent unit id) and every unit's reply back to the master. Frames are told apart
  /// as on the wire: a frame starts after a silence of at least 1.75 ms (the RTU inter-frame gap
  /// above 19200 baud) or after a reply. Routing instead of copying to every unit keeps libmodbus's slaves from
  /// mistaking the request after an unanswered one for a reply to skip.
  void bridge_loop() {
    constexpr auto kFrameGap = std::chrono::microseconds(1750);
    std::uint8_t buf[512];
    Clock::time_point last_byte{};
    int route = -1;  // unit index, 2 = both, -1 = nobody
    for (;;) {
      pollfd p[4] = {{rtu_client.master, POLLIN, 0},
                     {rtu_units[0].master, POLLIN, 0},
                     {rtu_units[1].master, POLLIN, 0},
                     {wake[0], POLLIN, 0}};
      if (::poll(p, 4, -1) < 0) {
        if (errno == EINTR) continue;
        return;
      }
      if (p[3].revents != 0) return;
      if (p[0].revents & POLLIN) {
        const auto n = ::read(rtu_client.master, buf, sizeof buf);
        const auto now = Clock::now();
        if (n > 0) {
          if (now - last_byte >= kFrameGap) {
            const int unit = buf[0];
            route = unit == 0                         ? 2
                    : unit == config.turntable_unit_id ? 0
                    : unit == config.encoder_unit_id   ? 1
                                                       : -1;
          }
          last_byte = now;
          for (int i = 0; i < 2; ++i) {
            if (route == i || route == 2) write_all(rtu_units[i].master, buf, static_cast<std::size_t>(n));
          }
        }
      }
      for (int i = 1; i <= 2; ++i) {
        if ((p[i].revents & POLLIN) == 0) continue;
        const auto n = ::read(rtu_units[i - 1].master, buf, sizeof buf);
        if (n > 0) write_all(rtu_client.master, buf, static_cast<std::size_t>(n));
        last_byte = Clock::time_point{};  // a reply ends the request: the master's next byte starts a frame
      }
    }
  }

  /// One unit's RTU server: libmodbus filters the frames addressed to its unit id.
  void rtu_serve_loop(modbus_t* ctx) {
    std::uint8_t query[MODBUS_RTU_MAX_ADU_LENGTH];
    const int fd = modbus_get_socket(ctx);
    while (wait_readable(fd)) {
      const int rc = modbus_receive(ctx, query);
      if (rc <= 0) continue;  // another unit's frame, or a garbled one (flushed)
      if (handle(ctx, query, rc) == Outcome::close && stopping()) return;
    }
  }

  /// Creates the RTU line; throws with the ptys closed when it cannot.
  void start_rtu() {
    const SimRtuConfig& r = config.rtu;
    try {
      rtu_client.open(true);
      const int ids[2] = {config.turntable_unit_id, config.encoder_unit_id};
      for (int i = 0; i < 2; ++i) {
        rtu_units[i].open(false);
        rtu_ctx[i].reset(modbus_new_rtu(rtu_units[i].path.c_str(), r.baud, r.parity, 8, 1));
        if (!rtu_ctx[i]) throw std::runtime_error(std::string("sim server: RTU: ") + modbus_strerror(errno));
        modbus_set_slave(rtu_ctx[i].get(), ids[i]);
        if (modbus_connect(rtu_ctx[i].get()) != 0)
          throw std::runtime_error("sim server: RTU: cannot open " + rtu_units[i].path + ": " + modbus_strerror(errno));
      }
      if (!r.link_path.empty()) {
        const std::string temporary = r.link_path + ".new";
        ::unlink(temporary.c_str());
        if (::symlink(rtu_client.path.c_str(), temporary.c_str()) != 0 ||
            ::rename(temporary.c_str(), r.link_path.c_str()) != 0) {
          const int e = errno;
          ::unlink(temporary.c_str());
          throw std::system_error(e, std::generic_category(), "sim server: symlink " + r.link_path);
        }
        rtu_link_made = true;
      }
    } catch (...) {
      stop_rtu_resources();
      throw;
    }
  }

  void stop_rtu_resources() {
    for (auto& c : rtu_ctx) {
      if (c) modbus_close(c.get());
      c.reset();
    }
    for (Pty& u : rtu_units) u.close();
    rtu_client.close();
    rtu_client.path.clear();
    if (rtu_link_made) ::unlink(config.rtu.link_path.c_str());
    rtu_link_made = false;
  }

  void accept_loop() {
    std::chrono::milliseconds wait{1000};
    for (;;) {
      pollfd p[2] = {{listen_fd, POLLIN, 0}, {wake[0], POLLIN, 0}};
      if (::poll(p, 2, static_cast<int>(std::max<std::int64_t>(wait.count(), 1))) < 0) {
        if (errno == EINTR) continue;
        return;
      }
      if (p[1].revents != 0) return;
      reap_finished();
      wait = close_idle();
      if ((p[0].revents & POLLIN) == 0) continue;
      const int fd = ::accept4(listen_fd, nullptr, nullptr, SOCK_CLOEXEC);
      if (fd < 0) continue;
      std::lock_guard lock(mutex);
      if (faults.accept_and_close != 0 || open >= config.max_connections) {
        if (faults.accept_and_close > 0) --faults.accept_and_close;
        ++counters.connections_closed_on_accept;
        ::close(fd);
        continue;
      }
      ++open;
      ++counters.connections_accepted;
      auto c = std::make_unique<Connection>();
      Connection* raw = c.get();
      c->fd = fd;
      c->last_request = Clock::now();
      c->thread = std::thread([this, fd, raw] { serve(fd, raw); });
      connections.push_back(std::move(c));
      if (config.idle_timeout_ms > 0) wait = std::min(wait, std::chrono::milliseconds(config.idle_timeout_ms));
    }
  }
};

SimModbusServer::SimModbusServer(SimServerConfig config, SimWorld& world)
    : impl_(std::make_unique<Impl>(std::move(config), world)) {
  const SimServerConfig& c = impl_->config;
  if (c.turntable_unit_id < 0 || c.turntable_unit_id > 247 || c.encoder_unit_id < 0 || c.encoder_unit_id > 247 ||
      c.turntable_unit_id == c.encoder_unit_id)
    throw std::invalid_argument("sim server: unit ids must be distinct and in 0..247");
  if (c.idle_timeout_ms < 0) throw std::invalid_argument("sim server: idle_timeout_ms must be >= 0");
  if (c.rtu.enabled && (c.rtu.baud <= 0 || (c.rtu.parity != 'N' && c.rtu.parity != 'E' && c.rtu.parity != 'O')))
    throw std::invalid_argument("sim server: RTU needs a positive baud rate and parity N, E or O");
  impl_->set_faults_locked(c.faults);
}

SimModbusServer::~SimModbusServer() { stop(); }

void SimModbusServer::start() {
  Impl& m = *impl_;
  if (m.listener.joinable()) return;
  const TurntableRegisterMap& t = m.config.turntable_registers;
  const EncoderRegisterMap& e = m.config.encoder_registers;
  const int holding = max_end({{t.heading_setpoint, 2}, {t.pitch_setpoint, 2}, {t.roll_setpoint, 2},
                               {t.max_rate, 1}, {t.command, 1}, {t.heartbeat, 1}});
  const int table_inputs = max_end({{t.status, 1}, {t.fault_code, 1}, {t.command_counter, 1}, {t.heading, 2},
                                    {t.pitch, 2}, {t.roll, 2}});
  const int encoder_inputs = max_end({{e.heading, 2}, {e.pitch, 2}, {e.roll, 2}, {e.status, 1}});
  m.table_map.reset(modbus_mapping_new_start_address(0, 0, 0, 0, 0, holding, 0, table_inputs));
  m.encoder_map.reset(modbus_mapping_new_start_address(0, 0, 0, 0, 0, 0, 0, encoder_inputs));
  if (!m.table_map || !m.encoder_map) throw std::runtime_error("sim server: cannot allocate the register maps");

  const std::string where = m.config.host + ":" + std::to_string(m.config.port);
  m.listen_ctx.reset(modbus_new_tcp(m.config.host.c_str(), m.config.port));
  if (!m.listen_ctx) throw std::runtime_error("sim server: bad listen address " + where);
  m.listen_fd = modbus_tcp_listen(m.listen_ctx.get(), 16);
  if (m.listen_fd < 0) {
    const std::string reason = modbus_strerror(errno);
    m.listen_ctx.reset();
    throw std::runtime_error("sim server: cannot listen on " + where + ": " + reason);
  }
  sockaddr_in addr{};
  socklen_t len = sizeof addr;
  ::getsockname(m.listen_fd, reinterpret_cast<sockaddr*>(&addr), &len);
  m.bound_port = ntohs(addr.sin_port);
  if (::pipe2(m.wake, O_CLOEXEC) != 0) {
    ::close(m.listen_fd);
    m.listen_fd = -1;
    throw std::runtime_error("sim server: cannot create its wake-up pipe");
  }
  if (m.config.rtu.enabled) {
    try {
      m.start_rtu();
    } catch (...) {
      ::close(m.listen_fd);
      m.listen_fd = -1;
      m.listen_ctx.reset();
      ::close(m.wake[0]);
      ::close(m.wake[1]);
      m.wake[0] = m.wake[1] = -1;
      throw;
    }
    m.rtu_bridge = std::thread([&m] { m.bridge_loop(); });
    for (int i = 0; i < 2; ++i) m.rtu_serve[i] = std::thread([&m, i] { m.rtu_serve_loop(m.rtu_ctx[i].get()); });
  }
  m.listener = std::thread([&m] { m.accept_loop(); });
}

void SimModbusServer::stop() {
  Impl& m = *impl_;
  if (!m.listener.joinable()) return;
  const char byte = 1;
  [[maybe_unused]] const auto n = ::write(m.wake[1], &byte, 1);
  m.listener.join();
  if (m.rtu_bridge.joinable()) m.rtu_bridge.join();
  for (auto& t : m.rtu_serve) {
    if (t.joinable()) t.join();
  }
  m.stop_rtu_resources();
  std::list<std::unique_ptr<Impl::Connection>> connections;
  {
    std::lock_guard lock(m.mutex);
    connections.swap(m.connections);
  }
  for (auto& c : connections) c->thread.join();
  ::close(m.listen_fd);
  m.listen_fd = -1;
  m.listen_ctx.reset();
  ::close(m.wake[0]);
  ::close(m.wake[1]);
  m.wake[0] = m.wake[1] = -1;
}

std::uint16_t SimModbusServer::port() const noexcept { return impl_->bound_port; }
const std::string& SimModbusServer::host() const noexcept { return impl_->config.host; }

std::string SimModbusServer::rtu_path() const {
  if (impl_->rtu_client.path.empty()) return {};
  return impl_->config.rtu.link_path.empty() ? impl_->rtu_client.path : impl_->config.rtu.link_path;
}

std::string SimModbusServer::rtu_pty_path() const { return impl_->rtu_client.path; }
const SimServerConfig& SimModbusServer::config() const noexcept { return impl_->config; }

void SimModbusServer::set_faults(const ModbusFaults& faults) {
  std::lock_guard lock(impl_->mutex);
  impl_->set_faults_locked(faults);
}

ModbusFaults SimModbusServer::faults() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->faults;
}

void SimModbusServer::set_no_reply(int requests) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.no_reply_requests = std::max(0, requests);
}

void SimModbusServer::set_no_reply_for(std::chrono::milliseconds duration) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.no_reply_for = duration;
  impl_->no_reply_until = Clock::now() + duration;
}

void SimModbusServer::set_reply_delay(std::chrono::milliseconds delay) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.reply_delay = delay;
}

void SimModbusServer::set_exception(std::uint8_t code, int requests) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.exception_code = code;
  impl_->faults.exception_requests = std::max(0, requests);
  impl_->faults.exception_address = -1;
}

void SimModbusServer::set_exception_on_register(int unit_id, int address, std::uint8_t code, RegisterKind kind) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.exception_kind = kind;
  impl_->faults.exception_code = code;
  impl_->faults.exception_requests = 0;
  impl_->faults.exception_unit_id = unit_id;
  impl_->faults.exception_address = address;
}

void SimModbusServer::drop_connection_after(int requests, int function_code) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.drop_after_requests = requests;
  impl_->faults.drop_function_code = function_code;
}

void SimModbusServer::close_on_accept(int connections) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.accept_and_close = std::max(-1, connections);
}

void SimModbusServer::clear_faults() { set_faults(ModbusFaults{}); }

ServerCounters SimModbusServer::counters() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->counters;
}

int SimModbusServer::open_connections() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->open;
}

}  // namespace compass::drivers::sim
