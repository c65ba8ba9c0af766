// `compass-rig serve`: the line service (line_service.hpp, docs/serve.md) until SIGINT/SIGTERM.
#include <pthread.h>
#include <signal.h>

#include <cstdlib>
#include <iostream>
#include <memory>
#include <thread>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/rig/line_service.hpp"

namespace compass::rig::cli {

namespace {

struct ServeArgs {
  std::string config_path;
};

void serve(const ServeArgs& args) {
  const LineConfig line = load_line_config(args.config_path);
  // Blocked before any thread exists, so that only the waiter below takes them.
  sigset_t stop_signals;
  sigemptyset(&stop_signals);
  sigaddset(&stop_signals, SIGINT);
  sigaddset(&stop_signals, SIGTERM);
  sigset_t previous;
  pthread_sigmask(SIG_BLOCK, &stop_signals, &previous);
  struct sigaction ignore {};
  ignore.sa_handler = SIG_IGN;
  ::sigaction(SIGPIPE, &ignore, nullptr);  // a client that goes away is a write error, not the end

  const std::size_t stations = line.stations.size();
  LineService service(line);
  std::cout << fmt::format("compass-rig serve: {} station{} on http://{}:{}/", stations, stations == 1 ? "" : "s",
                           line.listen_host.find(':') != std::string::npos ? "[" + line.listen_host + "]" : line.listen_host,
                           service.port())
            << std::endl;
  std::thread waiter([&] {
    int signal_number = 0;
    sigwait(&stop_signals, &signal_number);
    std::cerr << "compass-rig serve: stopping (runs in progress stay resumable)\n";
    service.stop();
    sigwait(&stop_signals, &signal_number);
    std::_Exit(128 + signal_number);  // a second signal: leave now
  });
  waiter.detach();
  service.run();
}

}  // namespace

void add_serve_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<ServeArgs>();
  auto* sub = app.add_subcommand(
      "serve",
      "The line service: the stations of a line file in one process, an HTTP API and the operator panel.\n"
      "SIGINT/SIGTERM stop every run in progress (resumable) and end the service.");
  sub->add_option("--config", args->config_path, "line file (TOML: [serve], [[station]] config = ...)")->required();
  sub->callback([args, &exit_code] {
    serve(*args);
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
