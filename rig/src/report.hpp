// The certificate report a person reads, as self-contained HTML (inline CSS and SVG, nothing
// fetched, no script; every stored text escaped): one unit's certificate, or the line view over
// every unit of a store. Used by `compass-rig report` and by the station for [store] report_dir.
#pragma once

#include <optional>
#include <string>

#include "compass/db/run_record.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig {

/// One unit's certificate: verdict, errors and margin, the evidence (samples SHA-256 recorded
/// and computed again), unit and run identity, calibration, every verification position (chart
/// and table), replays and events. For `run_id`, else the unit's latest completed run, else its
/// latest run (reported as not certified). `store_name` is how the page names the store.
/// Throws std::runtime_error for an unknown unit, a run of another unit, or a unit without runs.
std::string unit_report_html(const db::RunStore& store, const std::string& serial, std::optional<db::RunId> run_id,
                             const std::string& store_name);

/// The line view: yield and first-pass yield per station and per day, retests, distributions,
/// a run chart with control limits per station, and one row per unit (its latest completed run,
/// else its latest run) linking to its report. From the runs of one station store or of the
/// line-wide store (db::LineData); the figures are line_figures.hpp's.
std::string line_view_html(const db::LineData& data);
/// The line view of one station store, every certificate checked against its samples.
std::string line_view_html(const db::RunStore& store, const std::string& store_name);

}  // namespace compass::rig
