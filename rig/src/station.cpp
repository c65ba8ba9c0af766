// run_station(): one unit's run in its own process (station.hpp).
#include "compass/rig/station.hpp"

#include <signal.h>

#include <cstdlib>
#include <functional>
#include <iostream>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>

#include "compass/db/record_writer.hpp"
#include "compass/rig/station/unit_serial.hpp"
#include "compass/rig/station_lock.hpp"

namespace compass::rig {

namespace asio = boost::asio;

RunResult run_station(const StationConfig& config, const RunOptions& options) {
  // Before anything else: the serial names files and claims.
  check_unit_serial(options.unit_serial);
  // A key that is configured but cannot be used refuses the run before anything is touched.
  const StationKey key = load_station_key(config);
  // Before the store or any device is touched: nobody else is driving this table, reading this
  // port or recording this unit in this store.
  const std::vector<ResourceLock> claims = claim_station(config, options.unit_serial);
  RunOutput output(options.output, options.out != nullptr ? *options.out : std::cout);
  db::RunStore store = db::RunStore::open(config.db_path);
  db::RecordWriter writer(store);

  asio::io_context io;
  StationEngine engine(io.get_executor(), config, store, writer, output, key);

  asio::signal_set signals(io);
  std::function<void(const boost::system::error_code&, int)> on_signal;
  if (options.handle_signals) {
    // A closed output (`run --json | head`) is the end of the output, not of the run: writes
    // fail (RunOutput stops writing) and the run goes on to its end, table and store intact.
    struct sigaction ignore {};
    ignore.sa_handler = SIG_IGN;
    ::sigaction(SIGPIPE, &ignore, nullptr);
    signals.add(SIGINT);
    signals.add(SIGTERM);
    on_signal = [&](const boost::system::error_code& ec, int signal_number) {
      if (ec) return;
      if (engine.stop_requested()) std::_Exit(128 + signal_number);  // a second signal: leave now
      engine.request_stop(StopRequest{signal_number});
      signals.async_wait(on_signal);
    };
    signals.async_wait(on_signal);
  }

  UnitRequest request;
  request.unit_serial = options.unit_serial;
  request.resume = options.resume;
  request.config_text = options.config_text;
  request.can_resume = options.can_resume;

  RunResult result;
  std::exception_ptr failure;
  bool done = false;
  asio::co_spawn(io, engine.run_unit(request), [&](std::exception_ptr e, RunResult r) {
    failure = e;
    result = std::move(r);
    done = true;
    boost::system::error_code ignored;
    signals.cancel(ignored);
  });
  io.run();
  output.clear_line();
  if (failure) std::rethrow_exception(failure);
  if (!done) throw std::logic_error("the run ended without completing");
  return result;
}

}  // namespace compass::rig
