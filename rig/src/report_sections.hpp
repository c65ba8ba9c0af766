// Sections of the unit's certificate report built from the store (report.cpp composes them):
// before and after (heading error per sweep and per calibration: none, the certificate's, each
// replay's), ellipse to circle (raw and calibrated field on the coordinate planes), traceability
// (retest history, equipment as the run's recorded configuration names it, signature, the store),
// the print rules, the running header and the sign-off block. Everything comes from the store,
// so two renders of the same store are the same bytes.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "compass/db/run_store.hpp"

namespace compass::rig {

/// A UTC time in ms as "YYYY-MM-DD HH:MM:SS UTC"; "-" for none or not after the epoch.
std::string utc_text(std::optional<std::int64_t> ms);

/// A ring of the schedule: the positions that share a (rounded) pitch and roll.
struct Sweep {
  long pitch_deg = 0;
  long roll_deg = 0;
  std::string name;  ///< "level", "pitch +30 deg", "pitch -30 deg, roll +10 deg"
  std::vector<const db::Position*> positions;
};
/// The rings of `positions`, in order of first appearance.
std::vector<Sweep> sweeps_of(const std::vector<db::Position>& positions);

/// One calibration a before-and-after chart is drawn with.
struct ChartMethod {
  std::string label;                       ///< "uncalibrated (raw readings)", "calibration: cia (the certificate's)", ...
  std::optional<db::Calibration> calibration;  ///< none: identity (the raw readings)
};
/// Uncalibrated, the certificate's calibration (else the run's), and every replay's calibration.
std::vector<ChartMethod> chart_methods(const db::RunStore& store, const std::optional<db::Calibration>& calibration,
                                       const std::vector<db::Certificate>& certificates);

/// "Before and after": one chart per verification sweep and method (class "chart sweep").
std::string before_after_section(const std::vector<db::Position>& verification, const db::Run& run,
                                 const std::vector<ChartMethod>& methods, double limit_deg);

/// "Ellipse to circle": the raw and calibrated field of every sample of `positions` on the
/// body-frame planes xy, xz and yz (at most about 1500 dots per series).
std::string field_planes_section(const std::vector<db::Position>& positions,
                                 const std::optional<db::Calibration>& calibration);

/// "Traceability": every run of the unit (retest history, linking to SERIAL-runN.html), the
/// equipment of this run, the signature, and the store's absolute path.
std::string traceability_section(const db::RunStore& store, const db::Run& run, const std::optional<db::Certificate>& certificate,
                                 const std::string& store_name);

/// The print rules (appended to the page's style).
extern const char* const kPrintStyle;
/// The printed page: A4, `header` at the top left and "page N of M" at the bottom right of
/// every page (CSS paged-media margin boxes, which Chromium prints).
std::string page_rule(const std::string& header);
/// The block a reviewer fills in and signs.
std::string signoff_block();

}  // namespace compass::rig
