// Test support: run driver coroutines to completion, serve a simulated world over loopback.
#pragma once

#include <utility>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <chrono>
#include <exception>
#include <functional>
#include <optional>
#include <thread>

#include "compass/drivers/modbus.hpp"
#include "compass/drivers/sim/modbus_server.hpp"
#include "compass/drivers/sim/sim_world.hpp"

namespace compass::drivers::test {

namespace asio = boost::asio;

/// Runs one coroutine on `io` until it completes and returns its value.
template <class T>
T run(asio::io_context& io, asio::awaitable<T> op) {
  std::optional<T> result;
  std::exception_ptr error;
  asio::co_spawn(io, std::move(op), [&](std::exception_ptr e, T value) {
    error = e;
    result = std::move(value);
  });
  io.restart();
  io.run();
  if (error) std::rethrow_exception(error);
  return std::move(*result);
}

/// A world served on a free loopback port, with a turntable and an encoder driver on it.
struct Station {
  explicit Station(sim::SimWorldConfig world_config = quiet_world(), sim::SimServerConfig server_config = {})
      : world(world_config), server(server_config, world) {
    server.start();
  }

  static sim::SimWorldConfig quiet_world() {
    sim::SimWorldConfig c;
    c.time_scale = 10.0;
    c.encoder.noise_counts = 0.0;
    return c;
  }

  /// A world on the stepped clock: sim time moves only when the test advances it, so timing
  /// is exact under any load. Commands are taken at once (no PLC cycle): the driver waits for
  /// the command counter in wall time, while the world would wait for sim time.
  static sim::SimWorldConfig stepped_world() {
    sim::SimWorldConfig c;
    c.clock = sim::SimClock::stepped;
    c.encoder.noise_counts = 0.0;
    c.command_latency_ms = 0;
    return c;
  }

  TurntableConfig turntable_config() const {
    TurntableConfig c;
    c.endpoint.port = server.port();
    c.endpoint.unit_id = 1;
    c.endpoint.response_timeout_ms = 300;
    c.registers = server.config().turntable_registers;
    return c;
  }

  EncoderConfig encoder_config() const {
    EncoderConfig c;
    c.endpoint.port = server.port();
    c.endpoint.unit_id = 2;
    c.endpoint.response_timeout_ms = 300;
    c.registers = server.config().encoder_registers;
    c.counts_per_rev = world.config().encoder.counts_per_rev;
    return c;
  }

  /// Polls the status until `done` holds or `timeout_s` passes. Real-time clock: wall time,
  /// 20 ms between polls. Stepped clock: sim time, the world advanced by `step` between polls.
  Result<TableStatus> wait_status(Turntable& table, const std::function<bool(const TableStatus&)>& done,
                                  double timeout_s = 20.0,
                                  std::chrono::duration<double> step = std::chrono::milliseconds(10)) {
    const bool stepped = world.config().clock == sim::SimClock::stepped;
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(timeout_s);
    const double sim_deadline = world.sim_time().count() + timeout_s;
    for (;;) {
      auto status = run(io, table.async_read_status());
      if (!status || done(status.value)) return status;
      if (stepped) {
        if (world.sim_time().count() > sim_deadline) return status;
        world.advance(step);
      } else {
        if (std::chrono::steady_clock::now() > deadline) return status;
        asio::steady_timer timer(io, std::chrono::milliseconds(20));
        timer.wait();
      }
    }
  }

  asio::io_context io;
  sim::SimWorld world;
  sim::SimModbusServer server;
};

}  // namespace compass::drivers::test
