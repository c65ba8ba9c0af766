// The fault matrix: every fault the simulators can inject, at several moments of a run, with
// the real station (the compass-rig binary as a child process) against an in-process simulated
// rig. Each cell must end in one of two ways, never in a hang: the run completed and is correct
// (PASS, every position once, one calibration, one certificate resting on the stored samples,
// the unit holding the stored calibration), or it stopped resumable (exit 4, the run
// `interrupted`, every stored position whole, no certificate, the table at rest) and `--resume`
// with the fault lifted completed it as above. Rows whose documented handling recovers
// (docs/station.md, "Faults") must complete without a resume; rows whose fault outlasts every
// bound must stop resumable. The evidence column proves the fault reached the run.
//
// The outcome is printed as a table; with COMPASS_FAULT_MATRIX_DOC=FILE it is also written as
// the Markdown page docs/fault-matrix.md (scripts/fault-matrix.sh). The cells run in parallel
// (COMPASS_FAULT_MATRIX_JOBS, default 6: a run mostly waits on the simulator's clock), the
// simulated rig 50 times faster than real time; COMPASS_FAULT_MATRIX_ROWS=TEXT runs the rows
// whose name holds TEXT only. ctest label: fault-matrix.
#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <iomanip>
#include <iostream>
#include <map>
#include <mutex>
#include <regex>
#include <sstream>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <gtest/gtest.h>

#include "rig_test_support.hpp"

#ifndef COMPASS_RIG_BINARY
#error "COMPASS_RIG_BINARY must name the compass-rig executable"
#endif

extern char** environ;

namespace compass::rig::test {
namespace {

using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;
namespace sim = drivers::sim;

// ---- the child process ----

struct Child {
  pid_t pid = -1;
  std::filesystem::path out;
  std::filesystem::path err;
};

/// Starts compass-rig with `args` (posix_spawn: safe from a process with many threads).
Child spawn_rig(const std::vector<std::string>& args, const std::filesystem::path& dir, const std::string& tag) {
  Child c;
  c.out = dir / (tag + ".out");
  c.err = dir / (tag + ".err");
  std::string binary = COMPASS_RIG_BINARY;
  std::vector<std::string> copy = args;
  std::vector<char*> argv{binary.data()};
  for (auto& a : copy) argv.push_back(a.data());
  argv.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 0, "/dev/null", O_RDONLY, 0);
  posix_spawn_file_actions_addopen(&actions, 1, c.out.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_addopen(&actions, 2, c.err.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  if (posix_spawn(&c.pid, binary.c_str(), &actions, nullptr, argv.data(), environ) != 0) c.pid = -1;
  posix_spawn_file_actions_destroy(&actions);
  return c;
}

/// The exit code, 128 + signal for a signal; nullopt when it is still running at `deadline`.
std::optional<int> wait_exit_until(const Child& c, Clock::time_point deadline) {
  for (;;) {
    int status = 0;
    const pid_t r = ::waitpid(c.pid, &status, WNOHANG);
    if (r == c.pid) {
      if (WIFEXITED(status)) return WEXITSTATUS(status);
      if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
      return -1;
    }
    if (r < 0) return -1;
    if (Clock::now() >= deadline) return std::nullopt;
    std::this_thread::sleep_for(5ms);
  }
}

void kill_and_reap(const Child& c) {
  ::kill(c.pid, SIGKILL);
  int status = 0;
  ::waitpid(c.pid, &status, 0);
}

std::string slurp(const std::filesystem::path& p) {
  std::ifstream in(p);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

/// The last line of `text` (the one-line reason of a run that ended without a verdict).
std::string last_line(const std::string& text) {
  std::string t = text;
  while (!t.empty() && t.back() == '\n') t.pop_back();
  const auto at = t.rfind('\n');
  return at == std::string::npos ? t : t.substr(at + 1);
}

std::string last_lines(const std::string& text, int n) {
  std::size_t at = text.size();
  for (int k = 0; k <= n && at != std::string::npos && at > 0; ++k) at = text.rfind('\n', at - 1);
  return at == std::string::npos ? text : text.substr(at + 1);
}

// ---- the matrix ----

enum class Moment { calibration, move, verification };
constexpr Moment kMoments[] = {Moment::calibration, Moment::move, Moment::verification};

const char* to_string(Moment m) {
  switch (m) {
    case Moment::calibration: return "calibration";
    case Moment::move: return "during a move";
    case Moment::verification: return "verification";
  }
  return "?";
}

/// What the documented handling of a fault leads to.
enum class Expect {
  completes,  ///< recovered within the run
  stops,      ///< outlasts every bound: stops resumable (exit 4), then resumes
  either,     ///< depends on what the fault hits (e.g. a read is retried, a command is not)
};

const char* to_string(Expect e) {
  switch (e) {
    case Expect::completes: return "completes";
    case Expect::stops: return "stops, resumes";
    case Expect::either: return "either";
  }
  return "?";
}

/// One running cell: the rig, the station, the child and what the fault row may look at.
struct Cell {
  TestRig rig;
  Clock::time_point injected_at;
  std::uint64_t counter_before = 0;  ///< a counter the row's evidence compares against
  explicit Cell(const std::function<void(sim::SimRigConfig&)>& tweak) : rig("SIM-0001", tweak) {}
  sim::SimModbusServer& server() { return rig.rig->modbus_server(); }
  sim::SimWorld& world() { return rig.rig->world(); }
  sim::SimCompass& compass() { return rig.rig->compass(); }
  bool has_event(const std::string& kind) const { return has_event_any(rig.config.db_path, kind); }
  double since_injection_s() const { return std::chrono::duration<double>(Clock::now() - injected_at).count(); }
};

struct Fault {
  std::string name;
  std::string how;  ///< the knob, for the page
  Expect expect;
  std::function<void(Cell&)> inject;
  /// True once the fault may be lifted (polled while the run goes on); empty: it stays until
  /// the first run has ended.
  std::function<bool(Cell&)> lift_when;
  std::function<void(Cell&)> lift;
  /// Proof that the fault reached the run, or "" if it did not (checked after the first run).
  std::function<std::string(Cell&)> evidence;
  std::function<void(StationConfig&)> configure = {};
  std::function<void(sim::SimRigConfig&)> configure_sim = {};
};

void lift_modbus(Cell& c) { c.server().clear_faults(); }

/// "3 requests unanswered" ("" for none): `one` and `many` are the phrase after the number.
std::string count_of(std::uint64_t n, const char* one, const char* many) {
  return n == 0 ? "" : fmt::format("{} {}", n, n == 1 ? one : many);
}

std::string event_evidence(Cell& c, std::initializer_list<const char*> kinds) {
  std::string out;
  for (const char* k : kinds) {
    if (c.has_event(k)) out += (out.empty() ? "" : ", ") + std::string(k) + " event";
  }
  return out;
}

std::vector<Fault> faults() {
  using std::chrono::milliseconds;
  std::vector<Fault> f;
  f.push_back({"no reply (3 requests)", "`set_no_reply(3)`", Expect::completes,
               [](Cell& c) { c.counter_before = c.server().counters().ignored; c.server().set_no_reply(3); },
               {}, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().ignored - c.counter_before, "request unanswered", "requests unanswered"); }});
  f.push_back({"late reply (700 ms, for 1.5 s)", "`set_reply_delay(700ms)`, lifted after 1.5 s", Expect::completes,
               [](Cell& c) { c.server().set_reply_delay(milliseconds(700)); },
               [](Cell& c) { return c.since_injection_s() > 1.5; }, lift_modbus,
               [](Cell& c) { return event_evidence(c, {"retry", "connection_lost"}); }});
  f.push_back({"exception 6, busy (3 replies)", "`set_exception(6, 3)`", Expect::completes,
               [](Cell& c) { c.counter_before = c.server().counters().exceptions; c.server().set_exception(6, 3); },
               {}, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().exceptions - c.counter_before, "exception reply", "exception replies"); }});
  f.push_back({"exception 4, device failure (1 reply)", "`set_exception(4, 1)`", Expect::either,
               [](Cell& c) { c.counter_before = c.server().counters().exceptions; c.server().set_exception(4, 1); },
               {}, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().exceptions - c.counter_before, "exception reply", "exception replies"); }});
  f.push_back({"exception 4 on every encoder read", "`set_exception_on_register(2, 6, 4, input)`", Expect::stops,
               [](Cell& c) {
                 c.counter_before = c.server().counters().exceptions;
                 c.server().set_exception_on_register(2, 6, 4, sim::RegisterKind::input);
               },
               {}, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().exceptions - c.counter_before, "exception reply", "exception replies"); }});
  f.push_back({"dropped connection", "`drop_connection_after(2)`", Expect::completes,
               [](Cell& c) { c.server().drop_connection_after(2); }, {}, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().dropped_connections, "connection dropped", "connections dropped"); }});
  f.push_back({"accept-and-close (for 1.5 s)", "`drop_connection_after(0)`, `close_on_accept(-1)`, lifted after 1.5 s",
               Expect::completes,
               [](Cell& c) { c.server().drop_connection_after(0); c.server().close_on_accept(-1); },
               [](Cell& c) { return c.since_injection_s() > 1.5; }, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().connections_closed_on_accept, "connection closed on accept", "connections closed on accept"); }});
  f.push_back({"accept-and-close (for good)", "`drop_connection_after(0)`, `close_on_accept(-1)`", Expect::stops,
               [](Cell& c) { c.server().drop_connection_after(0); c.server().close_on_accept(-1); }, {}, lift_modbus,
               [](Cell& c) { return count_of(c.server().counters().connections_closed_on_accept, "connection closed on accept", "connections closed on accept"); }});
  for (double rate : {0.01, 0.05, 0.20}) {
    f.push_back({fmt::format("serial garbage {:g} %", 100 * rate),
                 fmt::format("`garbage_rate`, `bad_checksum_rate`, `truncated_rate` {:g} each, for the rest of the run", rate),
                 Expect::completes,
                 [rate](Cell& c) {
                   sim::SimCompassFaults faults = c.compass().faults();
                   faults.garbage_rate = faults.bad_checksum_rate = faults.truncated_rate = rate;
                   c.compass().set_faults(faults);
                 },
                 {}, [](Cell& c) { c.compass().set_faults({}); },
                 [](Cell& c) {
                   // what the simulator corrupted, and the run's record of what it dropped
                   const auto k = c.compass().counters();
                   if (!c.has_event("dropped_sentences")) return std::string();
                   return count_of(k.garbage_bursts + k.bad_checksums + k.truncated, "sentence corrupted", "sentences corrupted") +
                          ", dropped_sentences event";
                 }});
  }
  f.push_back({"absurd values 5 %", "`absurd_rate` 0.05 (1e30 uT, -1e30 m/s^2, 1e300 degC), for the rest of the run",
               Expect::completes,
               [](Cell& c) {
                 sim::SimCompassFaults faults = c.compass().faults();
                 faults.absurd_rate = 0.05;
                 c.compass().set_faults(faults);
               },
               {}, [](Cell& c) { c.compass().set_faults({}); },
               [](Cell& c) {
                 if (!c.has_event("dropped_sentences")) return std::string();
                 return count_of(c.compass().counters().absurd_samples, "absurd sample sent", "absurd samples sent") +
                        ", dropped_sentences event";
               }});
  f.push_back({"silence (1.5 s)", "`silence_for(1500ms)`", Expect::completes,
               [](Cell& c) { c.compass().silence_for(milliseconds(1500)); }, {},
               [](Cell& c) { c.compass().clear_silence(); },
               [](Cell& c) { return event_evidence(c, {"serial"}); }});
  f.push_back({"silence (for good)", "`silence_for(0ms)`", Expect::stops,
               [](Cell& c) { c.compass().silence_for(milliseconds(0)); }, {},
               [](Cell& c) { c.compass().clear_silence(); },
               [](Cell& c) { return event_evidence(c, {"serial"}); }});
  f.push_back({"unplug and replug", "`disconnect_now()` (back after 100 ms)", Expect::completes,
               [](Cell& c) { c.compass().disconnect_now(); }, {}, [](Cell&) {},
               [](Cell& c) { return count_of(c.compass().counters().disconnects, "disconnect", "disconnects"); }});
  // Lifted as soon as the table latches its fault, seen in the world itself: waiting for the
  // stored event instead lets a loaded machine fault the table three times (a stall for good).
  f.push_back({"stall (until the fault shows)", "`set_stall(true)`, lifted once the table latches the fault",
               Expect::completes, [](Cell& c) { c.world().set_stall(true); },
               [](Cell& c) {
                 return c.world().table_status().fault || c.has_event("fault") || c.has_event("settle_timeout");
               },
               [](Cell& c) { c.world().set_stall(false); },
               [](Cell& c) { return event_evidence(c, {"fault", "settle_timeout"}); }});
  f.push_back({"stall (for good)", "`set_stall(true)`", Expect::stops, [](Cell& c) { c.world().set_stall(true); }, {},
               [](Cell& c) { c.world().set_stall(false); },
               [](Cell& c) { return event_evidence(c, {"fault", "settle_timeout"}); }});
  f.push_back({"following error", "`inject_following_error()`", Expect::completes,
               [](Cell& c) { c.world().inject_following_error(); }, {}, [](Cell&) {},
               [](Cell& c) { return event_evidence(c, {"fault", "fault_cleared"}); }});
  f.push_back({"e-stop (released once seen)", "`set_estop(true)`, released once the fault event is stored",
               Expect::completes, [](Cell& c) { c.world().set_estop(true); },
               [](Cell& c) { return c.has_event("fault"); }, [](Cell& c) { c.world().set_estop(false); },
               [](Cell& c) { return event_evidence(c, {"fault", "fault_cleared"}); }});
  f.push_back({"e-stop (held)", "`set_estop(true)`", Expect::stops, [](Cell& c) { c.world().set_estop(true); }, {},
               [](Cell& c) { c.world().set_estop(false); },
               [](Cell& c) { return event_evidence(c, {"fault"}); }});
  f.push_back({"heartbeat loss (3 s)", "exception 4 on every write of holding register 8 for 3 s",
               Expect::completes,
               [](Cell& c) { c.server().set_exception_on_register(1, 8, 4, sim::RegisterKind::holding); },
               [](Cell& c) { return c.since_injection_s() > 3.0; }, lift_modbus,
               [](Cell& c) {
                 std::string e = event_evidence(c, {"heartbeat", "fault"});
                 return c.has_event("heartbeat") ? e : "";
               }});
  f.push_back({"encoder invalid (1 s)", "`set_encoder_invalid(true)`, lifted after 1 s", Expect::completes,
               [](Cell& c) { c.world().set_encoder_invalid(true); },
               [](Cell& c) { return c.since_injection_s() > 1.0; }, [](Cell& c) { c.world().set_encoder_invalid(false); },
               [](Cell& c) { return event_evidence(c, {"encoder_invalid"}); }});
  f.push_back({"encoder invalid (for good)", "`set_encoder_invalid(true)`", Expect::stops,
               [](Cell& c) { c.world().set_encoder_invalid(true); }, {},
               [](Cell& c) { c.world().set_encoder_invalid(false); },
               [](Cell& c) { return event_evidence(c, {"encoder_invalid"}); }});
  return f;
}

/// The station of every cell: the test rig's, with bounds short enough for a matrix (a fault
/// that outlasts them stops the run in seconds, not minutes).
void matrix_config(StationConfig& config) {
  config.turntable.fault_abort_after_s = 4;
  config.turntable.reconnect_timeout_s = 4;
  config.compass.reopen_timeout_s = 4;
}

struct Outcome {
  std::string fault;
  Moment moment = Moment::calibration;
  Expect expect = Expect::either;
  std::string at;           ///< where the run was when the fault came
  int first_exit = -1;      ///< -1: did not end (a hang)
  std::string first_reason;  ///< the one-line reason of a stopped run
  std::string events;       ///< the fault's events in the store (kind x count)
  std::string evidence;
  bool resumed = false;
  int resume_exit = -1;
  double seconds = 0.0;
  std::vector<std::string> problems;
  std::string rerun_after;  ///< the first problem of a cell that was run again alone ("" if not)

  std::string result() const {
    if (first_exit == 0) return "completed";
    if (first_exit == kExitAborted && resumed && resume_exit == 0) return "stopped, resumed";
    if (first_exit < 0) return "HANG";
    return fmt::format("exit {}", first_exit);
  }
};

/// What a finished or stopped run left in the store, as a list of problems (none: consistent).
std::vector<std::string> check_store(const StationConfig& config, bool complete) {
  std::vector<std::string> problems;
  const auto problem = [&](std::string p) { problems.push_back(std::move(p)); };
  db::RunStore store = db::RunStore::open(config.db_path, db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  if (runs.size() != 1) {
    problem(fmt::format("{} runs in the store, not 1", runs.size()));
    return problems;
  }
  const db::Run& run = runs[0];
  if (run.state != (complete ? db::RunState::completed : db::RunState::interrupted)) {
    problem(fmt::format("run state {} ({})", db::to_string(run.state), run.state_detail));
  }
  std::set<std::pair<int, int>> seen;
  std::size_t counts[2] = {0, 0};
  const drivers::PlausibilityLimits limits = config.compass.plausibility;
  for (const db::Position& p : store.positions(run.id)) {
    const bool calibration = p.phase == db::Phase::calibration;
    const ScheduleConfig& s = calibration ? config.schedule : config.verify;
    if (!seen.insert({static_cast<int>(p.phase), p.index}).second) problem(fmt::format("position {} twice", p.index));
    if (p.index < 0 || static_cast<std::size_t>(p.index) >= s.positions.size()) problem("position outside the schedule");
    if (p.samples.size() != static_cast<std::size_t>(s.samples_per_position)) {
      problem(fmt::format("position {} with {} samples", p.index, p.samples.size()));
    }
    for (const db::Sample& x : p.samples) {
      for (int k = 0; k < 3; ++k) {
        if (!(std::fabs(x.mag_raw_uT[k]) <= limits.max_abs_mag_uT) ||
            !(std::fabs(x.accel_raw_mps2[k]) <= limits.max_abs_accel_mps2)) {
          problem("an implausible sample was stored");
        }
      }
    }
    ++counts[calibration ? 0 : 1];
  }
  const auto certificates = store.certificates(run.id);
  if (complete) {
    if (counts[0] != config.schedule.positions.size() || counts[1] != config.verify.positions.size()) {
      problem(fmt::format("{} + {} positions, not {} + {}", counts[0], counts[1], config.schedule.positions.size(),
                          config.verify.positions.size()));
    }
    if (store.calibrations(run.id).size() != 1) problem("not one calibration");
    if (certificates.size() != 1) {
      problem("not one certificate");
    } else {
      if (certificates[0].samples_sha256 != store.samples_sha256(run.id)) problem("the certificate's hash differs");
      if (certificates[0].verdict != db::Verdict::pass) problem("verdict not PASS");
    }
  } else if (!certificates.empty()) {
    problem("a stopped run has a certificate");
  }
  return problems;
}

/// The unit holds the calibration the store has for its run.
std::string unit_holds_stored_calibration(Cell& c) {
  const auto held = c.compass().stored_calibration();
  if (!held) return "the unit holds no calibration";
  db::RunStore store = db::RunStore::open(c.rig.config.db_path, db::RunStore::Mode::read_only);
  const auto cal = store.calibrations(store.runs("SIM-0001").at(0).id).at(0);
  for (std::size_t k = 0; k < 9; ++k) {
    if (std::fabs(held->numbers[k] - cal.mag_matrix[k]) > 1e-6) return "the unit holds another calibration";
  }
  return "";
}

/// The fault's trace in the store: each event kind a clean run does not have, with its count.
std::string fault_events(const StationConfig& config) {
  static const std::set<std::string> kRoutine = {"run", "calibration", "calibration_write", "certificate", "resume", "unsigned", "visit_order"};
  std::map<std::string, int> kinds;
  db::RunStore store = db::RunStore::open(config.db_path, db::RunStore::Mode::read_only);
  for (const db::Event& e : store.events()) {
    if (!kRoutine.contains(e.kind)) ++kinds[e.kind];
  }
  std::string out;
  for (const auto& [kind, n] : kinds) out += (out.empty() ? "" : ", ") + (n > 1 ? fmt::format("{} x{}", kind, n) : kind);
  return out.empty() ? "none" : out;
}

std::string where_the_run_is(const StationConfig& config) {
  db::RunStore store = db::RunStore::open(config.db_path, db::RunStore::Mode::read_only);
  const auto runs = store.runs("SIM-0001");
  if (runs.empty()) return "starting";
  const auto positions = store.positions(runs[0].id);
  std::size_t calibration = 0;
  std::size_t verification = 0;
  for (const auto& p : positions) (p.phase == db::Phase::calibration ? calibration : verification)++;
  if (verification > 0 || calibration == config.schedule.positions.size()) {
    return fmt::format("verification {}/{}", verification, config.verify.positions.size());
  }
  return fmt::format("calibration {}/{}", calibration, config.schedule.positions.size());
}

/// A stopped run's reason without what differs between runs (ports, paths, pids).
std::string normalised(std::string text) {
  text = std::regex_replace(text, std::regex(R"(127\.0\.0\.1:\d+)"), "127.0.0.1:PORT");
  text = std::regex_replace(text, std::regex(R"(/[^ ]*compass-rig-test-[^ ]*)"), "DIR");
  text = std::regex_replace(text, std::regex(R"(pid \d+)"), "pid N");
  return text;
}

Outcome run_cell(const Fault& fault, Moment moment) {
  Outcome o;
  o.fault = fault.name;
  o.moment = moment;
  o.expect = fault.expect;
  const auto t0 = Clock::now();
  Cell c(fault.configure_sim);
  matrix_config(c.rig.config);
  if (fault.configure) fault.configure(c.rig.config);
  const auto config_path = c.rig.write_config();
  const std::vector<std::string> args{"run", "--config", config_path.string(), "--unit", "SIM-0001", "--db",
                                      c.rig.config.db_path.string(), "--plain"};
  Child first = spawn_rig(args, c.rig.dir.path, "first");
  if (first.pid < 0) {
    o.problems.push_back("cannot start compass-rig");
    return o;
  }
  // The moment: well into the calibration (46 moves), while the table moves, or well into the
  // verification (18 moves after the 46).
  const std::uint64_t commands = moment == Moment::calibration ? 12 : moment == Moment::move ? 24 : 54;
  const bool reached = wait_until(
      [&] {
        if (c.world().commands_taken() < commands) return false;
        return moment != Moment::move || c.world().table_status().moving;
      },
      120s);
  if (!reached) {
    kill_and_reap(first);
    o.problems.push_back("the run never reached the moment: " + last_line(slurp(first.err)));
    return o;
  }
  c.injected_at = Clock::now();
  fault.inject(c);
  o.at = where_the_run_is(c.rig.config);
  if (moment == Moment::move) o.at += ", moving";

  // The first run, with the fault lifted when the row says so.
  const auto deadline = Clock::now() + 150s;
  std::optional<int> code;
  bool lifted = false;
  while (!(code = wait_exit_until(first, std::min(deadline, Clock::now() + 20ms)))) {
    if (Clock::now() >= deadline) break;
    if (!lifted && fault.lift_when && fault.lift_when(c)) {
      fault.lift(c);
      lifted = true;
    }
  }
  if (!code) {
    kill_and_reap(first);
    fault.lift(c);
    o.problems.push_back("hang: still running 150 s after the fault; its log ends: " + last_lines(slurp(first.out), 6));
    return o;
  }
  o.first_exit = *code;
  o.evidence = fault.evidence(c);
  if (o.evidence.empty()) o.problems.push_back("no evidence that the fault reached the run");
  fault.lift(c);
  o.events = fault_events(c.rig.config);

  if (o.first_exit == kExitPass) {
    if (fault.expect == Expect::stops) o.problems.push_back("completed, but the fault outlasts every bound");
    for (auto& p : check_store(c.rig.config, true)) o.problems.push_back(p);
    if (const std::string u = unit_holds_stored_calibration(c); !u.empty()) o.problems.push_back(u);
  } else if (o.first_exit == kExitAborted) {
    o.first_reason = normalised(last_line(slurp(first.err)));
    if (fault.expect == Expect::completes) o.problems.push_back("stopped, but the fault is one the run recovers from");
    if (o.first_reason.find("--resume") == std::string::npos) o.problems.push_back("a stopped run that does not say --resume");
    for (auto& p : check_store(c.rig.config, false)) o.problems.push_back("stopped: " + p);
    if (!wait_until([&] { return !c.world().table_status().moving; }, 30s)) o.problems.push_back("the table still moves");
    // Resumed with the fault lifted.
    std::vector<std::string> resume_args = args;
    resume_args.push_back("--resume");
    Child again = spawn_rig(resume_args, c.rig.dir.path, "resume");
    const auto resume_code = wait_exit_until(again, Clock::now() + 150s);
    if (!resume_code) {
      kill_and_reap(again);
      o.problems.push_back("hang: the resumed run did not end");
    } else {
      o.resumed = true;
      o.resume_exit = *resume_code;
      if (*resume_code != kExitPass) {
        o.problems.push_back(fmt::format("resumed: exit {}: {}", *resume_code, last_line(slurp(again.err))));
      } else {
        for (auto& p : check_store(c.rig.config, true)) o.problems.push_back("resumed: " + p);
        if (const std::string u = unit_holds_stored_calibration(c); !u.empty()) o.problems.push_back(u);
        if (!c.has_event("resume")) o.problems.push_back("resumed without a resume event");
      }
    }
  } else {
    o.problems.push_back(fmt::format("exit {}: {}", o.first_exit, last_line(slurp(first.err))));
  }
  o.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  return o;
}

std::string cell_text(const Outcome& o) {
  std::string r = o.result();
  if (!o.rerun_after.empty()) r += " (rerun)";
  return o.problems.empty() ? r : r + " (FAILED)";
}

std::string matrix_markdown(const std::vector<Fault>& rows, const std::vector<Outcome>& outcomes) {
  std::ostringstream md;
  md << "| fault | expected |";
  for (Moment m : kMoments) md << " " << to_string(m) << " |";
  md << "\n|---|---|";
  for (std::size_t k = 0; k < std::size(kMoments); ++k) md << "---|";
  md << "\n";
  for (std::size_t r = 0; r < rows.size(); ++r) {
    md << "| " << rows[r].name << " | " << to_string(rows[r].expect) << " |";
    for (std::size_t m = 0; m < std::size(kMoments); ++m) md << " " << cell_text(outcomes[r * std::size(kMoments) + m]) << " |";
    md << "\n";
  }
  return md.str();
}

std::string escape_cell(std::string text) {
  std::string out;
  for (char ch : text) {
    if (ch == '|') out += "\\|";
    else out += ch;
  }
  return out;
}

void write_page(const std::filesystem::path& path, const std::vector<Fault>& rows, const std::vector<Outcome>& outcomes,
                double total_s, int jobs) {
  std::ofstream md(path);
  md << "# The fault matrix\n\n"
        "Every fault the simulators inject ([simulator.md](simulator.md#fault-knobs)), at three moments of a\n"
        "run, against the real station: the `compass-rig run` binary as a child process, the simulated rig\n"
        "in the test (`tests/rig/fault_matrix_test.cpp`, 50 times faster than real time, `paper46` with 3\n"
        "samples a position and 18 verification positions). The station's bounds are shortened so that a\n"
        "fault that outlasts them stops the run in seconds: `fault_abort_after_s`, `reconnect_timeout_s` and\n"
        "`reopen_timeout_s` are 4.\n\n"
        "A cell is one of two outcomes, and anything else fails the test (a hang is a run still going 150 s\n"
        "after the fault; a cell that fails among six at a time is run again alone, and fails the test if it\n"
        "fails again: on a loaded machine a recoverable fault can outlast the 4 s bounds; such a cell is\n"
        "marked *rerun*):\n\n"
        "- **completed**: exit 0, PASS, every position exactly once with its samples, one calibration, one\n"
        "  certificate whose hash is the stored samples', the unit holding the stored calibration, no\n"
        "  implausible sample stored;\n"
        "- **stopped, resumed**: exit 4 with a one-line reason that offers `--resume`, the run `interrupted`\n"
        "  with every stored position whole and no certificate, the table at rest; then `run --resume` with\n"
        "  the fault lifted completes the same run as above.\n\n"
        "*Expected* is what the handling documented in [station.md](station.md#faults) leads to: a fault it\n"
        "recovers from must complete without a resume; one that outlasts every bound must stop resumable;\n"
        "*either* where it depends on what the fault hits (an exception 4 on a read is retried, on a command it\n"
        "stops the run). Moments: *calibration* after 12 table commands, *during a move* the first moment\n"
        "the table moves after 24 commands, *verification* after 54 (the 46 calibration moves are done).\n\n"
        "Generated by `scripts/fault-matrix.sh` (the test writes this page when `COMPASS_FAULT_MATRIX_DOC`\n"
        "names it); ctest runs the same test (label `fault-matrix`) and prints the tables.\n\n"
        "What the matrix found when it was first run, both fixed: a table that faults again on every move\n"
        "(a stall for good) was cleared and repeated for ever, the run still going 150 s later (now the third\n"
        "fault of the table's own at one position stops the run resumable); and a run on a line with 20 %\n"
        "garbage recorded nothing of what it dropped (now one `dropped_sentences` event per phase, which the\n"
        "serial rows require as evidence).\n\n"
        "## Outcomes\n\n";
  md << matrix_markdown(rows, outcomes);
  md << "\n" << outcomes.size() << " cells in " << fmt::format("{:.0f}", total_s) << " s (" << jobs
     << " at a time on this project's 2-core machine).\n\n"
        "## Every cell\n\n"
        "*At*: where the run was when the fault came (positions stored). *Events*: what the run recorded\n"
        "beyond a clean run's events. *Evidence*: what the simulator counted of the fault.\n\n"
        "| fault | moment | at | first run | events | evidence | resumed |\n|---|---|---|---|---|---|---|\n";
  for (const Outcome& o : outcomes) {
    std::string first = o.first_exit == 0 ? "exit 0" : fmt::format("exit {}: {}", o.first_exit, o.first_reason);
    md << "| " << o.fault << " | " << to_string(o.moment) << " | " << o.at << " | " << escape_cell(first) << " | "
       << escape_cell(o.events) << " | " << escape_cell(o.evidence) << " | "
       << (o.resumed ? fmt::format("exit {}", o.resume_exit) : "") << " |\n";
  }
  md << "\nThe verification phase of this rig takes about 1.5 s of wall time, less than the table's 2 s\n"
        "heartbeat watchdog: a heartbeat loss there outlasts the run, which ends before the table trips.\n";
  md << "\n## How each fault is injected\n\n| fault | knob |\n|---|---|\n";
  for (const Fault& f : rows) md << "| " << f.name << " | " << f.how << " |\n";
}

TEST(FaultMatrix, EveryFaultAtEveryMomentCompletesOrStopsResumable) {
  std::vector<Fault> rows = faults();
  if (const char* only = std::getenv("COMPASS_FAULT_MATRIX_ROWS")) {  // e.g. "e-stop" while working on one
    std::erase_if(rows, [&](const Fault& f) { return f.name.find(only) == std::string::npos; });
  }
  std::vector<std::pair<std::size_t, Moment>> cells;
  for (std::size_t r = 0; r < rows.size(); ++r) {
    for (Moment m : kMoments) cells.push_back({r, m});
  }
  int jobs = 6;
  if (const char* j = std::getenv("COMPASS_FAULT_MATRIX_JOBS")) jobs = std::max(1, std::atoi(j));
  std::vector<Outcome> outcomes(cells.size());
  std::atomic<std::size_t> next{0};
  std::mutex print;
  const auto t0 = Clock::now();
  std::vector<std::thread> workers;
  for (int w = 0; w < jobs; ++w) {
    workers.emplace_back([&] {
      for (std::size_t k; (k = next++) < cells.size();) {
        outcomes[k] = run_cell(rows[cells[k].first], cells[k].second);
        std::lock_guard lock(print);
        const Outcome& o = outcomes[k];
        std::cout << fmt::format("[{:2}/{}] {} / {}: {} ({:.1f} s){}\n", k + 1, cells.size(), o.fault,
                                 to_string(o.moment), o.result(), o.seconds,
                                 o.problems.empty() ? "" : " -- " + o.problems.front())
                  << std::flush;
      }
    });
  }
  for (auto& w : workers) w.join();
  // A cell that failed among six at a time is run again alone: on a loaded machine a recoverable
  // fault can outlast the matrix's 4 s bounds, and two cells can meet on a reused pty name. A
  // defect fails both times; the rerun is said in the output and on the page.
  for (std::size_t k = 0; k < cells.size(); ++k) {
    if (outcomes[k].problems.empty()) continue;
    const std::string first_problem = outcomes[k].problems.front();
    outcomes[k] = run_cell(rows[cells[k].first], cells[k].second);
    outcomes[k].rerun_after = first_problem;
    const Outcome& o = outcomes[k];
    std::cout << fmt::format("[{:2}/{}] {} / {}: run again alone after \"{}\": {} ({:.1f} s){}\n", k + 1, cells.size(),
                             o.fault, to_string(o.moment), first_problem, o.result(), o.seconds,
                             o.problems.empty() ? "" : " -- " + o.problems.front())
              << std::flush;
  }
  const double total_s = std::chrono::duration<double>(Clock::now() - t0).count();

  std::cout << "\n" << matrix_markdown(rows, outcomes) << "\n"
            << outcomes.size() << " cells in " << fmt::format("{:.0f}", total_s) << " s, " << jobs << " at a time\n";
  for (const Outcome& o : outcomes) {
    for (const std::string& p : o.problems) ADD_FAILURE() << o.fault << " / " << to_string(o.moment) << ": " << p;
  }
  if (const char* doc = std::getenv("COMPASS_FAULT_MATRIX_DOC")) write_page(doc, rows, outcomes, total_s, jobs);
}

}  // namespace
}  // namespace compass::rig::test
