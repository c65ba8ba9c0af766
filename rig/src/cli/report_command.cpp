// `compass-rig report --db FILE [--unit SERIAL [--run ID]] --output FILE.html`: the certificate
// report a person reads.
//
// With --unit: one unit's certificate: verdict, limit and errors, the evidence (the samples'
// SHA-256 recorded with the certificate and computed again now), the unit and run identity,
// the calibration coefficients and quality, every verification position with its heading error
// (a chart and a table), later replays and the run's events. Without --unit: the line view,
// one row per unit (its latest completed run) with counts, yield and a histogram of peak errors.
// The pages are built by report.hpp; this opens the store read-only and writes the file
// atomically.
#include <iostream>
#include <memory>
#include <optional>
#include <string>

#include "calibration_io.hpp"
#include "cli/commands.hpp"
#include "compass/db/run_store.hpp"
#include "report.hpp"

namespace compass::rig::cli {

namespace {

struct ReportOptions {
  std::string db;
  std::string unit;
  std::optional<std::int64_t> run;
  std::int64_t run_id = 0;
  std::string output;
};

void run_report(const ReportOptions& o) {
  if (o.run && o.unit.empty()) throw UsageError("--run needs --unit");
  const auto store = db::RunStore::open_read_only(o.db);
  const std::string html = o.unit.empty() ? line_view_html(store, o.db) : unit_report_html(store, o.unit, o.run, o.db);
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
  sub->add_option("--db", opts->db, "Run store (SQLite file)")->required();
  sub->add_option("--unit", opts->unit, "Serial number of the unit (default: the line view over every unit)");
  auto* run_opt = sub->add_option("--run", opts->run_id, "Run id of that unit (default: its latest completed run)");
  sub->add_option("--output,-o", opts->output, "HTML file, written atomically (- for stdout)")->required();
  sub->callback([opts, run_opt, &exit_code] {
    if (run_opt->count() > 0) opts->run = opts->run_id;
    run_report(*opts);
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
