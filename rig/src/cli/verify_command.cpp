// `compass-rig verify (--db FILE | --pg CONNINFO) [--unit SERIAL]`: checks every stored
// certificate against the raw samples it rests on. For each certificate the SHA-256 of its
// run's samples is computed again (db/ owns the canonical serialization, docs/database.md) and
// compared with the hash recorded when the certificate was issued. A station store's own
// integrity check runs first; the line store's (--pg) check is that every copied run holds the
// positions and samples sync copied with it. Both kinds of store go through one per-certificate
// check (check_certificate). The store is opened read-only and never modified.
#include <iostream>
#include <memory>
#include <string>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/db/pg/line_store.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig::cli {

namespace {

struct VerifyOptions {
  std::string db_path;
  std::string pg;
  std::string unit_serial;
};

/// Exit code when at least one certificate no longer matches its samples (or the file is damaged).
constexpr int kExitMismatch = 3;

/// Which run a certificate belongs to, as the output names it.
struct RunLabel {
  std::string unit_serial;
  db::RunId run_id = 0;
  std::string where;  ///< "" for a station store; " station S (line run N)" for the line store
};

/// The outcome of checking one certificate.
struct CertificateCheck {
  bool ok = false;
  std::string line;  ///< what verify prints for it
};

/// The one check of a certificate, whichever store it was read from: the samples it rests on
/// must hash to what it recorded.
CertificateCheck check_certificate(const RunLabel& run, const db::Certificate& certificate,
                                   const std::string& samples_sha256_now) {
  CertificateCheck c;
  c.ok = certificate.samples_sha256 == samples_sha256_now;
  c.line = fmt::format("{}  unit {}  run {}{}  certificate {} ({}, {})  sha256 {}", c.ok ? "OK      " : "MISMATCH",
                       terminal_safe(run.unit_serial), run.run_id, run.where, certificate.id,
                       db::to_string(certificate.verdict), db::to_string(certificate.source),
                       c.ok ? samples_sha256_now.substr(0, 16) + "..."
                            : "recorded " + certificate.samples_sha256.substr(0, 16) + "... now " +
                                  samples_sha256_now.substr(0, 16) + "...");
  return c;
}

struct Tally {
  std::size_t checked = 0, mismatched = 0;
  void add(const CertificateCheck& c) {
    ++checked;
    if (!c.ok) ++mismatched;
    std::cout << c.line << '\n';
  }
};

int verify_store(const VerifyOptions& options) {
  const db::RunStore store = db::RunStore::open_read_only(options.db_path);

  const std::string integrity = store.integrity_check();
  if (integrity != "ok") {
    std::cout << fmt::format("{}: integrity check failed: {}\n", options.db_path, integrity);
    return kExitMismatch;
  }

  Tally tally;
  for (const db::Run& run : store.runs(options.unit_serial)) {
    const auto certificates = store.certificates(run.id);
    if (certificates.empty()) continue;
    const std::string actual = store.samples_sha256(run.id);
    for (const db::Certificate& certificate : certificates)
      tally.add(check_certificate({run.unit_serial, run.id, ""}, certificate, actual));
  }
  if (tally.checked == 0 && !options.unit_serial.empty() && !store.unit(options.unit_serial)) {
    throw UsageError(fmt::format("{}: no unit '{}' in this store", options.db_path, options.unit_serial));
  }
  std::cout << fmt::format("{} certificate(s) checked, {} mismatch(es)\n", tally.checked, tally.mismatched);
  return tally.mismatched == 0 ? 0 : kExitMismatch;
}

int verify_line_store(const VerifyOptions& options) {
  const auto line = db::pg::LineStore::connect(options.pg, db::pg::LineStore::Mode::read_only);
  const auto incomplete = line.incomplete_runs();
  for (const auto& r : incomplete)
    std::cout << fmt::format("INCOMPLETE  line run {} (store {} run {}): {} of {} positions, {} of {} samples\n", r.line_run_id,
                             r.store_id, r.run_id, r.positions_found, r.positions_expected, r.samples_found,
                             r.samples_expected);
  Tally tally;
  const auto runs = line.certified_runs(options.unit_serial);
  for (const auto& run : runs) {
    const std::string actual = line.samples_sha256(run.line_run_id);
    const RunLabel label{run.unit_serial, run.run_id,
                         fmt::format("  station {} (line run {})", terminal_safe(run.station_id), run.line_run_id)};
    for (const db::Certificate& certificate : run.certificates) tally.add(check_certificate(label, certificate, actual));
  }
  if (tally.checked == 0 && !options.unit_serial.empty() && !line.unit_run(options.unit_serial))
    throw UsageError(fmt::format("{}: no unit '{}' in the line store", line.name(), options.unit_serial));
  std::cout << fmt::format("{} certificate(s) checked, {} mismatch(es){}\n", tally.checked, tally.mismatched,
                           incomplete.empty() ? "" : fmt::format(", {} incomplete run(s)", incomplete.size()));
  return tally.mismatched == 0 && incomplete.empty() ? 0 : kExitMismatch;
}

}  // namespace

void add_verify_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<VerifyOptions>();
  auto* sub = app.add_subcommand("verify", "Check every stored certificate against the SHA-256 of its raw samples");
  auto* db = sub->add_option("--db", options->db_path, "run store (SQLite file)");
  sub->add_option("--pg", options->pg, "the line-wide PostgreSQL store (connection string or URI) instead of --db")
      ->excludes(db);
  sub->add_option("--unit", options->unit_serial, "only this unit's certificates");
  sub->footer("Exit codes: 0 every certificate matches, 3 a mismatch or a damaged file, 1 bad input.");
  sub->callback([options, &exit_code] {
    if (options->db_path.empty() == options->pg.empty()) throw UsageError("give the store: --db FILE or --pg CONNINFO");
    exit_code = options->pg.empty() ? verify_store(*options) : verify_line_store(*options);
    finish_stdout();
  });
}

}  // namespace compass::rig::cli
