// `compass-rig verify (--db FILE | --pg CONNINFO) [--trust KEY.pub ...] [--unit SERIAL]`: checks
// every stored certificate against the raw samples it rests on, the rows it states and, given
// trusted station keys, its Ed25519 signature (docs/certificates.md). Both kinds of store go
// through one per-certificate check, check_certificate() (certificate_check.hpp), so a station
// store and the line-wide store (--pg, docs/line-store.md) give the same statuses and exit codes.
// Station store: SQLite's integrity check and the hashing of each run's samples (the three
// digests of docs/database.md, once per run) run in parallel, each on a read-only connection of
// its own; a failed integrity check is reported alone. Line store: its check is that every
// copied run holds the positions and samples sync copied with it (INCOMPLETE lines); the samples
// are hashed from PostgreSQL. Then one line per certificate in run order, then a count. Neither
// store is modified.
#include <algorithm>
#include <atomic>
#include <exception>
#include <iostream>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>

#include "certificate_check.hpp"
#include "cli/commands.hpp"
#include "compass/db/pg/line_store.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"

namespace compass::rig::cli {

namespace {

struct VerifyOptions {
  std::string db_path;
  std::string pg;
  std::string unit_serial;
  std::vector<std::string> trust;
};

/// Exit code when a certificate is not OK (or the file is damaged).
constexpr int kExitMismatch = 3;

TrustedKeys load_trusted(const std::vector<std::string>& files) {
  TrustedKeys trusted;
  for (const std::string& f : files) {
    try {
      trusted.keys.push_back(db::PublicKey::load(f));
    } catch (const db::KeyError& e) {
      throw UsageError(fmt::format("--trust {}", e.what()));
    }
  }
  return trusted;
}

/// What verify reads for one run with certificates, from either kind of store.
struct RunWork {
  db::Run run;  ///< as recorded in its station store
  std::vector<db::Certificate> certificates;  ///< oldest first
  std::vector<db::Calibration> calibrations;  ///< those the certificates rest on
  std::optional<db::CertificateId> own;
  db::SamplesDigests now;
  std::string where;  ///< "" for a station store; "  station S (line run N)" for the line store
};

const db::Calibration* find_calibration(const RunWork& w, db::CalibrationId id) {
  for (const db::Calibration& c : w.calibrations)
    if (c.id == id) return &c;
  return nullptr;
}

/// Judges certificates (check_certificate), prints one line each and counts them by status and
/// failure (unsigned ones fail only where signatures are asked for).
struct Tally {
  std::size_t checked = 0, failed = 0;
  std::map<CertificateStatus, std::size_t> counts;

  void add(const RunWork& w, const TrustedKeys& trusted) {
    for (const db::Certificate& certificate : w.certificates) {
      ++checked;
      const CertificateCheck check = check_certificate(w.run, certificate, find_calibration(w, certificate.calibration_id),
                                                       w.own, w.now, trusted);
      ++counts[check.status];
      if (check.status != CertificateStatus::ok && (check.status != CertificateStatus::unsigned_ || trusted.given()))
        ++failed;
      const std::string signer = certificate.signature
                                     ? "key " + certificate.key_fingerprint.value_or("?").substr(0, 16)
                                     : std::string("unsigned");
      std::string limits;  // the limits beyond the peak it was judged on, when any
      for (const db::LimitOutcome& l : db::limit_outcomes(certificate))
        limits += fmt::format("{}{} {}", limits.empty() ? "  limits: " : ", ", l.key,
                              !l.value ? fmt::format("not reported (limit {:.4g}) FAIL", l.limit)
                              : l.pass ? fmt::format("{:.4g} <= {:.4g}", *l.value, l.limit)
                                       : fmt::format("{:.4g} over {:.4g} FAIL", *l.value, l.limit));
      std::cout << terminal_safe(fmt::format("{:<17}  unit {}  run {}{}  certificate {} ({}, {})  {}{}{}",
                                             to_string(check.status), w.run.unit_serial, w.run.id, w.where,
                                             certificate.id, db::grade(certificate),
                                             db::to_string(certificate.source), signer,
                                             check.detail.empty() ? "" : ": " + check.detail, limits))
                << '\n';
    }
  }

  /// "N certificate(s) checked: ...; signatures ..." (`extra` before the semicolon).
  void print_summary(const TrustedKeys& trusted, const std::string& extra) const {
    std::string list;
    for (const auto& [status, n] : counts) list += fmt::format("{}{} {}", list.empty() ? "" : ", ", n, to_string(status));
    std::cout << fmt::format("{} certificate(s) checked{}{}{}; {}\n", checked, list.empty() ? "" : ": ", list, extra,
                             trusted.given()
                                 ? fmt::format("signatures checked against {} trusted key(s)", trusted.keys.size())
                                 : std::string("signatures not checked (no --trust): rows, payloads and samples only"));
  }
};

/// SQLite's integrity check and the samples digests of every run, in parallel: each on a
/// read-only connection of its own (reading is the whole cost, and the cores are otherwise
/// idle). Rethrows the first error.
std::string check_and_hash(const db::RunStore& store, std::vector<RunWork>& work) {
  std::string integrity;
  std::atomic<std::size_t> next{0};
  std::atomic<bool> stop{false};
  std::mutex mutex;
  std::exception_ptr error;
  const auto guarded = [&](auto&& f) {
    try {
      f();
    } catch (...) {
      std::lock_guard lock(mutex);
      if (!error) error = std::current_exception();
      stop = true;
    }
  };
  const auto hash = [&](const db::RunStore& reader) {
    for (std::size_t k = next++; k < work.size() && !stop; k = next++) work[k].now = reader.samples_digests(work[k].run.id);
  };
  const bool has_file = store.path() != ":memory:";
  const unsigned threads = has_file ? std::clamp(std::thread::hardware_concurrency(), 1u, 4u) : 1u;
  std::vector<std::thread> pool;
  if (has_file) pool.emplace_back([&] { guarded([&] { integrity = store.open_reader().integrity_check(); }); });
  for (unsigned t = 1; t < threads; ++t) pool.emplace_back([&] { guarded([&] { hash(store.open_reader()); }); });
  guarded([&] {
    if (!has_file) integrity = store.integrity_check();
    hash(store);
  });
  for (auto& t : pool) t.join();
  if (error) std::rethrow_exception(error);
  return integrity;
}

int verify_store(const VerifyOptions& options) {
  const TrustedKeys trusted = load_trusted(options.trust);
  const db::RunStore store = db::RunStore::open_read_only(options.db_path);

  std::vector<RunWork> work;
  for (db::Run& run : store.runs(options.unit_serial)) {
    auto certificates = store.certificates(run.id);
    if (certificates.empty()) continue;
    const auto own = own_certificate(certificates);
    std::vector<db::Calibration> calibrations;
    for (const db::Certificate& c : certificates)
      if (const auto k = store.calibration(c.calibration_id)) calibrations.push_back(*k);
    work.push_back({std::move(run), std::move(certificates), std::move(calibrations), own, {}, ""});
  }
  const std::string integrity = check_and_hash(store, work);
  if (integrity != "ok") {
    std::cout << fmt::format("{}: integrity check failed: {}\n", options.db_path, integrity);
    return kExitMismatch;
  }

  Tally tally;
  for (const RunWork& w : work) tally.add(w, trusted);
  if (tally.checked == 0 && !options.unit_serial.empty() && !store.unit(options.unit_serial)) {
    throw UsageError(fmt::format("{}: no unit '{}' in this store", options.db_path, options.unit_serial));
  }
  tally.print_summary(trusted, "");
  return tally.failed == 0 ? 0 : kExitMismatch;
}

int verify_line_store(const VerifyOptions& options) {
  const TrustedKeys trusted = load_trusted(options.trust);
  const auto line = db::pg::LineStore::connect(options.pg, db::pg::LineStore::Mode::read_only);
  const auto incomplete = line.incomplete_runs();
  for (const auto& r : incomplete)
    std::cout << fmt::format("INCOMPLETE  line run {} (store {} run {}): {} of {} positions, {} of {} samples{}\n",
                             r.line_run_id, r.store_id, r.run_id, r.positions_found, r.positions_expected,
                             r.samples_found, r.samples_expected,
                             r.encoder_readings_expected == r.encoder_readings_found
                                 ? std::string()
                                 : fmt::format(", {} of {} encoder readings", r.encoder_readings_found,
                                               r.encoder_readings_expected));
  Tally tally;
  for (auto& run : line.certified_runs(options.unit_serial)) {
    RunWork w{std::move(run.run), std::move(run.certificates), std::move(run.calibrations), {}, {},
              fmt::format("  station {} (line run {})", run.station_id, run.line_run_id)};
    w.own = own_certificate(w.certificates);
    w.now = line.samples_digests(run.line_run_id);
    tally.add(w, trusted);
  }
  if (tally.checked == 0 && !options.unit_serial.empty() && !line.unit_run(options.unit_serial))
    throw UsageError(fmt::format("{}: no unit '{}' in the line store", line.name(), options.unit_serial));
  tally.print_summary(trusted, incomplete.empty() ? "" : fmt::format(", {} incomplete run(s)", incomplete.size()));
  return tally.failed == 0 && incomplete.empty() ? 0 : kExitMismatch;
}

}  // namespace

void add_verify_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<VerifyOptions>();
  auto* sub = app.add_subcommand(
      "verify", "Check every stored certificate: its samples' SHA-256, its rows against its payload, its signature");
  auto* db = sub->add_option("--db", options->db_path, "run store (SQLite file)");
  sub->add_option("--pg", options->pg, "the line-wide PostgreSQL store (connection string or URI) instead of --db")
      ->excludes(db);
  sub->add_option("--trust", options->trust, "trusted station public key(s) (PEM, compass-rig keygen's NAME.pub)");
  sub->add_option("--unit", options->unit_serial, "only this unit's certificates");
  sub->footer(
      "One line per certificate: OK, UNSIGNED, UNTRUSTED KEY, SIGNATURE INVALID, SAMPLES CHANGED or DUPLICATE;\n"
      "with --pg, one INCOMPLETE line per copied run that lacks rows.\n"
      "Exit codes: 0 every certificate OK (without --trust, UNSIGNED ones too), 3 otherwise, a damaged file or an "
      "incomplete run, 1 bad input.");
  sub->callback([options, &exit_code] {
    if (options->db_path.empty() == options->pg.empty()) throw UsageError("give the store: --db FILE or --pg CONNINFO");
    exit_code = options->pg.empty() ? verify_store(*options) : verify_line_store(*options);
    finish_stdout();
  });
}

}  // namespace compass::rig::cli
