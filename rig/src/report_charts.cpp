// The report's charts as inline SVG: see report_charts.hpp.
#include "report_charts.hpp"

#include <algorithm>
#include <cmath>
#include <string_view>

#include <fmt/format.h>

namespace compass::rig {

std::string html_escape(std::string_view text) {
  std::string out;
  out.reserve(text.size());
  for (const char c : text) {
    switch (c) {
      case '&': out += "&amp;"; break;
      case '<': out += "&lt;"; break;
      case '>': out += "&gt;"; break;
      case '"': out += "&quot;"; break;
      case '\'': out += "&#39;"; break;
      default: out += c;
    }
  }
  return out;
}

namespace {

constexpr const char* kFont = "font-family=\"sans-serif\"";

/// A plot area inside an SVG of width x height: data ranges mapped to pixels, ticks, titles.
class Plot {
 public:
  Plot(double width, double height, double x_lo, double x_hi, double y_lo, double y_hi)
      : w_(width), h_(height), x_lo_(x_lo), x_hi_(x_hi), y_lo_(y_lo), y_hi_(y_hi) {
    if (!(x_hi_ > x_lo_)) x_hi_ = x_lo_ + 1.0;
    if (!(y_hi_ > y_lo_)) y_hi_ = y_lo_ + 1.0;
  }
  static constexpr double kLeft = 64, kRight = 16, kTop = 40, kBottom = 44;
  double pw() const { return w_ - kLeft - kRight; }
  double ph() const { return h_ - kTop - kBottom; }
  double x(double v) const { return kLeft + pw() * (v - x_lo_) / (x_hi_ - x_lo_); }
  double y(double v) const { return kTop + ph() * (y_hi_ - v) / (y_hi_ - y_lo_); }
  double x_lo() const { return x_lo_; }
  double x_hi() const { return x_hi_; }

  std::string open(const std::string& css_class, const std::string& label, const std::string& title) const {
    std::string s = fmt::format(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" class=\"chart {0}\" width=\"{1}\" height=\"{2}\" viewBox=\"0 0 {1} {2}\" "
        "role=\"img\" aria-label=\"{3}\">\n<rect x=\"{4}\" y=\"{5}\" width=\"{6:.1f}\" height=\"{7:.1f}\" fill=\"#fafafa\" "
        "stroke=\"#999\"/>\n",
        css_class, w_, h_, html_escape(label), kLeft, kTop, pw(), ph());
    if (!title.empty())
      s += fmt::format("<text class=\"chart-title\" x=\"{}\" y=\"14\" font-size=\"13\" font-weight=\"bold\" {}>{}</text>\n",
                       kLeft, kFont, html_escape(title));
    return s;
  }
  /// Ticks, grid lines and the axis titles.
  std::string axes(const std::vector<double>& x_ticks, double x_step, const std::vector<double>& y_ticks, double y_step,
                   const std::string& x_title, const std::string& y_title) const {
    std::string s;
    for (double t : x_ticks) {
      s += fmt::format("<line x1=\"{0:.1f}\" x2=\"{0:.1f}\" y1=\"{1}\" y2=\"{2:.1f}\" stroke=\"#e4e4e4\"/>", x(t), kTop, kTop + ph());
      s += fmt::format("<text x=\"{:.1f}\" y=\"{:.1f}\" font-size=\"11\" text-anchor=\"middle\" {}>{}</text>\n", x(t),
                       kTop + ph() + 14, kFont, tick_label(t, x_step));
    }
    for (double t : y_ticks) {
      s += fmt::format("<line x1=\"{0}\" x2=\"{1:.1f}\" y1=\"{2:.1f}\" y2=\"{2:.1f}\" stroke=\"#e4e4e4\"/>", kLeft, kLeft + pw(), y(t));
      s += fmt::format("<text x=\"{:.1f}\" y=\"{:.1f}\" font-size=\"11\" text-anchor=\"end\" {}>{}</text>\n", kLeft - 4,
                       y(t) + 4, kFont, tick_label(t, y_step));
    }
    s += fmt::format("<text class=\"axis-title\" x=\"{:.1f}\" y=\"{:.1f}\" font-size=\"12\" text-anchor=\"middle\" {}>{}</text>\n",
                     kLeft + pw() / 2, h_ - 8, kFont, html_escape(x_title));
    s += fmt::format("<text class=\"axis-title\" x=\"14\" y=\"{0:.1f}\" font-size=\"12\" text-anchor=\"middle\" "
                     "transform=\"rotate(-90 14 {0:.1f})\" {1}>{2}</text>\n",
                     kTop + ph() / 2, kFont, html_escape(y_title));
    return s;
  }
  /// The legend, on one line between the title and the plot area, from the left.
  std::string legend(const std::vector<LegendItem>& items) const {
    double at = kLeft;
    std::string s = "<g class=\"legend\">";
    for (const auto& i : items) {
      const double cy = 29;
      switch (i.mark) {
        case LegendItem::Mark::dot:
          s += fmt::format("<circle cx=\"{:.1f}\" cy=\"{}\" r=\"4\" fill=\"{}\"/>", at + 6, cy, i.colour);
          break;
        case LegendItem::Mark::bar:
          s += fmt::format("<rect x=\"{:.1f}\" y=\"{}\" width=\"12\" height=\"10\" fill=\"{}\"/>", at, cy - 5, i.colour);
          break;
        case LegendItem::Mark::band:
          s += fmt::format("<rect x=\"{:.1f}\" y=\"{}\" width=\"4\" height=\"12\" fill=\"{}\"/>", at + 4, cy - 6, i.colour);
          break;
        case LegendItem::Mark::line:
        case LegendItem::Mark::dashed:
          s += fmt::format("<line x1=\"{:.1f}\" x2=\"{:.1f}\" y1=\"{}\" y2=\"{}\" stroke=\"{}\" stroke-width=\"1.5\"{}/>", at,
                           at + 14, cy, cy, i.colour, i.mark == LegendItem::Mark::dashed ? " stroke-dasharray=\"4 3\"" : "");
          break;
      }
      s += fmt::format("<text x=\"{:.1f}\" y=\"{}\" font-size=\"11\" {}>{}</text>", at + 18, cy + 4, kFont, html_escape(i.label));
      at += 30 + 6.0 * static_cast<double>(i.label.size());
    }
    return s + "</g>\n";
  }
  std::string hline(double v, const char* colour, bool dashed) const {
    return fmt::format("<line x1=\"{0}\" x2=\"{1:.1f}\" y1=\"{2:.1f}\" y2=\"{2:.1f}\" stroke=\"{3}\"{4}/>\n", kLeft, kLeft + pw(), y(v),
                       colour, dashed ? " stroke-dasharray=\"6 4\"" : "");
  }
  std::string vline(double v, const char* colour, bool dashed) const {
    return fmt::format("<line x1=\"{0:.1f}\" x2=\"{0:.1f}\" y1=\"{1}\" y2=\"{2:.1f}\" stroke=\"{3}\"{4}/>\n", x(v), kTop, kTop + ph(),
                       colour, dashed ? " stroke-dasharray=\"6 4\"" : "");
  }

 private:
  double w_, h_, x_lo_, x_hi_, y_lo_, y_hi_;
};

constexpr const char* kRed = "#cf222e";
constexpr const char* kBlue = "#0969da";
constexpr const char* kGreen = "#1a7f37";

}  // namespace

Ticks nice_ticks(double lo, double hi, int target) {
  if (!std::isfinite(lo) || !std::isfinite(hi)) lo = 0.0, hi = 1.0;
  if (hi < lo) std::swap(lo, hi);
  if (hi - lo < 1e-12) {
    const double pad = std::abs(lo) > 1e-12 ? std::abs(lo) * 0.1 : 1.0;
    lo -= pad;
    hi += pad;
  }
  const double raw = (hi - lo) / std::max(1, target);
  const double magnitude = std::pow(10.0, std::floor(std::log10(raw)));
  double step = magnitude * 10;
  for (double m : {1.0, 2.0, 5.0})
    if (raw <= m * magnitude * (1 + 1e-9)) {
      step = m * magnitude;
      break;
    }
  Ticks t;
  t.step = step;
  const double first = std::floor(lo / step + 1e-9) * step;
  const double last = std::ceil(hi / step - 1e-9) * step;
  for (double v = first; v <= last + step * 1e-6; v += step) t.values.push_back(std::abs(v) < step * 1e-9 ? 0.0 : v);
  return t;
}

std::string tick_label(double value, double step) {
  int decimals = 0;
  for (double s = step; decimals < 9 && std::abs(s - std::round(s)) > 1e-9 * std::max(1.0, std::abs(s)); s *= 10) ++decimals;
  std::string text = fmt::format("{:.{}f}", value, decimals);
  if (text.find_first_not_of("-0.") == std::string::npos && text[0] == '-') text.erase(0, 1);
  return text;
}

std::string heading_error_svg(const std::vector<ErrorPoint>& points, std::optional<double> limit_deg, const std::string& title,
                              const std::string& css_class) {
  double span = limit_deg ? *limit_deg * 1.25 : 0.0;
  for (const auto& p : points) span = std::max({span, std::abs(p.min_error_deg), std::abs(p.max_error_deg)});
  if (!(span > 0)) span = 1.0;
  const Ticks yt = nice_ticks(-span, span, 6);
  const Plot plot(540, 240, 0.0, 360.0, yt.values.front(), yt.values.back());
  std::vector<double> xt;
  for (int h = 0; h <= 360; h += 45) xt.push_back(h);
  std::string s = plot.open(css_class, "heading error against truth heading: " + title, title);
  s += plot.axes(xt, 1.0, yt.values, yt.step, "truth heading (deg)", "heading error (deg)");
  s += plot.hline(0.0, "#999", false);
  if (limit_deg) {
    s += plot.hline(*limit_deg, kRed, true);
    s += plot.hline(-*limit_deg, kRed, true);
  }
  int out = 0;
  for (const auto& p : points) {
    const bool beyond = limit_deg && (std::abs(p.mean_error_deg) > *limit_deg || std::abs(p.min_error_deg) > *limit_deg ||
                                      std::abs(p.max_error_deg) > *limit_deg);
    out += beyond;
    const double x = plot.x(p.heading_deg);
    s += fmt::format("<line x1=\"{0:.1f}\" x2=\"{0:.1f}\" y1=\"{1:.1f}\" y2=\"{2:.1f}\" stroke=\"{3}\" stroke-width=\"4\" "
                     "stroke-opacity=\"0.35\"/>",
                     x, plot.y(p.min_error_deg), std::min(plot.y(p.max_error_deg), plot.y(p.min_error_deg) - 1.0),
                     beyond ? kRed : kBlue);
    s += fmt::format("<circle{} cx=\"{:.1f}\" cy=\"{:.1f}\" r=\"3.5\" fill=\"{}\"><title>position {}: heading {:.2f} deg, "
                     "error mean {:+.4f}, samples {:+.4f} .. {:+.4f} deg ({})</title></circle>\n",
                     beyond ? " class=\"out\"" : "", x, plot.y(p.mean_error_deg), beyond ? kRed : kBlue, p.position,
                     p.heading_deg, p.mean_error_deg, p.min_error_deg, p.max_error_deg, p.samples);
  }
  std::vector<LegendItem> legend = {{kBlue, "position mean", LegendItem::Mark::dot},
                                    {"#8db7ec", "samples min..max", LegendItem::Mark::band}};
  if (limit_deg) {
    legend.push_back({kRed, "beyond the limit", LegendItem::Mark::dot});
    legend.push_back({kRed, fmt::format("limit +-{:.3g}", *limit_deg), LegendItem::Mark::dashed});
  }
  s += plot.legend(legend);
  (void)out;
  return s + "</svg>\n";
}

std::string plane_svg(const std::vector<PlaneSeries>& series, const std::string& x_title, const std::string& y_title,
                      std::optional<double> circle_radius, const std::string& title) {
  double r = circle_radius.value_or(0.0);
  for (const auto& se : series)
    for (const auto& [a, b] : se.points) r = std::max({r, std::abs(a), std::abs(b)});
  if (!(r > 0)) r = 1.0;
  const Ticks t = nice_ticks(-r, r, 4);
  const double lim = std::max(std::abs(t.values.front()), std::abs(t.values.back()));
  // Square plot area: equal scales, so a circle looks like one.
  constexpr double kSide = 240;
  const Plot plot(kSide + Plot::kLeft + Plot::kRight, kSide + Plot::kTop + Plot::kBottom, -lim, lim, -lim, lim);
  std::string s = plot.open("plane", title, title);
  s += plot.axes(t.values, t.step, t.values, t.step, x_title, y_title);
  if (circle_radius)
    s += fmt::format("<circle cx=\"{:.1f}\" cy=\"{:.1f}\" r=\"{:.1f}\" fill=\"none\" stroke=\"#555\" stroke-dasharray=\"4 3\"/>\n",
                     plot.x(0), plot.y(0), plot.x(*circle_radius) - plot.x(0));
  std::vector<LegendItem> legend;
  for (const auto& se : series) {
    // One path of zero-length round-capped segments: a dot per sample, a few bytes each.
    std::string d;
    for (const auto& [a, b] : se.points) d += fmt::format("M{:.1f} {:.1f}h0", plot.x(a), plot.y(b));
    s += fmt::format("<path class=\"series\" d=\"{}\" stroke=\"{}\" stroke-width=\"3\" stroke-linecap=\"round\" "
                     "stroke-opacity=\"0.6\" fill=\"none\"><title>{} ({} samples)</title></path>\n",
                     d, se.colour, html_escape(se.label), se.points.size());
    legend.push_back({se.colour, se.label, LegendItem::Mark::dot});
  }
  if (circle_radius) legend.push_back({"#555", "|B|", LegendItem::Mark::dashed});
  s += plot.legend(legend);
  return s + "</svg>\n";
}

std::vector<double> histogram_edges(const std::vector<double>& values, std::optional<double> limit) {
  constexpr int kTargetBins = 20;
  constexpr int kMaxBins = 200;  // a page of a few hundred rectangles at most
  if (limit && !(std::isfinite(*limit) && *limit > 0.0)) limit.reset();
  double top = limit ? 1.5 * *limit : 0.0;
  for (double v : values)
    if (std::isfinite(v)) top = std::max(top, v);  // an infinite value falls in the last bin
  if (!(top > 0.0 && std::isfinite(top))) top = 1.0;
  double width = nice_ticks(0.0, top, kTargetBins).step;
  if (!limit) {
    const int bins = std::max(1, static_cast<int>(std::ceil(top / width - 1e-9)));
    std::vector<double> edges;
    for (int k = 0; k <= bins; ++k) edges.push_back(k * width);
    return edges;
  }
  // The round width nearest to it that divides the limit: the limit is a bin edge.
  const long per_limit = std::max(1L, std::lround(*limit / width));
  width = *limit / static_cast<double>(per_limit);
  std::vector<double> edges;
  if (top / width <= kMaxBins) {
    const int bins = std::max(1, static_cast<int>(std::ceil(top / width - 1e-9)));
    for (int k = 0; k <= bins; ++k) edges.push_back(k * width);
    return edges;
  }
  // A peak far beyond a small limit: one bin up to the limit, then bins a whole number of limits
  // wide (the limit stays an edge, the bins beyond it are wider than the first).
  const double multiple = std::ceil((top - *limit) / (*limit * (kMaxBins - 1)));
  const double wide = multiple * *limit;
  if (!std::isfinite(wide)) return histogram_edges(values, std::nullopt);  // no alignment at all
  const int beyond = std::max(1, static_cast<int>(std::ceil((top - *limit) / wide - 1e-9)));
  edges = {0.0};
  for (int k = 0; k <= beyond; ++k) edges.push_back(*limit + k * wide);
  return edges;
}

std::string histogram_svg(const std::vector<double>& values, std::optional<double> limit_deg, const std::string& x_title,
                          const std::string& count_noun, const std::string& id, double width, double height,
                          const std::string& aria_label) {
  if (values.empty()) return "<p class=\"meta\">no values</p>\n";
  if (limit_deg && !std::isfinite(*limit_deg)) limit_deg.reset();
  const std::vector<double> edges = histogram_edges(values, limit_deg);
  const std::size_t bins = edges.size() - 1;
  const double bin_width = edges[1] - edges[0];
  std::vector<int> counts(bins, 0);
  for (double v : values) {
    if (std::isnan(v)) continue;  // no bin holds it
    // Bins are [lo, hi), the last closed (and open above: an infinite value lies in it); the
    // tolerance keeps a value a rounding below an edge in the bin above it.
    const auto above = std::upper_bound(edges.begin() + 1, edges.end() - 1, v + 1e-9 * bin_width);
    ++counts[static_cast<std::size_t>(above - edges.begin()) - 1];
  }
  const int most = *std::max_element(counts.begin(), counts.end());
  Ticks yt = nice_ticks(0, most, 4);
  if (yt.step < 1.0) {  // counts: whole numbers only
    yt.step = 1.0;
    yt.values.clear();
    for (int k = 0; k <= std::max(1, most); ++k) yt.values.push_back(k);
  }
  const Ticks xt = nice_ticks(0, edges.back(), 6);
  const Plot plot(width, height, 0.0, std::max(edges.back(), xt.values.back()), 0.0, yt.values.back());
  std::string s = plot.open("histogram", aria_label.empty() ? "histogram of " + x_title : aria_label, "");
  s.insert(s.find(" class=\"chart"), fmt::format(" id=\"{}\"", html_escape(id)));
  s += plot.axes(xt.values, xt.step, yt.values, yt.step, x_title, count_noun);
  for (std::size_t k = 0; k < bins; ++k) {
    const bool over = limit_deg && edges[k] >= *limit_deg - 1e-12;
    const double x0 = plot.x(edges[k]), x1 = plot.x(edges[k + 1]);
    const double top = plot.y(counts[k]);
    s += fmt::format("<rect class=\"bin{}\" x=\"{:.1f}\" y=\"{:.1f}\" width=\"{:.1f}\" height=\"{:.1f}\" fill=\"{}\"><title>{:.4g} .. "
                     "{:.4g}: {} {}</title></rect>\n",
                     over ? " over" : "", x0 + 0.5, top, std::max(0.0, x1 - x0 - 1.0), plot.y(0) - top,
                     limit_deg ? (over ? kRed : kGreen) : kBlue, edges[k], edges[k + 1], counts[k], html_escape(count_noun));
  }
  std::vector<LegendItem> legend;
  if (limit_deg) {
    s += plot.vline(*limit_deg, "#222", true);
    legend = {{kGreen, "within the limit", LegendItem::Mark::bar},
              {kRed, "beyond the limit", LegendItem::Mark::bar},
              {"#222", fmt::format("limit {:.3g}", *limit_deg), LegendItem::Mark::dashed}};
  } else {
    legend = {{kBlue, fmt::format("{} per bin of {:.3g}", count_noun, bin_width), LegendItem::Mark::bar}};
  }
  s += plot.legend(legend);
  return s + "</svg>\n";
}

std::string run_chart_svg(const std::vector<RunChartPoint>& points, std::optional<double> mean, std::optional<double> lower,
                          std::optional<double> upper, std::optional<std::size_t> baseline, const std::string& title) {
  double lo = 0.0, hi = 0.0;
  for (const auto& p : points) hi = std::max(hi, p.value);
  if (upper) hi = std::max(hi, *upper);
  if (lower) lo = std::min(lo, *lower);
  const Ticks yt = nice_ticks(lo, hi, 4);
  const std::size_t n = points.size();
  Ticks xt = nice_ticks(1, static_cast<double>(std::max<std::size_t>(n, 2)), 8);
  if (xt.step < 1.0) {  // runs are counted: whole numbers only
    xt.step = 1.0;
    xt.values.clear();
    for (std::size_t i = 1; i <= std::max<std::size_t>(n, 2); ++i) xt.values.push_back(static_cast<double>(i));
  }
  const Plot plot(720, 210, std::min(1.0, xt.values.front()), xt.values.back(), yt.values.front(), yt.values.back());
  std::string s = plot.open("run-chart", "run chart of " + title, "");
  std::vector<double> x_ticks;
  for (double v : xt.values)
    if (v >= 1) x_ticks.push_back(v);
  s += plot.axes(x_ticks, xt.step, yt.values, yt.step, "certified run of the station, in time order", "peak error (deg)");
  std::vector<LegendItem> legend = {{kBlue, "run", LegendItem::Mark::dot}, {kRed, "beyond the control limits", LegendItem::Mark::dot}};
  if (mean) {
    s += plot.hline(*mean, "#555", false);
    if (lower) s += plot.hline(*lower, kRed, true);
    if (upper) s += plot.hline(*upper, kRed, true);
    if (baseline && *baseline > 0 && *baseline < n) s += plot.vline(static_cast<double>(*baseline) + 0.5, "#bbb", false);
    legend.push_back({"#555", "baseline mean", LegendItem::Mark::line});
    legend.push_back({kRed, "mean -+ 3 sigma", LegendItem::Mark::dashed});
  }
  for (std::size_t i = 0; i < n; ++i) {
    const auto& p = points[i];
    s += fmt::format("<circle cx=\"{:.1f}\" cy=\"{:.1f}\" r=\"2.5\" fill=\"{}\"{}><title>{}</title></circle>\n",
                     plot.x(static_cast<double>(i + 1)), plot.y(p.value), p.out ? kRed : kBlue, p.out ? " class=\"out\"" : "",
                     html_escape(p.tooltip));
  }
  s += plot.legend(legend);
  return s + "</svg>\n";
}

}  // namespace compass::rig
