// One Modbus connection (TCP or RTU) to one unit id, driven from coroutines.
//
// libmodbus calls block, so every request runs on the link's own worker thread and completes
// back on the executor of the awaiting coroutine. Failures come back as drivers::Errc codes
// (map_modbus_errno); after a timeout, a lost connection or a garbled TCP reply the
// connection is closed, and the next request connects again, so a stale late reply can never
// be taken for the answer to a later request.
//
// Thread safety: one coroutine at a time per link (requests are not pipelined); links on the
// same RTU device serialise their exchanges on a mutex shared per device.
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include <boost/asio/thread_pool.hpp>

#include "compass/drivers/async.hpp"
#include "compass/drivers/modbus.hpp"

namespace compass::drivers::detail {

/// libmodbus errno (including MODBUS_ENOBASE + exception code) to the drivers category.
std::error_code map_modbus_errno(int error_number) noexcept;

class ModbusLink {
 public:
  ModbusLink(asio::any_io_executor executor, ModbusEndpoint endpoint);
  ~ModbusLink();
  ModbusLink(const ModbusLink&) = delete;
  ModbusLink& operator=(const ModbusLink&) = delete;

  asio::awaitable<Result<std::vector<std::uint16_t>>> async_read_input_registers(std::uint16_t address,
                                                                                  int count);
  asio::awaitable<Result<std::vector<std::uint16_t>>> async_read_holding_registers(std::uint16_t address,
                                                                                    int count);
  asio::awaitable<std::error_code> async_write_registers(std::uint16_t address, std::vector<std::uint16_t> values);
  asio::awaitable<std::error_code> async_write_register(std::uint16_t address, std::uint16_t value);
  /// Closes the connection (if open) and connects again.
  asio::awaitable<std::error_code> async_reconnect();

  const ModbusEndpoint& endpoint() const noexcept { return endpoint_; }
  asio::any_io_executor executor() const { return executor_; }

  struct Connection;  // worker-side state, touched only on the worker thread

 private:
  template <class R, class F>
  asio::awaitable<R> run_on_worker(F work);

  ModbusEndpoint endpoint_;
  asio::any_io_executor executor_;
  std::unique_ptr<Connection> connection_;
  asio::thread_pool worker_{1};
};

}  // namespace compass::drivers::detail
