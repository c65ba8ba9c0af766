// Line service benchmark: N simulated stations in one `compass-rig serve` process against a lone
// `compass-rig run` of the same configuration, in one invocation.
//
//   line_service_benchmark [--stations N] [--time-scale X] [--lone-runs K] [--shared-store] [--dir DIR]
//
// This process hosts the N simulated rigs (each a real Modbus TCP server and a pty, on their own
// threads) and writes a line file of N ordinary station configurations (the built-in defaults
// pointed at each rig, demo_station_config). It then runs, as child processes of the built
// binary: K lone `compass-rig run`s of station 1's configuration (default 1; the mean is the
// reference), then `compass-rig serve` with
// all N stations started at once through the HTTP API and followed until each is finished. A
// run's time is the store's (the run's start to its final state, both recorded by the engine),
// the same measure for the lone run and for each served station. No sample lost: every position
// of both schedules is in each store once, with every sample it was to have. CPU time is
// getrusage(RUSAGE_CHILDREN) of each child (user + system), and the serve process's divided by N.
// Prints figures; not a test.
#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <set>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include <CLI/CLI.hpp>

#include "compass/db/run_store.hpp"
#include "compass/drivers/sim/sim_rig.hpp"
#include "compass/rig/demo.hpp"
#include "compass/rig/station_config.hpp"

#ifndef COMPASS_RIG_EXE
#error "COMPASS_RIG_EXE must name the compass-rig executable"
#endif

extern char** environ;

namespace {

namespace fs = std::filesystem;
namespace http = boost::beast::http;
using namespace compass;
using Json = nlohmann::json;
using Clock = std::chrono::steady_clock;

double cpu_s(const rusage& r) {
  return static_cast<double>(r.ru_utime.tv_sec + r.ru_stime.tv_sec) +
         static_cast<double>(r.ru_utime.tv_usec + r.ru_stime.tv_usec) / 1e6;
}

double children_cpu_s() {
  rusage r{};
  ::getrusage(RUSAGE_CHILDREN, &r);
  return cpu_s(r);
}

/// A child process of the built binary; stdout to `out_fd` (or the log), stderr to `log`.
pid_t spawn(const std::vector<std::string>& args, const fs::path& log, int out_fd = -1) {
  std::vector<std::string> a = args;
  std::vector<char*> argv;
  for (std::string& s : a) argv.push_back(s.data());
  argv.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 2, log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
  if (out_fd >= 0) {
    posix_spawn_file_actions_adddup2(&actions, out_fd, 1);
  } else {
    posix_spawn_file_actions_addopen(&actions, 1, log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
  }
  pid_t pid = 0;
  const int rc = posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  if (rc != 0) throw std::runtime_error(fmt::format("cannot start {}: {}", args[0], std::strerror(rc)));
  return pid;
}

int wait_exit(pid_t pid) {
  int status = 0;
  ::waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

struct HttpReply {
  int status = 0;
  std::string body;
};

HttpReply request(int port, http::verb verb, const std::string& target, const std::string& body = "") {
  boost::asio::io_context io;
  boost::asio::ip::tcp::socket socket(io);
  socket.connect(boost::asio::ip::tcp::endpoint(boost::asio::ip::make_address("127.0.0.1"),
                                                static_cast<unsigned short>(port)));
  http::request<http::string_body> req{verb, target, 11};
  req.set(http::field::host, "127.0.0.1");
  if (verb == http::verb::post) {
    req.set(http::field::content_type, "application/json");
    req.body() = body;
  }
  req.prepare_payload();
  http::write(socket, req);
  boost::beast::flat_buffer buffer;
  http::response<http::string_body> res;
  http::read(socket, buffer, res);
  return {static_cast<int>(res.result_int()), res.body()};
}

struct RunFigures {
  bool found = false;
  std::string state;
  double run_s = 0.0;
  std::size_t positions = 0;
  std::size_t positions_expected = 0;
  std::size_t samples = 0;
  std::size_t samples_expected = 0;
  bool complete = false;  ///< every position once, each with every sample
};

/// The latest run of `serial` by `station_id` in `db_path`, and whether it lost anything.
RunFigures run_figures(const fs::path& db_path, const std::string& station_id, const std::string& serial,
                       const rig::StationConfig& config) {
  RunFigures f;
  db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
  std::optional<db::Run> last;
  for (const db::Run& r : store.runs()) {
    if (r.station_id == station_id && r.unit_serial == serial) last = r;
  }
  if (!last) return f;
  f.found = true;
  f.state = db::to_string(last->state);
  if (last->ended_utc_ms) f.run_s = static_cast<double>(*last->ended_utc_ms - last->started_utc_ms) / 1000.0;
  const auto& cal = config.schedule;
  const auto& ver = config.verify;
  f.positions_expected = cal.positions.size() + ver.positions.size();
  f.samples_expected = cal.positions.size() * static_cast<std::size_t>(cal.samples_per_position) +
                       ver.positions.size() * static_cast<std::size_t>(ver.samples_per_position);
  std::set<std::pair<int, int>> seen;
  bool each_full = true;
  for (const db::Position& p : store.positions(last->id)) {
    ++f.positions;
    f.samples += p.samples.size();
    seen.insert({static_cast<int>(p.phase), p.index});
    const auto& s = p.phase == db::Phase::calibration ? cal : ver;
    if (p.samples.size() != static_cast<std::size_t>(s.samples_per_position)) each_full = false;
  }
  f.complete = each_full && seen.size() == f.positions && f.positions == f.positions_expected &&
               f.samples == f.samples_expected && f.state == "completed";
  return f;
}

}  // namespace

int main(int argc, char** argv) {
  int stations = 8;
  double time_scale = 10.0;
  bool shared_store = false;
  int lone_runs = 1;
  fs::path dir;
  CLI::App app{"line_service_benchmark: N simulated stations in one compass-rig serve against a lone compass-rig run"};
  app.add_option("--stations", stations, "stations in the one serve")->capture_default_str()->check(CLI::Range(1, 64));
  app.add_option("--time-scale", time_scale, "table seconds per wall second")->capture_default_str()->check(CLI::Range(0.01, 1000.0));
  app.add_option("--lone-runs", lone_runs, "lone runs to average")->capture_default_str()->check(CLI::Range(1, 1000000000));
  app.add_flag("--shared-store", shared_store, "all stations in one store");
  app.add_option("--dir", dir, "working directory, emptied first and kept; default a fresh one under the temp dir, removed");
  CLI11_PARSE(app, argc, argv);
  const bool own_dir = dir.empty();
  if (own_dir) dir = fs::temp_directory_path() / fmt::format("compass-line-bench-{}", ::getpid());
  fs::remove_all(dir);
  fs::create_directories(dir);
  const fs::path log = dir / "children.log";

  // The rigs, and a line file of ordinary station configurations pointed at them.
  std::vector<std::unique_ptr<drivers::sim::SimRig>> rigs;
  std::vector<rig::StationConfig> configs;
  std::string line = "[serve]\nlisten = \"127.0.0.1:0\"\n";
  for (int i = 0; i < stations; ++i) {
    const std::string serial = fmt::format("BENCH-{:04d}", i + 1);
    auto sc = rig::demo_sim_config(serial, time_scale);
    sc.compass.link_path = (dir / fmt::format("compass-{}", i + 1)).string();
    auto sim = std::make_unique<drivers::sim::SimRig>(sc);
    sim->start();
    rig::StationConfig config = rig::demo_station_config(sim->modbus_port(), sim->compass_pty_path(), time_scale);
    config.station_id = fmt::format("bench-st{}", i + 1);
    config.db_path = dir / (shared_store ? std::string("line.db") : fmt::format("st{}.db", i + 1));
    rig::resolve_schedules(config);
    std::ofstream(dir / fmt::format("st{}.toml", i + 1)) << rig::to_toml(config);
    line += fmt::format("[[station]]\nconfig = \"st{}.toml\"\n", i + 1);
    rigs.push_back(std::move(sim));
    configs.push_back(config);
  }
  std::ofstream(dir / "line.toml") << line;
  const std::string exe = COMPASS_RIG_EXE;
  const unsigned cores = std::thread::hardware_concurrency();
  fmt::print("line service benchmark: {} stations, time scale {}, {} store{}, {} cores, {} + {} positions x {} + {} "
             "samples\n",
             stations, time_scale, shared_store ? "one shared" : "own", shared_store ? "" : "s", cores,
             configs[0].schedule.positions.size(), configs[0].verify.positions.size(),
             configs[0].schedule.samples_per_position, configs[0].verify.samples_per_position);
  std::fflush(stdout);

  // 1. Lone `run`s of station 1's configuration, each on a fresh rig of its own (same unit
  // serial, its table at home like the others'), each into a store of its own. Their mean is
  // the reference; their spread is the run-to-run variation.
  double lone_run_s = 0.0;
  double lone_cpu_s = 0.0;
  bool lone_complete = true;
  for (int k = 0; k < lone_runs; ++k) {
    auto lone_sc = rig::demo_sim_config("BENCH-0001", time_scale);
    lone_sc.compass.link_path = (dir / fmt::format("compass-lone-{}", k + 1)).string();
    drivers::sim::SimRig lone_rig(lone_sc);
    lone_rig.start();
    rig::StationConfig lone_config = configs[0];
    lone_config.turntable.link.port = lone_rig.modbus_port();
    lone_config.encoder.link.port = lone_rig.modbus_port();
    lone_config.compass.port = lone_rig.compass_pty_path();
    lone_config.db_path = dir / fmt::format("lone-{}.db", k + 1);
    const fs::path lone_toml = dir / fmt::format("lone-{}.toml", k + 1);
    std::ofstream(lone_toml) << rig::to_toml(lone_config);
    const double cpu_before_lone = children_cpu_s();
    const auto lone_started = Clock::now();
    const pid_t lone = spawn({exe, "run", "--config", lone_toml.string(), "--unit", "BENCH-0001"}, log);
    const int lone_exit = wait_exit(lone);
    const double wall_s = std::chrono::duration<double>(Clock::now() - lone_started).count();
    const double cpu = children_cpu_s() - cpu_before_lone;
    const RunFigures f = run_figures(lone_config.db_path, configs[0].station_id, "BENCH-0001", configs[0]);
    if (lone_exit != 0 || !f.found) {
      fmt::print(stderr, "line_service_benchmark: the lone run failed (exit {}); see {}\n", lone_exit, log.string());
      return 1;
    }
    fmt::print("lone run {}: {:.2f} s (process {:.2f} s wall), CPU {:.2f} s, {} positions, {} samples, {}\n", k + 1,
               f.run_s, wall_s, cpu, f.positions, f.samples, f.complete ? "complete" : "INCOMPLETE");
    std::fflush(stdout);
    lone_run_s += f.run_s / lone_runs;
    lone_cpu_s += cpu / lone_runs;
    lone_complete = lone_complete && f.complete;
  }
  if (lone_runs > 1) fmt::print("lone runs: mean {:.2f} s, CPU {:.2f} s\n", lone_run_s, lone_cpu_s);

  // 2. `serve` with every station started at once.
  int pipe_fds[2];
  if (::pipe(pipe_fds) != 0) return 1;
  const double cpu_before_serve = children_cpu_s();
  rusage self_before{};
  ::getrusage(RUSAGE_SELF, &self_before);
  const pid_t serve = spawn({exe, "serve", "--config", (dir / "line.toml").string()}, log, pipe_fds[1]);
  ::close(pipe_fds[1]);
  std::string banner;
  for (char c; ::read(pipe_fds[0], &c, 1) == 1 && c != '\n';) banner.push_back(c);
  ::close(pipe_fds[0]);
  const auto at = banner.rfind(':');
  const int port = at == std::string::npos ? 0 : std::atoi(banner.c_str() + at + 1);
  if (port <= 0) {
    fmt::print(stderr, "line_service_benchmark: serve did not start: \"{}\"; see {}\n", banner, log.string());
    ::kill(serve, SIGKILL);
    wait_exit(serve);
    return 1;
  }
  const auto serve_started = Clock::now();
  for (int i = 0; i < stations; ++i) {
    const HttpReply r = request(port, http::verb::post, fmt::format("/api/stations/bench-st{}/start", i + 1),
                                Json{{"unit", fmt::format("BENCH-{:04d}", i + 1)}}.dump());
    if (r.status != 202) fmt::print(stderr, "start bench-st{}: {} {}\n", i + 1, r.status, r.body);
  }
  // Followed until no station runs (a poll a second: the service's own work dominates).
  for (;;) {
    const Json all = Json::parse(request(port, http::verb::get, "/api/stations").body, nullptr, false);
    int busy = 0;
    if (all.is_object()) {
      for (const Json& s : all["stations"]) busy += s["state"] == "running" || s["state"] == "stopping";
    }
    if (busy == 0) break;
    std::this_thread::sleep_for(std::chrono::seconds(1));
  }
  const double serve_wall_s = std::chrono::duration<double>(Clock::now() - serve_started).count();
  ::kill(serve, SIGTERM);
  const int serve_exit = wait_exit(serve);
  const double serve_cpu_s = children_cpu_s() - cpu_before_serve;
  rusage self_after{};
  ::getrusage(RUSAGE_SELF, &self_after);
  const double sims_cpu_s = cpu_s(self_after) - cpu_s(self_before);

  fmt::print("serve: {} stations at once, {:.2f} s wall until all ended, exit {}, CPU {:.2f} s = {:.2f} s per "
             "station ({:.2f}x a lone run's CPU); the {} simulated rigs (this process) {:.2f} s\n",
             stations, serve_wall_s, serve_exit, serve_cpu_s, serve_cpu_s / stations,
             serve_cpu_s / stations / lone_cpu_s, stations, sims_cpu_s);
  fmt::print("{:<10} {:>10} {:>10} {:>8} {:>10} {:>10} {}\n", "station", "state", "run s", "x lone", "positions",
             "samples", "lost");
  bool all_complete = lone_complete;
  double worst = 0.0;
  for (int i = 0; i < stations; ++i) {
    const RunFigures f = run_figures(configs[static_cast<std::size_t>(i)].db_path, configs[static_cast<std::size_t>(i)].station_id,
                                     fmt::format("BENCH-{:04d}", i + 1), configs[static_cast<std::size_t>(i)]);
    const double ratio = f.run_s / lone_run_s;
    worst = std::max(worst, ratio);
    all_complete = all_complete && f.complete;
    fmt::print("{:<10} {:>10} {:>10.2f} {:>8.3f} {:>4}/{:<5} {:>5}/{:<5} {}\n", fmt::format("bench-st{}", i + 1),
               f.found ? f.state : "no run", f.run_s, ratio, f.positions, f.positions_expected, f.samples,
               f.samples_expected, f.complete ? "none" : "LOST");
  }
  fmt::print("worst station: {:.3f}x the lone run{}; samples: {}\n", worst, lone_runs > 1 ? "s' mean" : "",
             all_complete ? "none lost" : "SOME LOST OR RUNS INCOMPLETE");
  rigs.clear();
  if (own_dir) fs::remove_all(dir);
  return all_complete ? 0 : 1;
}
