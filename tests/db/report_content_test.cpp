// The unit report of real simulated runs (compass-rig demo, twice for one unit, the second
// signed, then a replay with another method): the before-and-after charts hold one plot per
// sweep and method with each position's mean and sample spread as the store's samples give
// them, the out-of-limit points are the ones beyond the limit, the retest history and the
// equipment are those the store recorded, the signature's fingerprint and the store's absolute
// path are shown, the page prints with repeated headers, page numbers and a sign-off block, and
// two renders of the same store are byte-identical. Also the chart toolkit's ticks and bins.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <limits>
#include <optional>
#include <random>
#include <regex>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <Eigen/Core>
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <toml++/toml.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/heading.hpp"
#include "recorded_unit.hpp"
#include "report_charts.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

std::size_t count_of(const std::string& text, const std::string& what) {
  std::size_t n = 0;
  for (auto at = text.find(what); at != std::string::npos; at = text.find(what, at + what.size())) ++n;
  return n;
}

/// The <svg ...>...</svg> elements of a page whose opening tag contains `marker`.
std::vector<std::string> svgs_with(const std::string& html, const std::string& marker) {
  std::vector<std::string> out;
  for (auto at = html.find("<svg "); at != std::string::npos; at = html.find("<svg ", at + 1)) {
    const auto tag_end = html.find('>', at);
    const auto end = html.find("</svg>", at);
    if (html.substr(at, tag_end - at).find(marker) != std::string::npos) out.push_back(html.substr(at, end - at));
  }
  return out;
}

calib::MagCalibration mag_of(const Calibration& c) {
  calib::MagCalibration m;
  m.matrix = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(c.mag_matrix.data());
  m.offset_uT = Eigen::Vector3d(c.mag_offset_uT[0], c.mag_offset_uT[1], c.mag_offset_uT[2]);
  return m;
}
calib::AccelCalibration accel_of(const Calibration& c) {
  calib::AccelCalibration a;
  a.matrix = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(c.accel_matrix.data());
  a.offset_mps2 = Eigen::Vector3d(c.accel_offset_mps2[0], c.accel_offset_mps2[1], c.accel_offset_mps2[2]);
  return a;
}

/// One position's errors as the store's samples give them, with calibration (mag, accel).
struct Expected {
  double mean = 0, lo = 0, hi = 0;
  std::size_t n = 0;
};
Expected expected_errors(const Position& p, double north_offset_deg, const calib::MagCalibration& mag,
                         const calib::AccelCalibration& accel) {
  std::vector<calib::Sample> samples;
  for (const auto& s : p.samples) {
    calib::Sample c;
    c.mag_raw_uT = {s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2]};
    c.accel_raw_mps2 = {s.accel_raw_mps2[0], s.accel_raw_mps2[1], s.accel_raw_mps2[2]};
    c.truth = calib::Attitude{calib::wrap_deg_360(p.truth_heading_deg + north_offset_deg), p.truth_pitch_deg, p.truth_roll_deg};
    c.position_index = p.index;
    samples.push_back(c);
  }
  Expected e;
  double sum = 0;
  for (const auto& err : calib::heading_errors_deg(mag, accel, samples, 0.0)) {
    if (!err) continue;
    e.lo = e.n == 0 ? *err : std::min(e.lo, *err);
    e.hi = e.n == 0 ? *err : std::max(e.hi, *err);
    sum += *err;
    ++e.n;
  }
  if (e.n > 0) e.mean = sum / static_cast<double>(e.n);
  return e;
}

class ReportOfSimulatedRuns : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new test::TempDir();
    file_ = dir_->path() / "line.db";
    const auto key = dir_->path() / "st";
    ASSERT_EQ(cli({"keygen", "--out", key.string()}).exit_code, 0);
    for (const bool sign : {false, true}) {
      std::vector<std::string> args = {"demo", "--db", file_.string(), "--unit", kSerial, "--time-scale", "200", "-q"};
      if (sign) {
        args.push_back("--signing-key");
        args.push_back(key.string() + ".key");
      }
      const auto r = cli(args);
      ASSERT_EQ(r.exit_code, 0) << r.err;
    }
    const auto r = cli({"replay", "--db", file_.string(), "--unit", kSerial, "--method", "ellipsoid"});
    ASSERT_EQ(r.exit_code, 0) << r.err;
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }

  static std::string report(const std::vector<std::string>& extra, const std::string& name = "report.html") {
    const auto out = dir_->path() / name;
    std::vector<std::string> args = {"report", "--db", file_.string(), "--output", out.string()};
    args.insert(args.end(), extra.begin(), extra.end());
    const auto r = cli(args);
    EXPECT_EQ(r.exit_code, 0) << r.err;
    return test::read_bytes(out);
  }

  static constexpr const char* kSerial = "SIM-0777";
  static inline test::TempDir* dir_ = nullptr;
  static inline std::filesystem::path file_;
};

TEST_F(ReportOfSimulatedRuns, OnePlotPerSweepAndMethodWithTheStoresMeansSpreadsAndOutOfLimitPoints) {
  const std::string html = report({"--unit", kSerial});
  auto store = RunStore::open_read_only(file_);
  const auto run = store.latest_run(kSerial, RunState::completed);
  ASSERT_TRUE(run);
  const auto certificate = store.run_certificate(run->id);
  ASSERT_TRUE(certificate);
  const auto verification = store.positions(run->id, Phase::verification);
  ASSERT_FALSE(verification.empty());

  // The methods: raw readings, the certificate's calibration, the replay's.
  struct Method {
    std::string label_start;
    calib::MagCalibration mag;
    calib::AccelCalibration accel;
  };
  std::vector<Method> methods = {{"uncalibrated", {}, {}}};
  const auto own = store.calibration(certificate->calibration_id);
  ASSERT_TRUE(own);
  methods.push_back({"calibration: " + own->method, mag_of(*own), accel_of(*own)});
  for (const auto& c : store.certificates(run->id))
    if (c.source == Source::replay) {
      const auto cal = store.calibration(c.calibration_id);
      ASSERT_TRUE(cal);
      EXPECT_EQ(cal->method, "ellipsoid");
      methods.push_back({"replay 1: " + cal->method, mag_of(*cal), accel_of(*cal)});
    }
  ASSERT_EQ(methods.size(), 3u);

  // The rings of the verification schedule, from the stored truth.
  std::vector<std::pair<long, long>> rings;
  for (const auto& p : verification) {
    const std::pair<long, long> k{std::lround(p.truth_pitch_deg), std::lround(p.truth_roll_deg)};
    if (std::find(rings.begin(), rings.end(), k) == rings.end()) rings.push_back(k);
  }
  ASSERT_EQ(rings.size(), 3u);  // level36+tilt30: level, +30, -30

  const auto charts = svgs_with(html, "chart sweep");
  ASSERT_EQ(charts.size(), rings.size() * methods.size());
  std::size_t chart = 0;
  int out_expected = 0, out_drawn = 0;
  for (const auto& m : methods) {
    for (const auto& ring : rings) {
      const std::string& svg = charts[chart++];
      EXPECT_NE(svg.find(m.label_start), std::string::npos) << svg.substr(0, 400);
      std::size_t positions = 0;
      for (const auto& p : verification) {
        if (std::pair<long, long>{std::lround(p.truth_pitch_deg), std::lround(p.truth_roll_deg)} != ring) continue;
        const Expected e = expected_errors(p, run->north_offset_deg, m.mag, m.accel);
        ASSERT_GT(e.n, 0u);
        ++positions;
        const std::string point = fmt::format("position {}: heading {:.2f} deg, error mean {:+.4f}, samples {:+.4f} .. {:+.4f} deg ({})",
                                              p.index + 1, p.truth_heading_deg, e.mean, e.lo, e.hi, e.n);
        EXPECT_NE(svg.find(point), std::string::npos) << m.label_start << ": " << point;
        const double limit = certificate->limit_deg;
        out_expected += std::abs(e.mean) > limit || std::abs(e.lo) > limit || std::abs(e.hi) > limit;
      }
      EXPECT_EQ(count_of(svg, "<title>position "), positions);
      out_drawn += static_cast<int>(count_of(svg, "<circle class=\"out\""));
    }
  }
  EXPECT_EQ(out_drawn, out_expected);
  // The raw readings are degrees off everywhere; the certificate's calibration passed.
  EXPECT_GE(out_expected, static_cast<int>(verification.size()) / 2);
  for (std::size_t k = rings.size(); k < 2 * rings.size(); ++k) EXPECT_EQ(count_of(charts[k], "class=\"out\""), 0u);

  // Ellipse to circle: the three planes, raw and calibrated.
  const auto planes = svgs_with(html, "chart plane");
  ASSERT_EQ(planes.size(), 3u);
  for (const char* plane : {"xy plane", "xz plane", "yz plane"}) EXPECT_NE(html.find(plane), std::string::npos);
  for (const auto& svg : planes) EXPECT_EQ(count_of(svg, "<path class=\"series\""), 2u);
}

TEST_F(ReportOfSimulatedRuns, RetestHistoryEquipmentSignatureAndStorePathComeFromTheStore) {
  const std::string html = report({"--unit", kSerial});
  auto store = RunStore::open_read_only(file_);
  const auto runs = store.runs(kSerial);
  ASSERT_EQ(runs.size(), 2u);
  EXPECT_EQ(count_of(html, "<tr class=\"history-run"), runs.size());
  const RunId shown = store.latest_run(kSerial, RunState::completed)->id;
  for (const auto& r : runs) {
    const auto c = store.run_certificate(r.id);
    ASSERT_TRUE(c);
    const std::string grade = db::grade(*c);
    const auto at = html.find(fmt::format("data-run=\"{}\"", r.id));
    ASSERT_NE(at, std::string::npos);
    const std::string tr = html.substr(at, html.find("</tr>", at) - at);
    EXPECT_NE(tr.find(fmt::format("<td class=\"{}\">", grade)), std::string::npos) << tr;
    EXPECT_NE(tr.find(fmt::format("{:.4f}", c->peak_error_deg)), std::string::npos) << tr;
    EXPECT_NE(tr.find("<td>" + r.station_id + "</td>"), std::string::npos) << tr;
    if (r.id == shown) EXPECT_NE(tr.find("this report"), std::string::npos) << tr;
    else EXPECT_NE(tr.find(fmt::format("<a href=\"{}-run{}.html\">", kSerial, r.id)), std::string::npos) << tr;
  }

  // The equipment as the run's recorded configuration names it.
  const auto run = store.run(shown);
  const toml::table config = toml::parse(run->config_text);
  EXPECT_NE(html.find(fmt::format("Modbus TCP at {}:{}, unit id {}", *config["turntable"]["host"].value<std::string>(),
                                  *config["turntable"]["port"].value<int>(), *config["turntable"]["unit_id"].value<int>())),
            std::string::npos);
  EXPECT_NE(html.find(fmt::format("Modbus TCP at {}:{}, unit id {}, {} counts per revolution",
                                  *config["encoder"]["host"].value<std::string>(), *config["encoder"]["port"].value<int>(),
                                  *config["encoder"]["unit_id"].value<int>(), *config["encoder"]["counts_per_rev"].value<std::int64_t>())),
            std::string::npos);
  EXPECT_NE(html.find("<code>" + *config["compass"]["port"].value<std::string>() + "</code>"), std::string::npos);
  EXPECT_NE(html.find("<th>station</th><td>" + run->station_id), std::string::npos);

  // Signed: the fingerprint the store holds; the store by its absolute path.
  const auto certificate = store.run_certificate(shown);
  ASSERT_TRUE(certificate && certificate->key_fingerprint);
  EXPECT_NE(html.find("key fingerprint</th><td><code>" + *certificate->key_fingerprint + "</code>"), std::string::npos);
  EXPECT_NE(html.find("<code>" + std::filesystem::absolute(file_).lexically_normal().string() + "</code>"), std::string::npos);
  EXPECT_NE(html.find(store.store_id()), std::string::npos);

  // The first run was not signed, and its page says so.
  const std::string first = report({"--unit", kSerial, "--run", std::to_string(runs.front().id)}, "first.html");
  EXPECT_NE(first.find("<th>signed</th><td><span class=\"bad\">no</span>"), std::string::npos);
  EXPECT_NE(first.find(fmt::format("<a href=\"{}-run{}.html\">", kSerial, shown)), std::string::npos);
}

/// Waits until the wall clock's second has changed (a page stamped with the render time would
/// then differ).
void wait_for_the_next_second() {
  using namespace std::chrono;
  const auto start = time_point_cast<seconds>(system_clock::now());
  while (time_point_cast<seconds>(system_clock::now()) == start) std::this_thread::sleep_for(milliseconds(10));
}

TEST_F(ReportOfSimulatedRuns, TwoRendersOfTheSameStoreAreByteIdentical) {
  const std::string unit = report({"--unit", kSerial}, "a.html");
  const std::string line = report({}, "line-a.html");
  wait_for_the_next_second();
  EXPECT_EQ(unit, report({"--unit", kSerial}, "b.html"));
  EXPECT_EQ(line, report({}, "line-b.html"));
}

TEST_F(ReportOfSimulatedRuns, EveryChartHasAxisTitlesAndALegendAndThePagePrints) {
  for (const auto& html : {report({"--unit", kSerial}), report({}, "line.html")}) {
    const auto charts = svgs_with(html, "class=\"chart");
    ASSERT_GE(charts.size(), 3u);
    for (const auto& svg : charts) {
      EXPECT_EQ(count_of(svg, "class=\"axis-title\""), 2u) << svg.substr(0, 300);
      EXPECT_EQ(count_of(svg, "<g class=\"legend\">"), 1u) << svg.substr(0, 300);
    }
    EXPECT_NE(html.find("@media print"), std::string::npos);
    EXPECT_NE(html.find("thead { display: table-header-group; }"), std::string::npos);
    EXPECT_NE(html.find("print-color-adjust: exact"), std::string::npos);
    EXPECT_NE(html.find("counter(page)"), std::string::npos);
  }
  const std::string unit = report({"--unit", kSerial});
  auto store = RunStore::open_read_only(file_);
  const auto run = store.latest_run(kSerial, RunState::completed);
  EXPECT_NE(unit.find(fmt::format("@top-left {{ content: \"compass unit {}, run {}: PASS\"", kSerial, run->id)), std::string::npos);
  EXPECT_NE(unit.find("<th>reviewed by (name)</th><th>signature</th><th>date</th>"), std::string::npos);
  // The peak errors' histogram has a bin edge at the limit.
  const auto histogram = svgs_with(report({}, "line.html"), "id=\"peak-errors\"");
  ASSERT_EQ(histogram.size(), 1u);
  EXPECT_NE(histogram[0].find(fmt::format(" .. {:.4g}: ", run->max_heading_error_deg)), std::string::npos);
}

TEST(ReportCharts, NiceTicksAreOneTwoOrFiveTimesAPowerOfTenAndCoverTheRange) {
  std::mt19937_64 rng(15);
  std::uniform_real_distribution<double> exponent(-4, 4), unit(-1, 1);
  for (int i = 0; i < 2000; ++i) {
    const double scale = std::pow(10.0, exponent(rng));
    double lo = unit(rng) * scale, hi = unit(rng) * scale;
    if (lo > hi) std::swap(lo, hi);
    const rig::Ticks t = rig::nice_ticks(lo, hi, 5);
    ASSERT_GE(t.values.size(), 2u);
    const double mantissa = t.step / std::pow(10.0, std::floor(std::log10(t.step) + 1e-12));
    EXPECT_TRUE(std::abs(mantissa - 1) < 1e-6 || std::abs(mantissa - 2) < 1e-6 || std::abs(mantissa - 5) < 1e-6) << t.step;
    EXPECT_LE(t.values.front(), lo + 1e-12 * scale);
    EXPECT_GE(t.values.back(), hi - 1e-12 * scale);
    EXPECT_LE(t.values.size(), 13u);
    for (double v : t.values) EXPECT_NEAR(std::remainder(v, t.step), 0.0, 1e-9 * t.step) << v << " step " << t.step;
  }
  EXPECT_EQ(rig::tick_label(0.25, 0.05), "0.25");
  EXPECT_EQ(rig::tick_label(-1e-17, 0.5), "0.0");
  EXPECT_EQ(rig::tick_label(150, 50), "150");
}

TEST(ReportCharts, HistogramBinsHaveAnEdgeAtTheLimit) {
  std::mt19937_64 rng(16);
  std::uniform_real_distribution<double> limit_of(0.05, 5.0), frac(0, 3);
  for (int i = 0; i < 500; ++i) {
    const double limit = limit_of(rng);
    std::vector<double> values;
    for (int k = 0; k < 30; ++k) values.push_back(frac(rng) * limit);
    const auto edges = rig::histogram_edges(values, limit);
    ASSERT_GE(edges.size(), 2u);
    EXPECT_TRUE(std::any_of(edges.begin(), edges.end(), [&](double e) { return std::abs(e - limit) < 1e-9 * limit; })) << limit;
    EXPECT_GE(edges.back(), *std::max_element(values.begin(), values.end()));
    EXPECT_LE(edges.size(), 61u);
  }
}

std::size_t occurrences(const std::string& text, const std::string& what) {
  std::size_t n = 0;
  for (std::size_t at = text.find(what); at != std::string::npos; at = text.find(what, at + 1)) ++n;
  return n;
}

// A tiny limit under a huge peak once asked for limit/k wide bins up to the peak (17,900 of them
// for a limit of 0.01 and a peak of 179); the bins stay bounded and the limit stays an edge.
TEST(ReportCharts, HistogramBinsStayFewUnderATinyLimitAndAHugePeak) {
  std::mt19937_64 rng(17);
  std::uniform_real_distribution<double> log_limit(-6, 0), log_peak(0, 12);
  for (int i = 0; i < 300; ++i) {
    const double limit = std::pow(10.0, log_limit(rng));
    const double peak = std::pow(10.0, log_peak(rng));
    const std::vector<double> values = {0.0, 0.5 * limit, limit, 2 * limit, peak};
    const auto edges = rig::histogram_edges(values, limit);
    ASSERT_GE(edges.size(), 2u);
    EXPECT_LE(edges.size(), 201u) << limit << " " << peak;
    EXPECT_TRUE(std::any_of(edges.begin(), edges.end(), [&](double e) { return std::abs(e - limit) < 1e-9 * limit; }))
        << limit << " " << peak;
    EXPECT_GE(edges.back(), peak);
    EXPECT_TRUE(std::is_sorted(edges.begin(), edges.end()));
    EXPECT_EQ(std::adjacent_find(edges.begin(), edges.end()), edges.end());
  }
  const std::string svg = rig::histogram_svg({0.005, 0.02, 179.0}, 0.01, "peak error (deg)", "units", "h");
  EXPECT_LE(occurrences(svg, "<rect class=\"bin"), 200u);
  EXPECT_EQ(occurrences(svg, "<title>0 .. 0.01: 1 units</title>"), 1u) << svg.substr(0, 4000);
}

TEST(ReportCharts, HistogramOfInfiniteAndNaNValuesIsFinite) {
  const double inf = std::numeric_limits<double>::infinity(), nan = std::numeric_limits<double>::quiet_NaN();
  for (const std::optional<double> limit : {std::optional<double>(0.5), std::optional<double>(), std::optional<double>(inf),
                                            std::optional<double>(nan)}) {
    for (const std::vector<double>& values : {std::vector<double>{inf}, std::vector<double>{nan}, std::vector<double>{0.1, inf, nan, 0.7},
                                              std::vector<double>{-inf, 0.2}}) {
      const auto edges = rig::histogram_edges(values, limit);
      ASSERT_GE(edges.size(), 2u);
      EXPECT_LE(edges.size(), 201u);
      for (double e : edges) EXPECT_TRUE(std::isfinite(e));
      const std::string svg = rig::histogram_svg(values, limit, "peak error (deg)", "units", "h");
      EXPECT_FALSE(std::regex_search(svg, std::regex("[\"> ]-?(inf|nan)"))) << svg;
      // Every finite or infinite value is counted once; a NaN in none.
      std::size_t counted = 0;
      const std::regex bin_title("<title>[^<]* \\.\\. [^<]*: ([0-9]+) units</title>");
      for (auto m = std::sregex_iterator(svg.begin(), svg.end(), bin_title); m != std::sregex_iterator(); ++m)
        counted += std::stoul((*m)[1].str());
      EXPECT_EQ(counted, static_cast<std::size_t>(std::count_if(values.begin(), values.end(), [](double v) { return !std::isnan(v); })));
    }
  }
}

}  // namespace
}  // namespace compass::db
