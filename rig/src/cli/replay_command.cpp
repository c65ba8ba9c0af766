// `compass-rig replay`: recomputes calibration and certificate from recorded samples.
//
// For one unit (--unit) or every unit of the store, the latest completed run (or --run ID) is
// read back, fitted with calib::calibrate() (the run's own method, or --method) and certified
// with calib::certify() against the run's recorded north offset and limit. The results are
// stored as new rows with source=replay (the originals are never touched; with --signing-key the
// replayed certificates are signed as a station signs its own), then compared with
// the run's original certificate: a changed verdict, a peak/RMS error delta beyond
// --tolerance-deg, a different method, or samples whose SHA-256 no longer matches the one the
// certificate rests on are printed, one line per run; a summary line ends the output.
// Runs are processed in batches, as a pipeline: a reader thread with its own read-only
// connection reads the next batch while the current one is fitted in parallel (calib is pure
// and thread-safe; one worker per core) and then stored and compared in order, each batch one
// transaction: a crash loses at most the current batch, which a new replay recomputes.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <exception>
#include <filesystem>
#include <iostream>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>
#include <toml++/toml.h>

#include "cli/commands.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/certify.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "compass/drivers/turntable.hpp"
#include "compass/rig/station/certificate_signing.hpp"
#include "compass/rig/station/certification.hpp"
#include "records.hpp"

namespace compass::rig::cli {

namespace {

struct ReplayOptions {
  std::string db;
  std::string unit;
  std::string method;
  std::optional<std::int64_t> run;
  std::int64_t run_id = 0;
  double tolerance_deg = 1e-6;
  int batch = 200;
  std::string signing_key;  ///< signs the replayed certificates; empty: unsigned
};

/// Settings of the recorded run that the fit depends on, from its stored configuration text.
struct RunSettings {
  std::string method = "automatic";
  std::optional<double> field_magnitude_uT;
  bool two_axis_table = false;  ///< the fit was told the table has no roll axis
  ExtraLimitsConfig limits;     ///< the run's [limits] beyond the peak (its stored text was validated)
};

/// Whether the run's own calibration was fitted with the roll known to be 0. A cia-joint fit
/// records `cia_joint_roll_known` exactly when it was told of a two-axis table, so its quality
/// decides, and runs fitted before that existed replay as they were fitted. Without a cia-joint
/// fit to go by (e.g. the run used `reference`), the stored travel decides: roll 0..0 is a table
/// without a roll axis.
bool fitted_with_two_axis_table(const std::optional<toml::table>& config, const std::string& quality_json) {
  const nlohmann::json q = nlohmann::json::parse(quality_json, nullptr, false);
  if (q.is_object()) {
    if (q.contains("cia_joint_roll_known")) return true;
    if (q.contains("cia_joint_iterations")) return false;
  }
  if (!config) return false;  // nothing recorded says so
  drivers::Travel travel;
  travel.roll_min_deg = (*config)["turntable"]["roll_min_deg"].value_or(travel.roll_min_deg);
  travel.roll_max_deg = (*config)["turntable"]["roll_max_deg"].value_or(travel.roll_max_deg);
  return travel.no_roll_axis();
}

RunSettings settings_of(const db::Run& run, const std::string& original_quality_json) {
  RunSettings s;
  if (!run.method.empty()) s.method = run.method;
  std::optional<toml::table> config;
  try {
    config = toml::parse(run.config_text);
    if (auto m = (*config)["calibration"]["method"].value<std::string>()) s.method = *m;
    if (auto f = (*config)["site"]["field_magnitude_uT"].value<double>()) s.field_magnitude_uT = *f;
    const auto& l = (*config)["limits"];
    s.limits.max_rms_error_deg = l["max_rms_error_deg"].value<double>();
    s.limits.max_sample_error_deg = l["max_sample_error_deg"].value<double>();
    s.limits.max_field_residual_uT = l["max_field_residual_uT"].value<double>();
    s.limits.max_dip_spread_deg = l["max_dip_spread_deg"].value<double>();
    s.limits.max_hard_iron_uT = l["max_hard_iron_uT"].value<double>();
  } catch (const toml::parse_error&) {
    // A run without parseable configuration text replays with the defaults.
    config.reset();
  }
  s.two_axis_table = fitted_with_two_axis_table(config, original_quality_json);
  if (s.method == "auto") s.method = "automatic";
  return s;
}

/// The run's original certificate (source=run), if any.
std::optional<db::Certificate> original_certificate(const db::RunStore& store, db::RunId run) {
  return store.run_certificate(run);
}

struct Tally {
  int runs = 0;
  int units_without_run = 0;
  int failed = 0;
  int verdict_changes = 0;
  int error_changes = 0;
  int hash_mismatches = 0;
  int without_original = 0;
};

/// One run's replay: inputs read from the store, results computed without touching it.
struct Job {
  db::Run run;
  std::vector<db::Position> positions;
  std::string original_quality_json = "{}";  ///< the run's own calibration's quality, if any
  std::string method_name;
  ExtraLimitsConfig limits;  ///< the run's limits beyond the peak, judged again on the replay
  calib::CalibrationOutcome outcome;
  calib::Certificate cert;
  db::SamplesDigests samples;
  std::string error;  ///< why nothing could be computed
};

/// The pure part (calib and SHA-256 only), safe to run on worker threads.
void compute(Job& job, const ReplayOptions& o) {
  const db::Run& run = job.run;
  const RunSettings settings = settings_of(run, job.original_quality_json);
  job.method_name = o.method.empty() ? settings.method : o.method;
  job.limits = settings.limits;
  const auto method = calib::parse_method(job.method_name);
  if (!method) {
    job.error = fmt::format("unknown calibration method '{}' recorded with the run", job.method_name);
    return;
  }
  calib::CalibrationOptions options;
  options.field_magnitude_uT = settings.field_magnitude_uT;
  options.two_axis_table = settings.two_axis_table;  // as the station fitted it
  const auto cal_samples = to_calib_samples(job.positions, run.north_offset_deg, db::Phase::calibration);
  job.outcome = calib::calibrate(cal_samples, *method, options);
  if (job.outcome.status != calib::FitStatus::ok) {
    job.error = fmt::format("calibration ({}) failed: {}: {}", job.method_name,
                            calib::to_string(job.outcome.status), job.outcome.message);
    return;
  }
  const auto ver_samples = to_calib_samples(job.positions, run.north_offset_deg, db::Phase::verification);
  // Truth headings already carry the north offset.
  job.cert = calib::certify(job.outcome.calibration, ver_samples, 0.0, run.max_heading_error_deg);
  job.samples = db::RunStore::samples_digests(job.positions);
}

/// Runs compute() over the jobs on up to `threads` threads.
void compute_all(std::vector<Job>& jobs, const ReplayOptions& o, unsigned threads) {
  std::atomic<std::size_t> next{0};
  auto worker = [&] {
    for (std::size_t k = next++; k < jobs.size(); k = next++) {
      try {
        compute(jobs[k], o);
      } catch (const std::exception& e) {
        jobs[k].error = e.what();
      }
    }
  };
  std::vector<std::thread> pool;
  for (unsigned t = 1; t < threads; ++t) pool.emplace_back(worker);
  worker();
  for (auto& t : pool) t.join();
}

/// Reads the jobs of `runs` batch by batch on a thread of its own, through a second read-only
/// connection, staying at most two batches ahead of the consumer.
class BatchReader {
 public:
  BatchReader(const db::RunStore& store, const std::vector<db::Run>& runs, std::size_t batch)
      : reader_(store.open_reader()), runs_(runs), batch_(batch), thread_([this] { read_all(); }) {}
  ~BatchReader() {
    {
      std::lock_guard lock(mutex_);
      stop_ = true;
    }
    changed_.notify_all();
    thread_.join();
  }
  BatchReader(const BatchReader&) = delete;
  BatchReader& operator=(const BatchReader&) = delete;

  /// The next batch in order; empty once every run was handed out. Rethrows a read error.
  std::vector<Job> next() {
    std::unique_lock lock(mutex_);
    changed_.wait(lock, [&] { return !ready_.empty() || done_ || error_; });
    if (!ready_.empty()) {
      std::vector<Job> jobs = std::move(ready_.front());
      ready_.pop_front();
      changed_.notify_all();
      return jobs;
    }
    if (error_) std::rethrow_exception(error_);
    return {};
  }

 private:
  void read_all() {
    try {
      for (std::size_t start = 0; start < runs_.size(); start += batch_) {
        std::vector<Job> jobs(std::min(runs_.size(), start + batch_) - start);
        for (std::size_t k = 0; k < jobs.size(); ++k) {
          jobs[k].run = runs_[start + k];
          jobs[k].positions = reader_.positions(jobs[k].run.id);
          if (auto c = reader_.run_calibration(jobs[k].run.id)) jobs[k].original_quality_json = c->quality_json;
        }
        std::unique_lock lock(mutex_);
        changed_.wait(lock, [&] { return ready_.size() < 2 || stop_; });
        if (stop_) return;
        ready_.push_back(std::move(jobs));
        changed_.notify_all();
      }
    } catch (...) {
      std::lock_guard lock(mutex_);
      error_ = std::current_exception();
    }
    {
      std::lock_guard lock(mutex_);
      done_ = true;
    }
    changed_.notify_all();
  }

  db::RunStore reader_;
  const std::vector<db::Run>& runs_;
  const std::size_t batch_;
  std::mutex mutex_;
  std::condition_variable changed_;
  std::deque<std::vector<Job>> ready_;
  bool done_ = false;
  bool stop_ = false;
  std::exception_ptr error_;
  std::thread thread_;  ///< last: starts once everything above exists
};

/// The writing part: stores the replayed rows and prints what differs from the original.
void store_and_compare(db::RunStore& store, const Job& job, const ReplayOptions& o, const db::SigningKey* key,
                       Tally& tally) {
  const db::Run& run = job.run;
  const std::string& method_name = job.method_name;
  ++tally.runs;
  if (!job.error.empty()) {
    ++tally.failed;
    std::cout << terminal_safe(fmt::format("{} run {}: {}", run.unit_serial, run.id, job.error)) << '\n';
    store.record_event({0, run.id, 0, db::EventLevel::error, "replay", job.error});
    return;
  }
  const auto& outcome = job.outcome;
  const calib::Calibration& cal = outcome.calibration;
  const calib::Certificate& cert = job.cert;

  db::Calibration d = to_db(cal, outcome.status, run.id, run.unit_serial, db::Source::replay);
  d.id = store.store_calibration(d);

  const auto original = original_certificate(store, run.id);
  db::Certificate c;
  c.run_id = run.id;
  c.calibration_id = d.id;
  // The run's limits beyond the peak judge the replay as they judged the run.
  CertificationResult judged;
  judged.pass = cert.pass;
  judged.reason = cert.reason;
  judged.certificate = cert;
  apply_extra_limits(judged, job.limits, d);
  c.verdict = judged.verdict();
  c.limit_deg = run.max_heading_error_deg;
  c.peak_error_deg = cert.errors.peak_abs_deg;
  c.rms_error_deg = cert.errors.rms_deg;
  c.mean_error_deg = cert.errors.mean_deg;
  nlohmann::json detail{{"reason", judged.reason},
                        {"method_requested", method_name},
                        {"positions", cert.errors.per_position.size()},
                        {"samples", cert.errors.count},
                        {"excluded_samples", cert.errors.excluded},
                        {"sample_peak_abs_deg", cert.errors.sample_peak_abs_deg},
                        {"sample_rms_deg", cert.errors.sample_rms_deg},
                        {"north_offset_deg", run.north_offset_deg},
                        {"replay_of_certificate", original ? nlohmann::json(original->id) : nlohmann::json(nullptr)}};
  if (!judged.limits.empty()) detail["limits"] = judged.detail()["limits"];
  c.detail_json = detail.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  c.source = db::Source::replay;
  const db::Unit unit = store.unit(run.unit_serial).value_or(db::Unit{run.unit_serial, "", "", 0, 0});
  sign_certificate(c, run, d, unit.model, unit.firmware, job.samples, key);
  store.store_certificate(c);

  auto upper = [](db::Verdict v) { return v == db::Verdict::pass ? "PASS" : "FAIL"; };
  std::vector<std::string> diffs;
  if (!original) {
    ++tally.without_original;
    diffs.push_back(fmt::format("no original certificate; replay {} peak {:.4f} deg", upper(c.verdict), c.peak_error_deg));
  } else {
    if (original->samples_sha256 != c.samples_sha256) {
      ++tally.hash_mismatches;
      diffs.push_back(fmt::format("SAMPLES CHANGED since certification (sha256 {} -> {})",
                                  original->samples_sha256.substr(0, 16), c.samples_sha256.substr(0, 16)));
    }
    if (original->verdict != c.verdict) {
      ++tally.verdict_changes;
      diffs.push_back(fmt::format("verdict {} -> {}", upper(original->verdict), upper(c.verdict)));
    }
    const double dpeak = c.peak_error_deg - original->peak_error_deg;
    const double drms = c.rms_error_deg - original->rms_error_deg;
    if (std::abs(dpeak) > o.tolerance_deg || std::abs(drms) > o.tolerance_deg) {
      ++tally.error_changes;
      diffs.push_back(fmt::format("peak {:.4f} -> {:.4f} deg ({:+.4f}), rms {:.4f} -> {:.4f} deg ({:+.4f})",
                                  original->peak_error_deg, c.peak_error_deg, dpeak, original->rms_error_deg,
                                  c.rms_error_deg, drms));
    }
    if (const auto oc = store.calibration(original->calibration_id); oc && oc->method != d.method)
      diffs.push_back(fmt::format("method {} -> {}", oc->method, d.method));
  }
  if (!diffs.empty()) {
    std::string line = fmt::format("{} run {}:", run.unit_serial, run.id);
    for (std::size_t k = 0; k < diffs.size(); ++k) line += (k ? "; " : " ") + diffs[k];
    std::cout << terminal_safe(line) << '\n';  // serials and method names are stored text
  }
}

void run_replay(const ReplayOptions& o, int& exit_code) {
  if (!o.method.empty() && !calib::parse_method(o.method))
    throw UsageError(fmt::format("unknown calibration method '{}' (ellipsoid, cia-linear, cia, cia-joint, reference)", o.method));
  if (o.run && o.unit.empty()) throw UsageError("--run needs --unit");
  db::SigningKey const* key = nullptr;
  std::optional<db::SigningKey> loaded;
  if (!o.signing_key.empty()) {
    try {
      loaded = db::SigningKey::load(o.signing_key);
    } catch (const db::KeyError& e) {
      throw UsageError(fmt::format("--signing-key: {}", e.what()));
    }
    key = &*loaded;
  }
  // replay adds rows to a store that `run` recorded; it never creates one (a mistyped path
  // would otherwise become a new, empty store and "replay" nothing successfully).
  std::error_code ec;
  const auto status = std::filesystem::status(o.db, ec);
  if (!std::filesystem::exists(status)) throw UsageError(fmt::format("{}: no such run store", o.db));
  if (std::filesystem::is_regular_file(status) && std::filesystem::file_size(o.db, ec) == 0)
    throw UsageError(fmt::format("{}: an empty file, not a run store", o.db));
  auto store = db::RunStore::open(o.db);
  std::vector<db::Run> runs;
  if (!o.unit.empty()) {
    if (!store.unit(o.unit)) throw UsageError(fmt::format("unit '{}' is not in {}", o.unit, o.db));
    std::optional<db::Run> run;
    if (o.run) {
      run = store.run(*o.run);
      if (!run || run->unit_serial != o.unit)
        throw UsageError(fmt::format("run {} of unit '{}' is not in {}", *o.run, o.unit, o.db));
    } else {
      run = store.latest_run(o.unit, db::RunState::completed);
      if (!run) throw UsageError(fmt::format("unit '{}' has no completed run in {}", o.unit, o.db));
    }
    runs.push_back(*run);
  } else {
    // runs() is oldest first: the last completed run seen per unit is its latest.
    std::vector<db::Run> latest;
    std::unordered_map<std::string, std::size_t> slot;
    for (auto& r : store.runs()) {
      if (r.state != db::RunState::completed) continue;
      const auto [it, inserted] = slot.emplace(r.unit_serial, latest.size());
      if (inserted) {
        latest.push_back(std::move(r));
      } else {
        latest[it->second] = std::move(r);
      }
    }
    runs = std::move(latest);
  }
  const unsigned threads = std::clamp(std::thread::hardware_concurrency(), 1u, 8u);
  Tally tally;
  tally.units_without_run = o.unit.empty() ? static_cast<int>(store.units().size() - runs.size()) : 0;
  BatchReader reader(store, runs, static_cast<std::size_t>(std::max(1, o.batch)));
  for (std::vector<Job> jobs = reader.next(); !jobs.empty(); jobs = reader.next()) {
    compute_all(jobs, o, threads);
    db::Transaction tx(store);
    for (const auto& job : jobs) store_and_compare(store, job, o, key, tally);
    tx.commit();
  }
  std::cout << fmt::format(
      "replayed {} run(s): {} verdict change(s), {} error change(s) beyond {:g} deg, {} sample hash mismatch(es), "
      "{} without original certificate, {} failed fit(s); {} unit(s) without a completed run\n",
      tally.runs, tally.verdict_changes, tally.error_changes, o.tolerance_deg, tally.hash_mismatches,
      tally.without_original, tally.failed, tally.units_without_run);
  exit_code = tally.failed > 0 || tally.hash_mismatches > 0 ? 1 : 0;
  finish_stdout();
  if (exit_code != 0) std::cerr << "compass-rig: replay found failed fits or changed samples (see above)\n";
}

}  // namespace

void add_replay_command(CLI::App& app, int& exit_code) {
  auto opts = std::make_shared<ReplayOptions>();
  auto* sub = app.add_subcommand(
      "replay", "Recompute calibration and certificate from recorded samples; store them (source=replay) and show differences");
  sub->add_option("--db", opts->db, "Run store (SQLite file)")->required();
  sub->add_option("--unit", opts->unit, "Serial number of one unit (default: every unit)");
  auto* run_opt = sub->add_option("--run", opts->run_id, "Run id of that unit (default: its latest completed run)");
  sub->add_option("--method", opts->method, "Calibration method (default: the run's own): ellipsoid, cia-linear, cia, cia-joint, reference");
  sub->add_option("--tolerance-deg", opts->tolerance_deg, "Report peak/rms error changes larger than this")
      ->check(at_least(0.0));
  sub->add_option("--signing-key", opts->signing_key,
                  "private key (compass-rig keygen) to sign the replayed certificates with (default: unsigned)");
  sub->add_option("--batch", opts->batch, "Runs fitted together and stored in one transaction (default 200)")
      ->check(at_least(1.0));
  sub->callback([opts, run_opt, &exit_code] {
    if (run_opt->count() > 0) opts->run = opts->run_id;
    run_replay(*opts, exit_code);
  });
}

}  // namespace compass::rig::cli
