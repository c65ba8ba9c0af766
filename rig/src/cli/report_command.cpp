// `compass-rig report (--db FILE | --pg CONNINFO) [--unit SERIAL [--run ID]] --output FILE.html`:
// the certificate report a person reads.
//
// With --unit: one unit's certificate: verdict, limit and errors, the evidence (the samples'
// SHA-256 recorded with the certificate and computed again now), the unit and run identity,
// the calibration coefficients and quality, every verification position with its heading error
// (a chart and a table), later replays and the run's events. Without --unit: the line view
// (yield per station and day, distributions, run charts, one row per unit). The pages are
// built by report.hpp from a station store, or from the line-wide PostgreSQL store (--pg): its
// line data, or the unit's run read into an in-memory store, so the unit page is the same code.
// The store is opened read-only and the file written atomically.
#include <iostream>
#include <memory>
#include <optional>
#include <string>

#include <fmt/format.h>

#include "calibration_io.hpp"
#include "cli/commands.hpp"
#include "compass/db/pg/line_store.hpp"
#include "compass/db/run_store.hpp"
#include "report.hpp"

namespace compass::rig::cli {

namespace {

struct ReportOptions {
  std::string db;
  std::string pg;
  std::string unit;
  std::optional<std::int64_t> run;
  std::int64_t run_id = 0;
  std::string output;
  bool check_samples = false;
};

std::string line_store_report(const ReportOptions& o) {
  const auto line = db::pg::LineStore::connect(o.pg, db::pg::LineStore::Mode::read_only);
  if (o.unit.empty()) {
    db::LineData data = line.line_data();
    if (o.check_samples)
      for (auto& r : data.runs)
        if (r.certificate) r.samples_match = r.certificate->samples_sha256 == line.samples_sha256(r.line_run_id);
    return line_view_html(data);
  }
  const auto record = line.unit_run(o.unit, o.run);
  if (!record)
    throw UsageError(o.run ? fmt::format("line run {} of unit '{}' is not in {}", *o.run, o.unit, line.name())
                           : fmt::format("unit '{}' has no run in {}", o.unit, line.name()));
  auto store = db::RunStore::open_memory();
  store.import_run(*record);
  return unit_report_html(store, o.unit, record->run.id,
                          fmt::format("{} (station {}, store {}, run {})", line.name(), record->run.station_id,
                                      record->store_id, record->run.id));
}

void run_report(const ReportOptions& o) {
  if (o.db.empty() == o.pg.empty()) throw UsageError("give the store: --db FILE or --pg CONNINFO");
  if (o.run && o.unit.empty()) throw UsageError("--run needs --unit");
  std::string html;
  if (!o.pg.empty()) {
    html = line_store_report(o);
  } else {
    const auto store = db::RunStore::open_read_only(o.db);
    html = o.unit.empty() ? line_view_html(store, o.db) : unit_report_html(store, o.unit, o.run, o.db);
  }
  if (o.output == "-") {
    std::cout << html;
    finish_stdout();
  } else {
    write_file_atomically(o.output, html);
  }
}

}  // namespace

void add_report_command(CLI::App& app, int& exit_code) {
  auto opts = std::make_shared<ReportOptions>();
  auto* sub = app.add_subcommand(
      "report", "Write the certificate report of a unit (--unit), or the line view over all units, as one HTML file");
  auto* db = sub->add_option("--db", opts->db, "Run store (SQLite file)");
  sub->add_option("--pg", opts->pg, "The line-wide PostgreSQL store (connection string or URI) instead of --db")->excludes(db);
  sub->add_option("--unit", opts->unit, "Serial number of the unit (default: the line view over every unit)");
  auto* run_opt = sub->add_option("--run", opts->run_id,
                                  "Run id of that unit (default: its latest completed run); with --pg the line run number");
  sub->add_flag("--check-samples", opts->check_samples,
                "with --pg: hash every certified run's samples again for the line view (a station store's line view "
                "always does)");
  sub->add_option("--output,-o", opts->output, "HTML file, written atomically (- for stdout)")->required();
  sub->callback([opts, run_opt, &exit_code] {
    if (run_opt->count() > 0) opts->run = opts->run_id;
    run_report(*opts);
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
