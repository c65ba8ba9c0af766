// Cycle-time benchmark: whole runs on the simulated table against their stop-and-go lower bound,
// and the sweep calibration against the stop-and-go one.
//
//   cycle_time_benchmark [--time-scale X] [--only listed|optimised|sweep] [--samples-per-position K]
//                        [--units N] [--latency-ms L]
//
// --units N runs N simulated units (random error models, seeds 1..N) per scenario, all at once;
// --latency-ms L gives every simulated unit a sample latency of L ms (default 0), which the sweep
// estimates (it is never configured). Per run it also prints the verification's peak and RMS
// heading error and the predicted heading uncertainty of its calibration samples: the
// Cramer-Rao bound on the level RMS heading error (heading_bound.hpp) of the recorded
// calibration attitudes, and that bound x sqrt(calibration phase time), the uncertainty of one
// second of table time (lower is better). The sweep's calibration phase runs from its
// sweep_plan event to its last ring.
//
// Each scenario runs one unit through `run` (the station engine, real drivers, Modbus TCP on
// loopback, the unit on a pty, a SQLite file) on its own simulated rig, all scenarios at once
// (each rig on its own threads). Times are the simulated table's (wall time x time scale; the
// default 1 is real time). Per phase it prints the measured time (from the phase's visit_order
// event to its last committed position) and the stop-and-go lower bound: the model's move
// times along the order the run recorded (visit_order.hpp), plus the settle time and the
// sampling time (samples / stream rate) of every position. The configuration is the built-in
// default (paper46 and level36+tilt30, settle 300 ms, 10 samples at 10 Hz) pointed at the rig.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <random>
#include <cstdlib>
#include <filesystem>
#include <mutex>
#include <ostream>
#include <streambuf>
#include <string>
#include <thread>
#include <vector>

#include <unistd.h>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include <CLI/CLI.hpp>

#include "compass/calib/heading_bound.hpp"
#include "compass/db/run_store.hpp"
#include "compass/drivers/sim/sim_rig.hpp"
#include "compass/rig/demo.hpp"
#include "compass/rig/station.hpp"
#include "compass/rig/station/run_ledger.hpp"
#include "compass/rig/station/sweep_runner.hpp"
#include "compass/rig/station/visit_order.hpp"

namespace {

namespace fs = std::filesystem;
using namespace compass;
using Clock = std::chrono::steady_clock;

/// An ostream whose every line is kept with the time it was written.
class TimedLines : public std::streambuf {
 public:
  struct Line {
    Clock::time_point time;
    std::string text;
  };
  std::vector<Line> lines;

 protected:
  int overflow(int c) override {
    if (c == traits_type::eof()) return 0;
    if (c == '\n') {
      lines.push_back({Clock::now(), current_});
      current_.clear();
    } else {
      current_.push_back(static_cast<char>(c));
    }
    return c;
  }

 private:
  std::string current_;
};

struct Scenario {
  std::string name;
  std::string order;  ///< "optimised" or "as-listed"
  bool sweep = false;
  std::uint64_t unit_seed = 0;  ///< 0: the simulator's default unit
};

struct PhaseFigures {
  double measured_s = 0.0;
  double move_s = 0.0;   ///< model, along the recorded order
  double bound_s = 0.0;  ///< move + settle + sampling
  int positions = 0;
};

struct Outcome {
  std::string name;
  int exit_code = -1;
  std::string message;
  double run_s = 0.0;
  PhaseFigures phase[2];
  double peak_error_deg = 0.0;
  double rms_error_deg = 0.0;
  double bound_rms_deg = 0.0;  ///< predicted level RMS heading error of the calibration samples
  double latency_ms = -1.0;    ///< the sweep's estimate (-1: none)
};

Outcome run_scenario(const Scenario& sc, int index, double time_scale, int samples, int latency_ms,
                     const fs::path& dir) {
  Outcome out;
  out.name = sc.name;
  const std::string serial = fmt::format("BENCH-{:04d}", index);
  drivers::sim::SimRigConfig sim = rig::demo_sim_config(serial, time_scale);
  if (sc.unit_seed != 0) {
    std::mt19937_64 rng(sc.unit_seed);
    calib::ErrorModelBounds bounds;
    bounds.mag_noise_sigma_rel = sim.compass.errors.mag_noise_sigma_rel;
    bounds.accel_noise_sigma_mps2 = sim.compass.errors.accel_noise_sigma_mps2;
    sim.compass.errors = calib::random_error_model(rng, bounds);
    sim.compass.seed = sc.unit_seed;
  }
  sim.compass.latency_ms = latency_ms;
  drivers::sim::SimRig rig(sim);
  rig.start();
  rig::StationConfig config = rig::default_station_config();
  config.station_id = fmt::format("bench-{}", index);
  config.turntable.link.port = rig.modbus_port();
  config.encoder.link.port = rig.modbus_port();
  config.compass.port = rig.compass_pty_path();
  config.db_path = dir / fmt::format("{}.db", sc.name);
  config.schedule.order = sc.order;
  if (sc.sweep) config.schedule.mode = "sweep";
  config.verify.order = sc.order;
  config.schedule.samples_per_position = samples;
  config.verify.samples_per_position = samples;
  // Wall-clock settings scaled so that the table's time sees the default station.
  const auto scaled = [&](int ms, int floor_ms) { return std::max(floor_ms, static_cast<int>(ms / time_scale)); };
  config.turntable.settle_time_ms = scaled(config.turntable.settle_time_ms, 1);
  config.turntable.poll_period_ms = scaled(config.turntable.poll_period_ms, 1);
  config.turntable.settle_timeout_ms = scaled(config.turntable.settle_timeout_ms, 2000);
  config.turntable.home_timeout_ms = scaled(config.turntable.home_timeout_ms, 5000);
  rig::resolve_schedules(config);
  const double settle_s = rig::default_station_config().turntable.settle_time_ms / 1000.0;
  const double sample_s = samples / static_cast<double>(config.compass.stream_rate_hz);

  TimedLines lines;
  std::ostream stream(&lines);
  rig::RunOptions options;
  options.unit_serial = serial;
  options.output = rig::OutputMode::json;
  options.out = &stream;
  options.handle_signals = false;
  const Clock::time_point started = Clock::now();
  const rig::RunResult result = rig::run_station(config, options);
  out.run_s = std::chrono::duration<double>(Clock::now() - started).count() * time_scale;
  out.exit_code = result.exit_code;
  out.message = result.message;

  if (const char* log_dir = std::getenv("CYCLE_BENCH_LOG_DIR")) {
    std::FILE* f = std::fopen((fs::path(log_dir) / (sc.name + ".jsonl")).c_str(), "w");
    for (const TimedLines::Line& line : lines.lines) {
      std::fprintf(f, "%.3f %s\n", std::chrono::duration<double>(line.time - started).count(), line.text.c_str());
    }
    std::fclose(f);
  }
  const rig::MotionLimits limits = rig::motion_limits(config.turntable);
  Clock::time_point phase_start[2]{};
  Clock::time_point phase_end[2]{};
  rig::TablePose pose;  // the run starts at home
  for (const TimedLines::Line& line : lines.lines) {
    const nlohmann::json j = nlohmann::json::parse(line.text, nullptr, false);
    if (j.is_discarded()) continue;
    if (j.value("type", "") == "event" && j.value("kind", "") == rig::kSweepPlanEvent) {
      phase_start[0] = line.time;
      out.phase[0].positions = static_cast<int>(config.schedule.sweep_pitches_deg.size());
    } else if (j.value("type", "") == "event" && j.value("kind", "") == rig::kVisitOrderEvent) {
      const rig::RecordedOrder r = rig::parse_visit_order_event(j.value("detail", ""));
      if (!r.phase) continue;
      const auto& positions = *r.phase == db::Phase::calibration ? config.schedule.positions : config.verify.positions;
      const auto order = rig::parse_order(r.order_text, static_cast<int>(positions.size()));
      if (!order) continue;
      PhaseFigures& f = out.phase[static_cast<int>(*r.phase)];
      for (int k : *order) {
        const rig::Move m = rig::table_move(pose, positions[static_cast<std::size_t>(k)], limits);
        f.move_s += m.time_s;
        pose = m.end;
      }
      f.positions = static_cast<int>(positions.size());
      f.bound_s = f.move_s + f.positions * (settle_s + sample_s);
      phase_start[static_cast<int>(*r.phase)] = line.time;
    } else if (j.value("type", "") == "position") {
      phase_end[j.value("phase", "") == "calibration" ? 0 : 1] = line.time;
    }
  }
  for (int p = 0; p < 2; ++p) {
    out.phase[p].measured_s = std::chrono::duration<double>(phase_end[p] - phase_start[p]).count() * time_scale;
  }
  out.peak_error_deg = result.peak_error_deg;
  out.rms_error_deg = result.rms_error_deg;
  if (result.exit_code == 0 || result.exit_code == 3) {
    db::RunStore store = db::RunStore::open(config.db_path, db::RunStore::Mode::read_only);
    std::vector<calib::Attitude> attitudes;
    const double north = config.north_offset_deg;
    for (const db::Position& p : store.positions(result.run_id, db::Phase::calibration)) {
      if (sc.sweep) {
        for (const db::Sample& s : p.samples) {
          if (s.truth_deg) attitudes.push_back({(*s.truth_deg)[0] + north, (*s.truth_deg)[1], (*s.truth_deg)[2]});
        }
      } else {
        attitudes.push_back({p.truth_heading_deg + north, p.truth_pitch_deg, p.truth_roll_deg});
      }
    }
    calib::HeadingBoundOptions bo;
    bo.mag_noise_sigma_uT = sim.compass.errors.mag_noise_sigma_rel * sim.compass.field.magnitude_uT;
    bo.accel_noise_sigma_mps2 = sim.compass.errors.accel_noise_sigma_mps2;
    bo.samples_per_position = sc.sweep ? 1 : samples;
    const calib::HeadingBound b = calib::level_heading_bound(sim.compass.errors, sim.compass.field, attitudes, bo);
    out.bound_rms_deg = b.status == calib::FitStatus::ok ? b.rms_deg : -1.0;
    if (const auto cal = store.run_calibration(result.run_id)) {
      const auto q = nlohmann::json::parse(cal->quality_json, nullptr, false);
      if (!q.is_discarded() && q.contains("sample_latency")) out.latency_ms = q["sample_latency"].value("latency_ms", -1.0);
    }
  }
  rig.stop();
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  std::setvbuf(stdout, nullptr, _IOLBF, 0);
  double time_scale = 1.0;
  int samples = 10;
  int units = 1;
  int latency_ms = 0;
  std::string only;
  CLI::App app{"cycle_time_benchmark: whole runs on the simulated table against their stop-and-go lower bound"};
  app.add_option("--time-scale", time_scale, "table seconds per wall second")->capture_default_str()->check(CLI::Range(1.0, 1000.0));
  app.add_option("--samples-per-position", samples, "readings per position")->capture_default_str()->check(CLI::Range(1, 1000000000));
  app.add_option("--only", only, "one scenario")->check(CLI::IsMember({"listed", "optimised", "sweep"}));
  app.add_option("--units", units, "simulated units, each in every scenario, all at once")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000000));
  app.add_option("--latency-ms", latency_ms, "the simulated unit's sample latency")
      ->capture_default_str()
      ->check(CLI::Range(0, 1000000000));
  CLI11_PARSE(app, argc, argv);
  std::vector<Scenario> scenarios;
  for (int u = 1; u <= units; ++u) {
    const std::uint64_t seed = units > 1 ? static_cast<std::uint64_t>(u) : 0;
    const std::string suffix = units > 1 ? fmt::format("-u{}", u) : "";
    if (only.empty() || only == "listed") scenarios.push_back({"listed" + suffix, "as-listed", false, seed});
    if (only.empty() || only == "optimised") scenarios.push_back({"optimised" + suffix, "optimised", false, seed});
    if (only.empty() || only == "sweep") scenarios.push_back({"sweep" + suffix, "optimised", true, seed});
  }
  const fs::path dir = fs::temp_directory_path() / fmt::format("compass-cycle-bench-{}", ::getpid());
  fs::create_directories(dir);
  std::printf("time scale %g (table seconds per wall second), %d samples per position, %zu scenarios at once, "
              "unit latency %d ms\n",
              time_scale, samples, scenarios.size(), latency_ms);
  std::vector<Outcome> outcomes(scenarios.size());
  std::vector<std::thread> threads;
  for (std::size_t k = 0; k < scenarios.size(); ++k) {
    threads.emplace_back([&, k] {
      try {
        outcomes[k] = run_scenario(scenarios[k], static_cast<int>(k + 1), time_scale, samples, latency_ms, dir);
      } catch (const std::exception& e) {
        outcomes[k].name = scenarios[k].name;
        outcomes[k].message = e.what();
      }
    });
  }
  for (std::thread& t : threads) t.join();
  int rc = 0;
  std::printf("\n| order | phase | positions | moves (model) s | lower bound s | measured s | measured / bound |\n");
  std::printf("|---|---|---|---|---|---|---|\n");
  for (const Outcome& o : outcomes) {
    if (o.exit_code != 0 && o.exit_code != 3) {
      std::printf("| %s | run failed (exit %d): %s | | | | | |\n", o.name.c_str(), o.exit_code, o.message.c_str());
      rc = 1;
      continue;
    }
    if (o.phase[0].bound_s == 0.0) {  // a sweep: its calibration has no stop-and-go bound
      std::printf("| %s | calibration (sweep) | %d rings | | | %.1f | |\n", o.name.c_str(), o.phase[0].positions,
                  o.phase[0].measured_s);
      const PhaseFigures& f = o.phase[1];
      std::printf("| %s | verification | %d | %.1f | %.1f | %.1f | %.3f |\n", o.name.c_str(), f.positions, f.move_s,
                  f.bound_s, f.measured_s, f.measured_s / f.bound_s);
      std::printf("| %s | whole run (connect .. certificate) | | | | %.1f | |\n", o.name.c_str(), o.run_s);
      continue;
    }
    double bound = 0.0;
    double measured = 0.0;
    for (int p = 0; p < 2; ++p) {
      const PhaseFigures& f = o.phase[p];
      std::printf("| %s | %s | %d | %.1f | %.1f | %.1f | %.3f |\n", o.name.c_str(), p == 0 ? "calibration" : "verification",
                  f.positions, f.move_s, f.bound_s, f.measured_s, f.measured_s / f.bound_s);
      bound += f.bound_s;
      measured += f.measured_s;
    }
    std::printf("| %s | both phases | | | %.1f | %.1f | %.3f |\n", o.name.c_str(), bound, measured, measured / bound);
    std::printf("| %s | whole run (connect .. certificate) | | | %.1f | %.1f | %.3f |\n", o.name.c_str(), bound, o.run_s,
                o.run_s / bound);
  }
  std::printf("\n| run | calibration phase s | predicted level RMS deg | x sqrt(phase s) | verification peak deg | "
              "RMS deg | latency estimate ms |\n");
  std::printf("|---|---|---|---|---|---|---|\n");
  for (const Outcome& o : outcomes) {
    if (o.exit_code != 0 && o.exit_code != 3) continue;
    const std::string latency = o.latency_ms >= 0.0 ? fmt::format("{:.2f}", o.latency_ms) : std::string("-");
    std::printf("| %s | %.1f | %.4f | %.4f | %.3f | %.3f | %s |\n", o.name.c_str(), o.phase[0].measured_s,
                o.bound_rms_deg, o.bound_rms_deg * std::sqrt(o.phase[0].measured_s), o.peak_error_deg, o.rms_error_deg,
                latency.c_str());
  }
  std::error_code ec;
  fs::remove_all(dir, ec);
  return rc;
}
