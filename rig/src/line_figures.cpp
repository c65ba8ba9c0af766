// The line view's figures: see line_figures.hpp.
#include "line_figures.hpp"

#include <algorithm>
#include <cmath>
#include <ctime>
#include <map>
#include <string_view>
#include <tuple>

#include <Eigen/Dense>
#include <nlohmann/json.hpp>

namespace compass::rig {

bool is_certified(const db::LineRun& run) { return run.certificate && run.certificate->source == db::Source::run; }

std::int64_t run_time_utc_ms(const db::LineRun& run) { return run.ended_utc_ms.value_or(run.started_utc_ms); }

double misalignment_angle_deg(const std::array<double, 9>& m) {
  Eigen::Matrix3d q;
  q << m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8];
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(q, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Matrix3d r = svd.matrixU() * svd.matrixV().transpose();
  if (r.determinant() < 0) {  // a reflection: the nearest rotation flips the weakest direction
    Eigen::Matrix3d d = Eigen::Matrix3d::Identity();
    d(2, 2) = -1;
    r = svd.matrixU() * d * svd.matrixV().transpose();
  }
  const double c = std::clamp((r.trace() - 1.0) / 2.0, -1.0, 1.0);
  return std::acos(c) * 180.0 / M_PI;
}

std::string utc_day(std::int64_t utc_ms) {
  const std::time_t t = static_cast<std::time_t>(utc_ms / 1000);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[16];
  std::strftime(buf, sizeof buf, "%Y-%m-%d", &tm);
  return buf;
}

namespace {

struct Order {
  bool operator()(const db::LineRun* a, const db::LineRun* b) const {
    return std::tuple(run_time_utc_ms(*a), a->store_id, a->run_id) < std::tuple(run_time_utc_ms(*b), b->store_id, b->run_id);
  }
};

void count(YieldFigures& g, const db::LineRun& r, bool first) {
  if (db::is_final(r.state)) ++g.runs_ended;
  if (!is_certified(r)) return;
  const bool pass = r.certificate->verdict == db::Verdict::pass;
  ++g.certified;
  g.passed += pass;
  g.marginal += std::string_view(db::grade(*r.certificate)) == "marginal";
  if (first) {
    ++g.first_runs;
    g.first_passed += pass;
  } else {
    ++g.retests;
  }
}

}  // namespace

LineFigures line_figures(const db::LineData& data, int baseline_runs) {
  LineFigures f;
  f.line.key = "line";
  std::vector<const db::LineRun*> runs;
  for (const auto& r : data.runs) runs.push_back(&r);
  std::stable_sort(runs.begin(), runs.end(), Order{});

  // Each unit's first and latest certified run, line-wide.
  std::map<std::string, const db::LineRun*> first, latest;
  for (const auto* r : runs) {
    if (!is_certified(*r)) continue;
    first.emplace(r->unit_serial, r);
    latest[r->unit_serial] = r;
  }
  f.units_certified = static_cast<int>(latest.size());
  for (const auto& [serial, r] : latest) f.units_passed += r->certificate->verdict == db::Verdict::pass;

  std::map<std::string, YieldFigures> stations, days;
  std::map<std::string, RunChart> charts;
  for (const auto* r : runs) {
    const bool is_first = is_certified(*r) && first.at(r->unit_serial) == r;
    count(f.line, *r, is_first);
    auto& s = stations[r->station_id];
    s.key = r->station_id;
    count(s, *r, is_first);
    if (db::is_final(r->state) || is_certified(*r)) {
      const std::string day = utc_day(run_time_utc_ms(*r));
      auto& d = days[day];
      d.key = day;
      count(d, *r, is_first);
    }
    if (!is_certified(*r)) continue;
    const auto& cert = *r->certificate;
    auto& dist = f.distributions;
    dist.peak_error_deg.push_back(cert.peak_error_deg);
    dist.largest_limit_deg = std::max(dist.largest_limit_deg, cert.limit_deg);
    if (r->calibration) {
      const auto& o = r->calibration->mag_offset_uT;
      dist.hard_iron_uT.push_back(std::sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]));
      dist.misalignment_deg.push_back(misalignment_angle_deg(r->calibration->mag_matrix));
      const auto q = nlohmann::json::parse(r->calibration->quality_json, nullptr, false);
      if (q.is_object() && q.contains("mag_residual_rms") && q["mag_residual_rms"].is_number())
        dist.mag_residual_rms.push_back(q["mag_residual_rms"].get<double>());
    }
    auto& chart = charts[r->station_id];
    chart.station_id = r->station_id;
    chart.points.push_back({run_time_utc_ms(*r), cert.peak_error_deg, r->unit_serial, false});
  }
  for (auto& [key, s] : stations) f.stations.push_back(s);
  for (auto& [key, d] : days) f.days.push_back(d);
  for (auto& [key, chart] : charts) {
    const int n = static_cast<int>(chart.points.size());
    chart.baseline = std::min(n, baseline_runs);
    if (chart.baseline >= kMinBaselineRuns) {
      double sum = 0.0;
      for (int i = 0; i < chart.baseline; ++i) sum += chart.points[static_cast<std::size_t>(i)].peak_error_deg;
      const double mean = sum / chart.baseline;
      double ss = 0.0;
      for (int i = 0; i < chart.baseline; ++i) {
        const double e = chart.points[static_cast<std::size_t>(i)].peak_error_deg - mean;
        ss += e * e;
      }
      const double sigma = std::sqrt(ss / (chart.baseline - 1));
      chart.mean_deg = mean;
      chart.sigma_deg = sigma;
      chart.lower_limit_deg = mean - 3.0 * sigma;
      chart.upper_limit_deg = mean + 3.0 * sigma;
      for (auto& p : chart.points) {
        p.out_of_limits = p.peak_error_deg > *chart.upper_limit_deg || p.peak_error_deg < *chart.lower_limit_deg;
        chart.out_of_limits += p.out_of_limits;
      }
    }
    f.charts.push_back(std::move(chart));
  }
  return f;
}

}  // namespace compass::rig
