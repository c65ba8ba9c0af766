// `compass-rig sync --db STATION.db [--db ...] --pg CONNINFO`: copies every finished run of the
// station store(s) into the line-wide PostgreSQL store, idempotently (db::pg::Replicator,
// docs/line-store.md). One line per run copied, then a summary per store. The station store is
// only read.
#include <cstdio>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/db/pg/replicator.hpp"

namespace compass::rig::cli {

namespace {

/// Exit code when the line store could not be reached (or the connection dropped): trying
/// again later may succeed (EX_TEMPFAIL of sysexits.h).
constexpr int kExitRetryLater = 75;

struct SyncOptions {
  std::vector<std::string> stores;
  std::string pg;
  bool quiet = false;
};

std::string plural(std::size_t n, const char* one, const char* many) { return fmt::format("{} {}", n, n == 1 ? one : many); }

int run_sync(const SyncOptions& o) {
  db::pg::Replicator replicator(o.pg);
  std::size_t runs = 0, samples = 0;
  double seconds = 0.0;
  for (const auto& path : o.stores) {
    db::pg::Replicator::Options options;
    if (!o.quiet)
      options.on_copied = [&](const db::pg::CopiedRun& r) {
        std::cout << fmt::format("copied  {}  run {}  unit {}  station {}  {}  {} positions  {} samples  {}  {}  {}  -> line run {}\n",
                                 terminal_safe(path), r.run_id, terminal_safe(r.unit_serial), terminal_safe(r.station_id),
                                 db::to_string(r.state), r.positions, r.samples, plural(r.calibrations, "calibration", "calibrations"),
                                 plural(r.certificates, "certificate", "certificates"), plural(r.events, "event", "events"),
                                 r.line_run_id);
        std::cout.flush();
      };
    db::pg::SyncReport report;
    try {
      report = replicator.sync_once(path, options);
    } catch (const db::pg::PgError& e) {
      if (!e.retryable()) throw;
      std::cerr << "compass-rig: " << terminal_safe(e.what()) << " (nothing half-copied; run sync again later)\n";
      finish_stdout();
      return kExitRetryLater;
    }
    runs += report.copied.size();
    samples += report.samples;
    seconds += report.seconds;
    std::string late;
    if (report.late_calibrations + report.late_certificates + report.late_events > 0)
      late = fmt::format(", added to runs copied before: {}, {}, {}", plural(report.late_calibrations, "calibration", "calibrations"),
                         plural(report.late_certificates, "certificate", "certificates"),
                         plural(report.late_events, "event", "events"));
    std::cout << fmt::format("{} (store {}): {} copied ({} samples, {:.2f} s), {} already in the line store, {} waiting to end "
                             "(running or interrupted){}\n",
                             terminal_safe(path), report.store_id, plural(report.copied.size(), "run", "runs"), report.samples,
                             report.seconds, report.already_there, report.waiting.size(), late);
  }
  if (o.stores.size() > 1)
    std::cout << fmt::format("total: {} copied from {} stores ({} samples, {:.2f} s)\n", plural(runs, "run", "runs"), o.stores.size(),
                             samples, seconds);
  finish_stdout();
  return 0;
}

}  // namespace

void add_sync_command(CLI::App& app, int& exit_code) {
  auto opts = std::make_shared<SyncOptions>();
  auto* sub = app.add_subcommand(
      "sync", "Copy every finished run of station stores into the line-wide PostgreSQL store (idempotent)");
  sub->add_option("--db", opts->stores, "Station run store (SQLite file); may be given several times")->required();
  sub->add_option("--pg", opts->pg, "PostgreSQL connection string or URI, e.g. \"host=/run/postgresql dbname=line\"")
      ->required();
  sub->add_flag("--quiet,-q", opts->quiet, "only the summary line of each store");
  sub->footer(
      "Runs are copied once they ended (completed, failed, aborted), each in one transaction; a rerun copies what is "
      "missing, never anything twice.\nExit codes: 0 done, 1 bad input or a refused database, 75 the line store could "
      "not be reached (try again later).");
  sub->callback([opts, &exit_code] { exit_code = run_sync(*opts); });
}

}  // namespace compass::rig::cli
