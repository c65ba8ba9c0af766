// One Modbus connection: libmodbus on a worker thread, errors mapped to drivers::Errc.
#include "modbus_link.hpp"

#include <modbus/modbus.h>

#include <cerrno>
#include <filesystem>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>

#include <boost/asio/async_result.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/use_awaitable.hpp>

namespace compass::drivers::detail {

std::error_code map_modbus_errno(int error_number) noexcept {
  switch (error_number) {
    case ETIMEDOUT: return Errc::timeout;
    case ECONNRESET:
    case ECONNREFUSED:
    case ECONNABORTED:
    case EPIPE:
    case ENOTCONN:
    case EBADF:
    case ENETUNREACH:
    case EHOSTUNREACH:
    case EIO:
      return Errc::connection_lost;
    case EMBXILFUN: return Errc::illegal_function;
    case EMBXILADD: return Errc::illegal_address;
    case EMBXILVAL: return Errc::illegal_value;
    case EMBXSFAIL:
    case EMBXMEMPAR:
    case EMBXNACK:
      return Errc::device_failure;
    case EMBXACK:
    case EMBXSBUSY:
      return Errc::busy;
    case EMBXGPATH:
    case EMBXGTAR:
      return Errc::gateway_failure;
    case EMBBADCRC:
    case EMBBADDATA:
    case EMBBADEXC:
    case EMBUNKEXC:
    case EMBMDATA:
    case EMBBADSLAVE:
      return Errc::protocol_error;
    default:
      return Errc::connection_lost;
  }
}

}  // namespace compass::drivers::detail

namespace compass::drivers {
std::string ModbusEndpoint::describe() const {
  if (transport == ModbusTransport::tcp) {
    return "tcp://" + host + ":" + std::to_string(port) + " unit " + std::to_string(unit_id);
  }
  return "rtu://" + device + " " + std::to_string(baud) + " " + std::to_string(data_bits) + parity +
         std::to_string(stop_bits) + " unit " + std::to_string(unit_id);
}
}  // namespace compass::drivers

namespace compass::drivers::detail {

namespace {

/// One mutex per serial line (by canonical device path): the masters on one RTU bus (the
/// turntable and the encoder on one RS-485 line) take turns, one whole exchange at a time, so
/// that neither reads the other's reply.
std::shared_ptr<std::mutex> serial_line_mutex(const std::string& device) {
  static std::mutex registry_mutex;
  static std::map<std::string, std::weak_ptr<std::mutex>> registry;
  std::error_code ec;
  std::string key = std::filesystem::weakly_canonical(device, ec).string();
  if (ec || key.empty()) key = device;
  std::lock_guard lock(registry_mutex);
  std::weak_ptr<std::mutex>& slot = registry[key];
  std::shared_ptr<std::mutex> line = slot.lock();
  if (!line) {
    line = std::make_shared<std::mutex>();
    slot = line;
  }
  return line;
}

}  // namespace

struct ModbusLink::Connection {
  explicit Connection(const ModbusEndpoint& e)
      : endpoint(e), line(e.transport == ModbusTransport::rtu ? serial_line_mutex(e.device) : nullptr) {}
  ~Connection() { release(); }

  const ModbusEndpoint& endpoint;
  std::shared_ptr<std::mutex> line;  ///< RTU: shared with every link on the same device
  modbus_t* ctx = nullptr;
  bool connected = false;

  void release() {
    if (ctx != nullptr) {
      if (connected) modbus_close(ctx);
      modbus_free(ctx);
    }
    ctx = nullptr;
    connected = false;
  }

  static void set_timeout(modbus_t* c, int ms) {
    modbus_set_response_timeout(c, static_cast<std::uint32_t>(ms / 1000),
                                static_cast<std::uint32_t>((ms % 1000) * 1000));
  }

  std::error_code ensure_connected() {
    if (connected) return {};
    if (ctx == nullptr) {
      if (endpoint.transport == ModbusTransport::tcp) {
        ctx = modbus_new_tcp_pi(endpoint.host.c_str(), std::to_string(endpoint.port).c_str());
      } else {
        ctx = modbus_new_rtu(endpoint.device.c_str(), endpoint.baud, endpoint.parity, endpoint.data_bits,
                             endpoint.stop_bits);
      }
      if (ctx == nullptr) return Errc::open_failed;
      if (modbus_set_slave(ctx, endpoint.unit_id) != 0) {
        release();
        return Errc::open_failed;
      }
    }
    // libmodbus bounds a TCP connect by the response timeout.
    set_timeout(ctx, endpoint.connect_timeout_ms);
    if (modbus_connect(ctx) != 0) {
      const int err = errno;
      // modbus_connect leaves the context reusable; a closed socket must not be kept.
      modbus_close(ctx);
      if (endpoint.transport == ModbusTransport::rtu) return Errc::open_failed;
      return err == ETIMEDOUT ? std::error_code(Errc::timeout) : std::error_code(Errc::connection_lost);
    }
    set_timeout(ctx, endpoint.response_timeout_ms);
    connected = true;
    return {};
  }

  /// Maps a failed call's errno and leaves the link ready for the next request.
  std::error_code fail(int err) {
    const std::error_code ec = map_modbus_errno(err);
    const bool link_broken = ec == Errc::connection_lost || ec == Errc::timeout || ec == Errc::protocol_error;
    if (link_broken) {
      if (endpoint.transport == ModbusTransport::tcp || ec == Errc::connection_lost) {
        modbus_close(ctx);
        connected = false;
      } else {
        modbus_flush(ctx);
      }
    }
    return ec;
  }

  void disconnect() {
    if (ctx != nullptr && connected) modbus_close(ctx);
    connected = false;
  }
};

ModbusLink::ModbusLink(asio::any_io_executor executor, ModbusEndpoint endpoint)
    : endpoint_(std::move(endpoint)),
      executor_(std::move(executor)),
      connection_(std::make_unique<Connection>(endpoint_)) {}

ModbusLink::~ModbusLink() {
  asio::post(worker_, [c = connection_.get()] { c->release(); });
  worker_.join();
}

template <class R, class F>
asio::awaitable<R> ModbusLink::run_on_worker(F work) {
  // Not a coroutine itself (g++ 12 destroys lambda captures passed into coroutines twice): the
  // blocking call runs on worker_ and the result is handed back on the awaiting coroutine's
  // executor, which a work guard keeps alive meanwhile.
  auto initiation = [this, work = std::move(work)](auto handler) mutable {
    auto guard = asio::make_work_guard(asio::get_associated_executor(handler, executor_));
    asio::post(worker_, [this, work = std::move(work), handler = std::move(handler),
                         guard = std::move(guard)]() mutable {
      std::unique_lock<std::mutex> turn;
      if (connection_->line) turn = std::unique_lock<std::mutex>(*connection_->line);
      R result = work(*connection_);
      if (turn) turn.unlock();
      auto ex = asio::get_associated_executor(handler, executor_);
      asio::post(ex, [handler = std::move(handler), result = std::move(result)]() mutable {
        std::move(handler)(std::move(result));
      });
      guard.reset();
    });
  };
  return asio::async_initiate<const asio::use_awaitable_t<>&, void(R)>(std::move(initiation), asio::use_awaitable);
}

namespace {

using Registers = Result<std::vector<std::uint16_t>>;

template <class Call>
Registers read_with(ModbusLink::Connection& c, int count, Call call) {
  Registers r;
  if (count <= 0 || count > MODBUS_MAX_READ_REGISTERS) {
    r.error = Errc::illegal_address;
    return r;
  }
  if (auto ec = c.ensure_connected()) {
    r.error = ec;
    return r;
  }
  r.value.resize(static_cast<std::size_t>(count));
  const int rc = call(c.ctx, r.value.data());
  if (rc != count) {
    r.error = rc < 0 ? c.fail(errno) : c.fail(EMBBADDATA);
    r.value.clear();
  }
  return r;
}

}  // namespace

asio::awaitable<Result<std::vector<std::uint16_t>>> ModbusLink::async_read_input_registers(std::uint16_t address,
                                                                                           int count) {
  return run_on_worker<Registers>([address, count](Connection& c) {
    return read_with(c, count, [&](modbus_t* ctx, std::uint16_t* dest) {
      return modbus_read_input_registers(ctx, address, count, dest);
    });
  });
}

asio::awaitable<Result<std::vector<std::uint16_t>>> ModbusLink::async_read_holding_registers(std::uint16_t address,
                                                                                             int count) {
  return run_on_worker<Registers>([address, count](Connection& c) {
    return read_with(c, count, [&](modbus_t* ctx, std::uint16_t* dest) {
      return modbus_read_registers(ctx, address, count, dest);
    });
  });
}

asio::awaitable<std::error_code> ModbusLink::async_write_registers(std::uint16_t address,
                                                                   std::vector<std::uint16_t> values) {
  return run_on_worker<std::error_code>([address, values = std::move(values)](Connection& c) {
    if (values.empty() || values.size() > MODBUS_MAX_WRITE_REGISTERS) return std::error_code(Errc::illegal_address);
    if (auto ec = c.ensure_connected()) return ec;
    const int n = static_cast<int>(values.size());
    const int rc = modbus_write_registers(c.ctx, address, n, values.data());
    if (rc != n) return rc < 0 ? c.fail(errno) : c.fail(EMBBADDATA);
    return std::error_code{};
  });
}

asio::awaitable<std::error_code> ModbusLink::async_write_register(std::uint16_t address, std::uint16_t value) {
  return run_on_worker<std::error_code>([address, value](Connection& c) {
    if (auto ec = c.ensure_connected()) return ec;
    if (modbus_write_register(c.ctx, address, value) != 1) return c.fail(errno);
    return std::error_code{};
  });
}

asio::awaitable<std::error_code> ModbusLink::async_reconnect() {
  return run_on_worker<std::error_code>([](Connection& c) {
    c.disconnect();
    return c.ensure_connected();
  });
}

}  // namespace compass::drivers::detail
