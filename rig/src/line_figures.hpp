// The line view's figures, computed from the runs of one station store or of the whole line
// (db::LineData, from either kind of store): yield and first-pass yield per station and per day,
// retests, distributions, and a run chart with control limits per station. Pure functions;
// the definitions are those of docs/line-store.md ("The line view").
#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "compass/db/run_record.hpp"

namespace compass::rig {

/// Counts of one group of runs (a station, a UTC day, or the whole line).
struct YieldFigures {
  std::string key;          ///< station id, "YYYY-MM-DD", or "line"
  int runs_ended = 0;       ///< runs in a final state (completed, failed, aborted)
  int certified = 0;        ///< runs with a certificate of their own (source run)
  int passed = 0;           ///< of those, verdict pass
  int marginal = 0;         ///< of those passed, marginal (within the guard band)
  int first_runs = 0;       ///< certified runs that are their unit's first certified run on the line
  int first_passed = 0;     ///< of those, verdict pass
  int retests = 0;          ///< certified runs that are not their unit's first (certified - first_runs)
  std::optional<double> yield() const { return certified ? std::optional<double>(double(passed) / certified) : std::nullopt; }
  std::optional<double> first_pass_yield() const {
    return first_runs ? std::optional<double>(double(first_passed) / first_runs) : std::nullopt;
  }
};

/// Peak heading error of a station's certified runs in time order, with Shewhart limits from a
/// baseline window: the station's first `baseline` certified runs (kBaselineRuns, or all of them
/// when it has fewer); limits need at least kMinBaselineRuns of them.
struct RunChart {
  struct Point {
    std::int64_t time_utc_ms = 0;
    double peak_error_deg = 0.0;
    std::string unit_serial;
    bool out_of_limits = false;
  };
  std::string station_id;
  std::vector<Point> points;
  int baseline = 0;                 ///< runs in the baseline window
  std::optional<double> mean_deg;   ///< of the baseline
  std::optional<double> sigma_deg;  ///< sample standard deviation of the baseline
  std::optional<double> lower_limit_deg, upper_limit_deg;  ///< mean -+ 3 sigma
  int out_of_limits = 0;            ///< points beyond a limit
};

inline constexpr int kBaselineRuns = 25;
inline constexpr int kMinBaselineRuns = 5;

/// What the distributions show, one value per certified run (only where it is known).
struct Distributions {
  std::vector<double> peak_error_deg;
  std::vector<double> hard_iron_uT;        ///< |mag offset| of the certificate's calibration
  std::vector<double> misalignment_deg;    ///< rotation angle of the orthogonal polar factor of the mag matrix
  std::vector<double> mag_residual_rms;    ///< quality "mag_residual_rms" of that calibration, when stored
  double largest_limit_deg = 0.0;
};

struct LineFigures {
  YieldFigures line;
  std::vector<YieldFigures> stations;  ///< by station id
  std::vector<YieldFigures> days;      ///< by UTC day of the run's end, oldest first
  Distributions distributions;
  std::vector<RunChart> charts;        ///< by station id
  int units_certified = 0;             ///< units with at least one certified run
  int units_passed = 0;                ///< of those, whose latest certified run passed
};

/// The certificate a run is counted by: its own (source run); none for a run certified only by
/// replays.
bool is_certified(const db::LineRun& run);
/// When a run counts as having happened: its end, else its start.
std::int64_t run_time_utc_ms(const db::LineRun& run);
/// Angle (deg) of the rotation R of Q = R S, S symmetric positive definite (polar decomposition).
double misalignment_angle_deg(const std::array<double, 9>& mag_matrix_row_major);
/// "YYYY-MM-DD" of a UTC time.
std::string utc_day(std::int64_t utc_ms);

LineFigures line_figures(const db::LineData& data, int baseline_runs = kBaselineRuns);

}  // namespace compass::rig
