// The report's charts as inline SVG: a plot frame with round ticks (1-2-5 steps), axis titles
// and a legend, the heading-error chart of one sweep (per-position mean and the per-sample
// min..max band, out-of-limit points marked), the field on a coordinate plane (ellipse to
// circle), and histograms whose bins have an edge at the limit. Pure functions from numbers to
// SVG text; nothing depends on the time or the locale, so the same numbers give the same bytes.
#pragma once

#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace compass::rig {

/// Text made safe inside HTML and SVG, in element content and in quoted attributes (& < > " ').
/// The one escaper of the report's pages.
std::string html_escape(std::string_view text);

/// Round tick values covering [lo, hi]: about `target` steps of 1, 2 or 5 times a power of ten,
/// the first at or below lo and the last at or above hi.
struct Ticks {
  std::vector<double> values;
  double step = 1.0;
};
Ticks nice_ticks(double lo, double hi, int target = 5);
/// A tick label with as many decimals as the step needs (0.25 -> 2, 5 -> 0), "-0" printed as "0".
std::string tick_label(double value, double step);

struct LegendItem {
  std::string colour;
  std::string label;
  enum class Mark { dot, bar, line, dashed, band } mark = Mark::dot;
};

/// One position of a heading-error chart: its truth heading and the errors of its samples.
struct ErrorPoint {
  int position = 0;  ///< 1-based, as the tables number positions
  double heading_deg = 0.0;
  double mean_error_deg = 0.0;
  double min_error_deg = 0.0;
  double max_error_deg = 0.0;
  std::size_t samples = 0;
};

/// Heading error against truth heading for one sweep (one pitch/roll ring) and one method: a
/// dot per position at its mean error, a band from its smallest to its largest sample error,
/// the limit dashed (when given); a position whose mean or any sample lies beyond the limit is
/// drawn red with class "out". `css_class` goes on the <svg> (e.g. "sweep").
std::string heading_error_svg(const std::vector<ErrorPoint>& points, std::optional<double> limit_deg,
                              const std::string& title, const std::string& css_class);

/// Points of one series on a coordinate plane.
struct PlaneSeries {
  std::string label;
  std::string colour;
  std::vector<std::pair<double, double>> points;
};
/// The field on one coordinate plane, equal scales on both axes, centred on the origin; a
/// reference circle of `circle_radius` (the calibrated field magnitude) when given.
std::string plane_svg(const std::vector<PlaneSeries>& series, const std::string& x_title, const std::string& y_title,
                      std::optional<double> circle_radius, const std::string& title);

/// A histogram of non-negative values. With a limit, the bins are limit/k wide (a bin edge lies
/// exactly at the limit), those above it red, the limit dashed; without one, the bin width is a
/// round step. At most about 200 bins: when a peak lies so far beyond a small limit that limit/k
/// wide bins would need more, the first bin reaches the limit and those beyond it are a whole
/// number of limits wide (so they are wider than the first). An infinite value counts in the
/// last bin, a NaN in none. `count_noun` names what is counted ("units", "runs").
std::string histogram_svg(const std::vector<double>& values, std::optional<double> limit_deg, const std::string& x_title,
                          const std::string& count_noun, const std::string& id, double width = 720, double height = 220,
                          const std::string& aria_label = "");

/// Edges of the histogram's bins (exposed for tests): from 0 to at least the largest finite value,
/// one at the limit (when it is finite and positive), at most 201 of them.
std::vector<double> histogram_edges(const std::vector<double>& values, std::optional<double> limit);

/// A run chart: values in time order with a centre line, control limits (dashed), out-of-limit
/// points red with class "out"; the x axis numbers the runs.
struct RunChartPoint {
  double value = 0.0;
  bool out = false;
  std::string tooltip;
};
std::string run_chart_svg(const std::vector<RunChartPoint>& points, std::optional<double> mean,
                          std::optional<double> lower, std::optional<double> upper, std::optional<std::size_t> baseline,
                          const std::string& title);

}  // namespace compass::rig
