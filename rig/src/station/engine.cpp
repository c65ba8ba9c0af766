// The sequence of one unit's run and how it ends (engine.hpp).
#include "compass/rig/station/engine.hpp"

#include <filesystem>
#include <stdexcept>

#include <boost/asio/dispatch.hpp>
#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "calibration_io.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/rig/station/certification.hpp"
#include "compass/rig/station/heartbeat.hpp"
#include "compass/rig/station/latency_estimate.hpp"
#include "compass/rig/station/position_runner.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station/run_summary.hpp"
#include "compass/rig/station/sweep_runner.hpp"
#include "compass/rig/station/table_link.hpp"
#include "compass/rig/station/unit_link.hpp"
#include "records.hpp"
#include "report.hpp"

namespace compass::rig {

namespace asio = boost::asio;

/// Everything one run holds, from connecting to closing the devices.
struct StationEngine::UnitRun {
  UnitRun(StationEngine& e, const UnitRequest& r)
      : request(r),
        stop(e.stop_.token()),
        log(e.observer_, e.recorder_),
        table(e.executor_, e.config_, stop, log),
        heartbeat(e.executor_, e.config_, stop, log),
        unit(e.executor_, e.config_, r.unit_serial, stop, log),
        ledger(e.config_, e.recorder_, log),
        runner(e.config_, table, unit, e.recorder_, ledger, log, stop),
        sweep(e.executor_, e.config_, table, unit, e.recorder_, ledger, log, stop) {}

  const UnitRequest& request;
  StopToken stop;
  RunLog log;
  TableLink table;
  Heartbeat heartbeat;
  UnitLink unit;
  RunLedger ledger;
  PositionRunner runner;
  SweepRunner sweep;
  std::optional<db::Calibration> calibration;
  RunResult result;
  SteadyClock::time_point started = SteadyClock::now();
};

StationEngine::StationEngine(asio::any_io_executor executor, const StationConfig& config, db::RunStore& store,
                             db::RecordWriter& writer, RunObserver& observer, StationKey key)
    : executor_(executor),
      config_(config),
      store_(store),
      observer_(observer),
      key_(std::move(key)),
      recorder_(executor, store, writer) {
  if (!config_.signing_key.empty() && !key_)
    throw std::invalid_argument(fmt::format("{}: [station] signing_key {} is configured but was not loaded",
                                            config_.source_name, config_.signing_key.string()));
}

StationEngine::~StationEngine() = default;

void StationEngine::request_stop(StopRequest request) {
  asio::dispatch(executor_, [this, request] { stop_.request_stop(request); });
}

std::string StationEngine::db_display_path() const {
  std::error_code ec;
  const auto absolute = std::filesystem::absolute(store_.path(), ec);
  return ec ? store_.path().string() : absolute.string();
}

asio::awaitable<RunResult> StationEngine::run_unit(const UnitRequest& request) {
  recorder_.start_run();
  UnitRun run(*this, request);
  run.result.db_path = store_.path();
  const std::size_t calibration_count =
      config_.schedule.sweep() ? config_.schedule.sweep_pitches_deg.size() : config_.schedule.positions.size();
  run.log.set_total(static_cast<int>(calibration_count + config_.verify.positions.size()));
  run.log.set_remaining(static_cast<int>(calibration_count + config_.verify.positions.size()));
  std::exception_ptr failure;
  try {
    run.log.progress("connecting");
    co_await run.table.connect_table();
    co_await run.heartbeat.connect();
    co_await run.table.connect_encoder();
    co_await run.unit.connect();
    run.heartbeat.start();
    co_await run.ledger.begin(run.unit.identity(), request);
    run.result.run_id = run.ledger.run_id();
    observer_.run_begun(run.result.run_id);
    if (!key_) {
      run.log.event(db::EventLevel::warning, "unsigned",
                    "no [station] signing_key is configured: the certificate of this run will be unsigned "
                    "(compass-rig keygen makes a station key)");
    }
    co_await run.table.prepare();
    co_await run.unit.start_streaming();
    if (config_.schedule.sweep()) {
      co_await run.sweep.run_calibration();
    } else {
      co_await run.runner.run_phase(db::Phase::calibration, config_.schedule);
    }
    co_await calibrate_and_write(run);
    co_await run.runner.run_phase(db::Phase::verification, config_.verify);
    co_await certify_and_finish(run);
  } catch (...) {
    failure = std::current_exception();
  }
  co_await end_run(run, failure);
  stop_ = StopSource{};  // the next run starts without this one's stop
  co_return run.result;
}

asio::awaitable<void> StationEngine::calibrate_and_write(UnitRun& run) {
  co_await recorder_.check();
  run.log.set_phase("calibrate", run.log.phase_done(), 0);
  run.log.progress("fitting");
  struct Fitted {
    std::optional<db::Calibration> calibration;
    std::string event;    ///< a new calibration was fitted and stored
    std::string failure;  ///< why it could not be fitted
    std::string latency;  ///< the sweep's latency estimate (event detail)
    bool latency_estimated = true;
  };
  const db::RunId run_id = run.ledger.run_id();
  const double north_offset_deg = run.ledger.north_offset_deg();
  const std::string& serial = run.request.unit_serial;
  const StationConfig& config = config_;
  Fitted fitted = co_await recorder_.query([&](db::RunStore& store) {
    Fitted f;
    f.calibration = store.run_calibration(run_id);  // a resumed run keeps the one it wrote
    if (f.calibration) return f;
    const auto positions = store.positions(run_id, db::Phase::calibration);
    calib::CalibrationOptions options;
    options.field_magnitude_uT = config.field_magnitude_uT;
    // A table whose roll travel is 0..0 has no roll axis: every roll is 0 (cia-joint uses it).
    options.two_axis_table = config.turntable.travel.no_roll_axis();
    // A sweep: the truths at the latency the rings themselves give, from the prior on.
    std::optional<LatencyEstimate> latency;
    std::vector<calib::Sample> samples;
    if (config.schedule.sweep()) {
      const double prior_ms = config.compass.latency_ms.value_or(0.0);
      latency = estimate_latency(positions, north_offset_deg, prior_ms, options);
      if (latency->status == calib::FitStatus::ok) {
        samples = retimed_samples(positions, north_offset_deg, latency->latency_ms);
        f.latency = fmt::format("sample latency {:.2f} ms (standard error {:.2f} ms, {} rounds from {:g} ms, {} samples)",
                                latency->latency_ms, latency->standard_error_ms, latency->rounds, prior_ms,
                                latency->samples);
      } else {
        f.latency_estimated = false;
        f.latency = fmt::format("sample latency not estimated ({}: {}); the truths at {:g} ms are used",
                                calib::to_string(latency->status), latency->message, prior_ms);
        latency->latency_ms = prior_ms;
        samples = to_calib_samples(positions, north_offset_deg);
      }
    } else {
      samples = to_calib_samples(positions, north_offset_deg);
    }
    const calib::Method method = calib::parse_method(config.method).value_or(calib::Method::automatic);
    const calib::CalibrationOutcome outcome = calib::calibrate(samples, method, options);
    if (outcome.status != calib::FitStatus::ok) {
      f.failure = fmt::format("calibration ({}) failed: {}: {}", config.method, calib::to_string(outcome.status),
                              outcome.message);
      return f;
    }
    const calib::Calibration& cal = outcome.calibration;
    db::Calibration d = to_db(cal, outcome.status, run_id, serial, db::Source::run);
    if (latency) {  // stored with the calibration: its truths rest on it
      const nlohmann::json entry = {{"latency_ms", latency->latency_ms},
                                    {"standard_error_ms", latency->standard_error_ms},
                                    {"estimated", latency->status == calib::FitStatus::ok},
                                    {"rounds", latency->rounds}};
      nlohmann::json quality = nlohmann::json::parse(d.quality_json);
      quality["sample_latency"] = entry;
      d.quality_json = quality.dump();
      nlohmann::json doc = nlohmann::json::parse(d.calibration_json);
      doc["quality"]["sample_latency"] = entry;
      d.calibration_json = doc.dump(2, ' ', false, nlohmann::json::error_handler_t::replace);
    }
    d.id = store.store_calibration(d);
    f.calibration = d;
    f.event = fmt::format("method {}: {} samples used, {} rejected, field {:.2f} uT, dip {:.2f} deg", d.method,
                          cal.quality.samples_used, cal.quality.samples_rejected, cal.quality.field_magnitude_mean_uT,
                          cal.quality.dip_mean_deg);
    return f;
  });
  if (!fitted.failure.empty()) throw FitFailed(fitted.failure);
  if (!fitted.latency.empty()) {
    run.log.event(fitted.latency_estimated ? db::EventLevel::info : db::EventLevel::warning, "sample_latency",
                  fitted.latency);
  }
  if (!fitted.event.empty()) run.log.event(db::EventLevel::info, "calibration", fitted.event);
  run.calibration = fitted.calibration;
  run.runner.set_calibration(from_db(*run.calibration));

  run.log.progress("writing the calibration into the unit");
  const db::Calibration& c = *run.calibration;
  const drivers::UnitCalibration wanted{c.mag_matrix, c.mag_offset_uT, c.accel_matrix, c.accel_offset_mps2};
  co_await run.unit.write_calibration(wanted);
  run.log.event(db::EventLevel::info, "calibration_write", "coefficients written into the unit and verified by read-back");
}

asio::awaitable<void> StationEngine::certify_and_finish(UnitRun& run) {
  co_await recorder_.check();
  run.log.set_phase("certify", run.log.phase_done(), run.log.phase_count());
  struct Certified {
    std::size_t positions = 0;
    CertificationResult result;
    db::Certificate stored;
  };
  const db::RunId run_id = run.ledger.run_id();
  const double north_offset_deg = run.ledger.north_offset_deg();
  const double limit_deg = run.ledger.limit_deg();
  const db::Calibration& calibration = *run.calibration;
  const drivers::UnitIdentity& identity = run.unit.identity();
  const db::SigningKey* key = key_.get();
  const Certified c = co_await recorder_.query([&](db::RunStore& store) {
    Certified out;
    const auto positions = store.positions(run_id, db::Phase::verification);
    out.positions = positions.size();
    out.result = certify_positions(from_db(calibration), positions, north_offset_deg, limit_deg,
                                   guard_band_deg(config_.guard_band, calibration, limit_deg));
    apply_extra_limits(out.result, config_.limits, calibration);
    if (auto existing = store.run_certificate(run_id)) {  // resumed after it was stored
      out.stored = *existing;
    } else {
      const db::Run row = store.run(run_id).value();
      out.stored = to_db(out.result, run_id, calibration.id, std::string(), db::Source::run);
      sign_certificate(out.stored, row, calibration, identity.model, identity.firmware, store.samples_digests(run_id), key);
      out.stored.id = store.store_certificate(out.stored);
    }
    return out;
  });
  const db::Certificate& d = c.stored;
  const bool passed = d.verdict == db::Verdict::pass;
  const bool marginal = passed && d.guard_band_deg && d.marginal;
  run.log.event(passed && !marginal ? db::EventLevel::info : db::EventLevel::warning, "certificate",
                fmt::format("{}: peak {:.3f} deg, rms {:.3f} deg, limit {:.3f} deg{}{}",
                            marginal ? "MARGINAL" : passed ? "PASS" : "FAIL", d.peak_error_deg, d.rms_error_deg,
                            d.limit_deg,
                            d.guard_band_deg ? fmt::format(", guard band {:.3f} deg", *d.guard_band_deg) : std::string(),
                            // why, when it is not a plain pass (a limit beyond the peak may be the cause)
                            passed && !marginal ? std::string() : "; " + c.result.reason));
  co_await run.ledger.finish(db::RunState::completed, passed ? "pass" : "fail");

  run.result.verdict = d.verdict;
  run.result.marginal = marginal;
  run.result.peak_error_deg = d.peak_error_deg;
  run.result.rms_error_deg = d.rms_error_deg;
  run.result.exit_code = passed ? kExitPass : kExitFail;

  RunSummary s;
  s.unit = run.request.unit_serial;
  s.model = run.unit.identity().model;
  s.firmware = run.unit.identity().firmware;
  s.station = config_.station_id;
  s.run_id = run_id;
  s.verdict = d.verdict;
  s.guard_band_deg = d.guard_band_deg;
  s.marginal = marginal;
  s.limits = db::limit_outcomes(d);
  s.reason = c.result.reason;
  s.peak_error_deg = d.peak_error_deg;
  s.rms_error_deg = d.rms_error_deg;
  s.mean_error_deg = d.mean_error_deg;
  s.limit_deg = d.limit_deg;
  s.unit_heading_peak_error_deg = c.result.unit.peak_abs_deg;
  s.verification_positions = c.positions;
  s.verification_samples = c.result.certificate.errors.count;
  s.calibration_positions = config_.schedule.positions.size();
  s.samples_sha256 = d.samples_sha256;
  s.key_fingerprint = d.signature ? d.key_fingerprint : std::nullopt;
  s.calibration = calibration;
  s.warnings = run.log.warnings();
  s.errors = run.log.errors();
  s.db = db_display_path();
  s.elapsed_s = std::chrono::duration<double>(SteadyClock::now() - run.started).count();
  observer_.summary(s);

  if (!config_.report_dir.empty()) {
    const std::filesystem::path dir = config_.report_dir;
    const std::string stem = fmt::format("{}-run{}", s.unit, run_id);
    const std::string json = summary_json(s).dump(2) + "\n";
    const std::string& db_name = s.db;
    // After the query's flush: the certificate's event belongs in the report.
    (void)co_await recorder_.query([&](db::RunStore& store) {
      try {
        std::filesystem::create_directories(dir);
        write_file_atomically(dir / (stem + ".json"), json);
        write_file_atomically(dir / (stem + ".html"), unit_report_html(store, s.unit, run_id, db_name));
      } catch (const std::exception& e) {
        throw std::runtime_error(fmt::format("run {} is complete ({}), but its report could not be written into {}: {}",
                                             run_id, passed ? "PASS" : "FAIL", dir.string(), e.what()));
      }
    });
  }
}

asio::awaitable<void> StationEngine::end_run(UnitRun& run, std::exception_ptr failure) {
  RunResult& result = run.result;
  int code = result.exit_code;
  std::string message;
  bool table_stopped = true;  ///< at rest: never commanded, settled at the last position, or stopped
  if (failure) {
    const RunEnd end = classify(failure);
    code = end.exit_code;
    message = end.message;
    // Leave the table stopped and the run resumable (or failed when the unit cannot be fitted).
    if (run.table.connected() && run.table.commanded()) table_stopped = !(co_await run.table.stop());
    try {
      co_await recorder_.drain();  // the events that led here go first
      co_await run.ledger.end_unfinished(end.resumable, message);
      const bool interrupted = end.interrupted_by.has_value();
      if (!end.recorded) {
        run.log.event(interrupted ? db::EventLevel::warning : db::EventLevel::error,
                      interrupted ? "interrupted" : "run_error", message);
      }
      co_await recorder_.check();
    } catch (const std::exception& e) {
      message += fmt::format(" (and recording it failed: {})", e.what());
    }
    result.message = message;
    if (run.ledger.run_id() != 0 && end.resumable && !run.ledger.completed()) {
      result.resumable = run.request.can_resume;
      result.message += run.request.can_resume
                            ? fmt::format("; run {} can be continued with --resume", run.ledger.run_id())
                            : fmt::format("; run {} stays interrupted in {} (the next run of the unit starts anew)",
                                          run.ledger.run_id(), db_display_path());
    }
    if (!end.resumable) {
      RunSummary s;
      s.certified = false;
      s.unit = run.request.unit_serial;
      s.run_id = run.ledger.run_id();
      s.verdict = db::Verdict::fail;
      s.reason = message;
      s.db = db_display_path();
      observer_.summary(s);
      result.verdict = db::Verdict::fail;
    }
  }
  // A clean end with the table stopped disarms its watchdog (register 0): the next run does not
  // find fault 5 latched. A table that could not be stopped keeps it armed and stops itself.
  const bool disarm = table_stopped && run.heartbeat.started();
  if (const std::error_code ec = co_await run.heartbeat.stop(disarm)) {
    run.log.event(db::EventLevel::warning, "heartbeat",
                  fmt::format("disarming the heartbeat failed: {}; the table will latch fault 5", ec.message()));
  }
  run.log.flush();
  co_await recorder_.drain();
  const std::string record_failure = recorder_.failure();
  if (!record_failure.empty() && !failure) {  // the run passed, but its log is incomplete
    code = kExitError;
    result.message = record_failure;
  }
  result.exit_code = code;
  // Close the devices while the executor still runs their completions.
  run.unit.close();
  run.table.close();
  run.heartbeat.close();
}

}  // namespace compass::rig
