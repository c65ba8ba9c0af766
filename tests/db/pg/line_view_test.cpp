// The line view, verify and export from the line store: the figures checked against the
// station stores (computed here independently, from the stores' own readers), the same figures
// for a single station store, a drifting fixture that shows on its run chart, the unit page,
// verify finding a changed sample, and the certified units CSV for a MES.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <ctime>
#include <map>
#include <set>
#include <sstream>
#include <tuple>

#include <fmt/format.h>

#include "line_figures.hpp"
#include "line_store_support.hpp"
#include "recorded_unit.hpp"

namespace compass::db {
namespace {

using test::UnitRun;
constexpr std::int64_t kDay = 86'400'000;
constexpr std::int64_t kDay0 = 1'765'000'000'000;  // 2025-12-06 05:46:40 UTC

/// Independent figures of one group: runs ended, certified, passed, first runs, first passed.
using Counts = std::tuple<int, int, int, int, int>;

struct Expected {
  std::map<std::string, Counts> stations, days;
  Counts line{};
};

struct StationRun {
  std::string store_id, station, serial;
  RunId run = 0;
  std::int64_t time = 0;
  RunState state{};
  std::optional<Certificate> own;
};

std::vector<StationRun> runs_of(const std::vector<std::filesystem::path>& stores) {
  std::vector<StationRun> out;
  for (const auto& f : stores) {
    const auto s = RunStore::open_read_only(f);
    for (const auto& r : s.runs())
      out.push_back({s.store_id(), r.station_id, r.unit_serial, r.id, r.ended_utc_ms.value_or(r.started_utc_ms), r.state,
                     s.run_certificate(r.id)});
  }
  return out;
}

std::string day_of(std::int64_t ms) {
  const std::time_t t = static_cast<std::time_t>(ms / 1000);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char b[16];
  std::strftime(b, sizeof b, "%Y-%m-%d", &tm);
  return b;
}

Expected expected_from(const std::vector<StationRun>& runs) {
  // A unit's first certified run: the earliest by end time (then store, run id).
  std::map<std::string, std::tuple<std::int64_t, std::string, RunId>> first;
  for (const auto& r : runs)
    if (r.own) {
      const auto key = std::tuple(r.time, r.store_id, r.run);
      auto it = first.find(r.serial);
      if (it == first.end() || key < it->second) first[r.serial] = key;
    }
  Expected e;
  auto add = [](Counts& c, const StationRun& r, bool is_first) {
    auto& [ended, certified, passed, firsts, first_passed] = c;
    if (is_final(r.state)) ++ended;
    if (!r.own) return;
    const bool pass = r.own->verdict == Verdict::pass;
    ++certified;
    passed += pass;
    if (is_first) {
      ++firsts;
      first_passed += pass;
    }
  };
  for (const auto& r : runs) {
    const bool is_first = r.own && first[r.serial] == std::tuple(r.time, r.store_id, r.run);
    add(e.line, r, is_first);
    add(e.stations[r.station], r, is_first);
    if (is_final(r.state) || r.own) add(e.days[day_of(r.time)], r, is_first);
  }
  return e;
}

Counts counts_of(const rig::YieldFigures& g) {
  return {g.runs_ended, g.certified, g.passed, g.first_runs, g.first_passed};
}

class LineView : public ::testing::Test {
 protected:
  // The station stores and their sync are made once for the suite (recording 72 runs takes
  // most of the time on a busy machine) into a template database; each test gets a copy of it
  // (CREATE DATABASE ... TEMPLATE), so that one changing its line store leaves the others' alone.
  // The station stores themselves are only read by the tests.
  static void SetUpTestSuite() {
    if (!test::postgres_unavailable().empty()) return;
    dir_ = new test::TempDir;
    // st1 steady, st2 drifting after its baseline, st3 retests units that failed at st1.
    std::mt19937 rng(7);
    std::normal_distribution<double> noise(0.0, 0.01);
    for (int s = 1; s <= 3; ++s) {
      const std::string station = "st" + std::to_string(s);
      stores_.push_back(*dir_ / (station + ".db"));
      auto store = RunStore::open(stores_.back());
      const int runs = s == 3 ? 4 : 34;
      for (int k = 0; k < runs; ++k) {
        UnitRun u;
        u.seed = static_cast<std::uint64_t>(100 * s + k);
        u.samples_per_position = 1;
        u.signed_certificate = k % 4 == 0;
        if (s == 3) {
          u.serial = "st1-" + std::to_string(3 * k + 2);  // the units st1 failed
          u.peak_error_deg = 0.25;
        } else {
          u.serial = station + "-" + std::to_string(k);
          double drift = s == 2 && k >= 28 ? 0.05 * (k - 27) : 0.0;
          u.peak_error_deg = 0.2 + noise(rng) + drift;
          if (s == 1 && k % 3 == 2) {
            u.verdict = Verdict::fail;
            u.peak_error_deg = 0.2 + noise(rng);  // failed on another criterion: the chart stays steady
          }
        }
        u.mag_offset_uT = {1.0 * s, 0.5 * k, -2.0};
        const RunId run = test::record_station_run(store, station, u);
        // Three days; st3's retests come after st1's runs.
        ended_[{station, run}] = kDay0 + (s == 3 ? 2 * kDay + k * 60'000 : (k / 12) * kDay + k * 60'000);
      }
      if (s == 1) test::record_unfinished_run(store, station, "st1-WIP", RunState::running);
    }
    for (const auto& [key, t] : ended_) test::set_ended(*dir_ / (key.first + ".db"), key.second, t);
    test::shared_server().exec("postgres", "CREATE DATABASE " + std::string(kTemplate));
    pg::Replicator replicator(test::shared_server().conninfo(kTemplate));
    for (const auto& f : stores_) replicator.sync_once(f);
    synced_ = true;
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }
  void SetUp() override {
    COMPASS_REQUIRE_POSTGRES();
    ASSERT_TRUE(synced_) << "the suite's station stores were not made and synced";
    // The suite's sync has disconnected, but its server process may still be on its way out:
    // the copy waits for that (PostgreSQL itself waits 5 s, a busy machine may need longer).
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    for (;;) {
      try {
        conninfo_ = test::shared_server().create_database(kTemplate);
        break;
      } catch (const std::runtime_error& e) {
        if (std::string(e.what()).find("is being accessed by other users") == std::string::npos ||
            std::chrono::steady_clock::now() > deadline)
          throw;
      }
    }
  }
  const test::TempDir& dir() const { return *dir_; }

  static inline test::TempDir* dir_ = nullptr;
  static constexpr const char* kTemplate = "line_view_template";
  static inline bool synced_ = false;
  static inline std::vector<std::filesystem::path> stores_;
  static inline std::map<std::pair<std::string, RunId>, std::int64_t> ended_;
  std::string conninfo_;
};

TEST_F(LineView, FiguresFromTheLineStoreAreThoseOfTheStationStores) {
  const auto line = pg::LineStore::connect(conninfo_);
  const auto data = line.line_data();
  const auto f = rig::line_figures(data);
  // Nothing unfinished reaches the line store; the rest matches group by group.
  auto all = runs_of(stores_);
  std::erase_if(all, [](const StationRun& r) { return !is_final(r.state); });
  const Expected finished = expected_from(all);
  EXPECT_EQ(counts_of(f.line), finished.line);
  ASSERT_EQ(f.stations.size(), finished.stations.size());
  for (const auto& g : f.stations) EXPECT_EQ(counts_of(g), finished.stations.at(g.key)) << g.key;
  ASSERT_EQ(f.days.size(), 3u);
  for (const auto& g : f.days) EXPECT_EQ(counts_of(g), finished.days.at(g.key)) << g.key;
  // The retests: st3's four runs are all second runs of units first certified at st1.
  EXPECT_EQ(f.stations[2].retests, 4);
  EXPECT_EQ(f.stations[2].first_runs, 0);
  EXPECT_EQ(f.line.retests, 4);
  EXPECT_EQ(f.units_certified, 68);
  EXPECT_EQ(f.units_passed, 68 - 11 + 4);  // st1 failed 11, st3 passed 4 of them on retest
  // Distributions: one value per certified run, the hard-iron magnitude as stored.
  EXPECT_EQ(f.distributions.peak_error_deg.size(), 72u);
  std::multiset<long> got, want;
  for (double v : f.distributions.hard_iron_uT) got.insert(std::lround(v * 1e6));
  for (const auto& file : stores_) {
    const auto s = RunStore::open_read_only(file);
    for (const auto& r : s.runs())
      if (auto c = s.run_calibration(r.id); c && s.run_certificate(r.id)) {
        const auto& o = c->mag_offset_uT;
        want.insert(std::lround(std::sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]) * 1e6));
      }
  }
  EXPECT_EQ(got, want);
  for (double a : f.distributions.misalignment_deg) EXPECT_NEAR(a, 2.0, 1e-6);
  EXPECT_EQ(f.distributions.mag_residual_rms.size(), 72u);
}

TEST_F(LineView, OneStationStoreGivesItsOwnFiguresByTheSameCode) {
  for (const auto& file : stores_) {
    const auto store = RunStore::open_read_only(file);
    const auto f = rig::line_figures(read_line_data(store, file.string(), false));
    const Expected e = expected_from(runs_of({file}));
    EXPECT_EQ(counts_of(f.line), e.line) << file;
    for (const auto& g : f.days) EXPECT_EQ(counts_of(g), e.days.at(g.key)) << file << " " << g.key;
  }
  // st1's own row is the same in its store's view and in the line's (its units were first
  // certified there either way).
  const auto line_html = cli({"report", "--pg", conninfo_, "--output", "-"});
  const auto st1_html = cli({"report", "--db", stores_[0].string(), "--output", "-"});
  ASSERT_EQ(line_html.exit_code, 0) << line_html.err;
  ASSERT_EQ(st1_html.exit_code, 0) << st1_html.err;
  auto station_row = [](const std::string& html, const std::string& station) {
    const auto at = html.find("<tr class=\"station\" data-key=\"" + station + "\">");
    return at == std::string::npos ? std::string("(none)") : html.substr(at, html.find("</tr>", at) - at);
  };
  EXPECT_EQ(station_row(line_html.out, "st1"), station_row(st1_html.out, "st1"));
  EXPECT_NE(station_row(line_html.out, "st1").find("<td class=\"num\">34</td>"), std::string::npos)
      << station_row(line_html.out, "st1");
}

TEST_F(LineView, ADriftingFixtureShowsBeyondItsControlLimitsAndASteadyOneDoesNot) {
  const auto f = rig::line_figures(pg::LineStore::connect(conninfo_).line_data());
  ASSERT_EQ(f.charts.size(), 3u);
  const auto& steady = f.charts[0];
  const auto& drifting = f.charts[1];
  EXPECT_EQ(steady.station_id, "st1");
  EXPECT_EQ(drifting.station_id, "st2");
  EXPECT_EQ(drifting.baseline, rig::kBaselineRuns);
  ASSERT_TRUE(drifting.upper_limit_deg);
  // Baseline limits as defined, from st2's own store: mean -+ 3 sample standard deviations of
  // the peak errors of its first 25 certified runs in time order (its runs end in id order).
  const auto st2 = RunStore::open_read_only(stores_[1]);
  std::vector<double> peaks;
  for (const db::Run& r : st2.runs())
    if (const auto c = st2.run_certificate(r.id)) peaks.push_back(c->peak_error_deg);
  ASSERT_EQ(peaks.size(), 34u);
  ASSERT_EQ(drifting.points.size(), peaks.size());
  double sum = 0, ss = 0;
  for (int i = 0; i < 25; ++i) sum += peaks[static_cast<std::size_t>(i)];
  const double mean = sum / 25;
  for (int i = 0; i < 25; ++i) ss += std::pow(peaks[static_cast<std::size_t>(i)] - mean, 2);
  const double sigma = std::sqrt(ss / 24);
  ASSERT_TRUE(drifting.mean_deg && drifting.lower_limit_deg);
  EXPECT_NEAR(*drifting.mean_deg, mean, 1e-12);
  EXPECT_NEAR(*drifting.upper_limit_deg, mean + 3 * sigma, 1e-12);
  EXPECT_NEAR(*drifting.lower_limit_deg, mean - 3 * sigma, 1e-12);
  int beyond = 0;
  for (std::size_t i = 0; i < peaks.size(); ++i) {
    const bool out = peaks[i] > mean + 3 * sigma || peaks[i] < mean - 3 * sigma;
    beyond += out;
    EXPECT_EQ(drifting.points[i].out_of_limits, out) << i;
    EXPECT_EQ(drifting.points[i].peak_error_deg, peaks[i]) << i;
  }
  EXPECT_EQ(drifting.out_of_limits, beyond);
  EXPECT_GE(drifting.out_of_limits, 4);
  for (std::size_t i = 0; i < 28; ++i) EXPECT_FALSE(drifting.points[i].out_of_limits) << i;
  EXPECT_TRUE(drifting.points.back().out_of_limits);
  EXPECT_EQ(steady.out_of_limits, 0);
  EXPECT_FALSE(f.charts[2].mean_deg.has_value());  // st3: 4 runs, too few for limits
  const auto html = cli({"report", "--pg", conninfo_, "--output", (dir() / "line.html").string()});
  ASSERT_EQ(html.exit_code, 0) << html.err;
  const std::string page = test::read_bytes(dir() / "line.html");
  EXPECT_NE(page.find("aria-label=\"run chart of station st2\""), std::string::npos);
  std::size_t out = 0;
  for (auto at = page.find("class=\"out\""); at != std::string::npos; at = page.find("class=\"out\"", at + 1)) ++out;
  EXPECT_EQ(out, static_cast<std::size_t>(drifting.out_of_limits));
  EXPECT_NE(page.find("<a href=\"st2-33.html\">st2-33</a>"), std::string::npos);
}

TEST_F(LineView, AUnitPageFromTheLineStoreShowsItsLatestRunAndItsEvidence) {
  const auto r = cli({"report", "--pg", conninfo_, "--unit", "st1-2", "--output", (dir() / "u.html").string()});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const std::string html = test::read_bytes(dir() / "u.html");
  const auto st3 = RunStore::open_read_only(stores_[2]);
  const auto run = st3.latest_run("st1-2", RunState::completed);
  ASSERT_TRUE(run);
  const std::string sha = st3.samples_sha256(run->id);
  EXPECT_NE(html.find("<span class=\"verdict pass\">PASS</span>"), std::string::npos);  // the retest at st3
  EXPECT_NE(html.find(sha), std::string::npos);
  EXPECT_NE(html.find("matches: the certificate rests on the recorded samples"), std::string::npos);
  EXPECT_NE(html.find("station st3"), std::string::npos);
  const auto missing = cli({"report", "--pg", conninfo_, "--unit", "NOPE", "--output", (dir() / "n.html").string()});
  EXPECT_EQ(missing.exit_code, 1);
  EXPECT_NE(missing.err.find("unit 'NOPE' has no run"), std::string::npos) << missing.err;
  EXPECT_FALSE(std::filesystem::exists(dir() / "n.html"));
}

TEST_F(LineView, VerifyChecksEveryCopiedCertificateAndFindsAChangedOrMissingSample) {
  // Every certificate verifies: the signed ones OK, the unsigned ones UNSIGNED (a failure only
  // where signatures are asked for).
  std::size_t signed_count = 0;
  for (const auto& f : stores_) {
    const auto s = RunStore::open_read_only(f);
    for (const auto& r : s.runs())
      if (const auto c = s.run_certificate(r.id); c && c->signature) ++signed_count;
  }
  ASSERT_GT(signed_count, 0u);
  const auto ok = cli({"verify", "--pg", conninfo_});
  EXPECT_EQ(ok.exit_code, 0) << ok.out << ok.err;
  EXPECT_NE(ok.out.find(fmt::format("72 certificate(s) checked: {} OK, {} UNSIGNED;", signed_count, 72 - signed_count)),
            std::string::npos)
      << ok.out;
  auto& server = test::shared_server();
  server.exec(conninfo_, "ALTER TABLE samples DISABLE TRIGGER USER; "
                         "UPDATE samples SET mag_x_ut = mag_x_ut + 1e-9 WHERE run_id = (SELECT min(id) FROM runs) "
                         "AND ordinal = 0 AND idx = 3 AND phase = 'verification'");
  const auto changed = cli({"verify", "--pg", conninfo_});
  EXPECT_EQ(changed.exit_code, 3);
  EXPECT_NE(changed.out.find(fmt::format("72 certificate(s) checked: {} OK, {} UNSIGNED, 1 SAMPLES CHANGED;",
                                          signed_count - 1, 72 - signed_count)),
            std::string::npos)
      << changed.out;
  const auto line = changed.out.find("SAMPLES CHANGED    unit st1-0  run 1  station st1 (line run ");
  EXPECT_NE(line, std::string::npos) << changed.out;
  server.exec(conninfo_, "DELETE FROM samples WHERE run_id = (SELECT max(id) FROM runs) AND ordinal = 0 AND idx = 0");
  const auto missing = cli({"verify", "--pg", conninfo_, "--unit", "st1-5"});
  EXPECT_EQ(missing.exit_code, 3);
  EXPECT_NE(missing.out.find("INCOMPLETE  line run"), std::string::npos) << missing.out;
}

std::vector<std::vector<std::string>> parse_csv(const std::string& text) {
  std::vector<std::vector<std::string>> rows(1);
  std::string field;
  bool quoted = false;
  for (std::size_t i = 0; i < text.size(); ++i) {
    const char c = text[i];
    if (quoted) {
      if (c == '"' && i + 1 < text.size() && text[i + 1] == '"') {
        field += '"';
        ++i;
      } else if (c == '"') {
        quoted = false;
      } else {
        field += c;
      }
    } else if (c == '"') {
      quoted = true;
    } else if (c == ',') {
      rows.back().push_back(field);
      field.clear();
    } else if (c == '\n') {
      rows.back().push_back(field);
      field.clear();
      rows.emplace_back();
    } else {
      field += c;
    }
  }
  if (rows.back().empty()) rows.pop_back();
  return rows;
}

TEST_F(LineView, TheCertifiedUnitsCsvHasOneVersionedRowPerUnitWithItsCertificateCoefficientsAndSignature) {
  const auto r = cli({"export", "--pg", conninfo_, "--format", "csv", "--units", "all"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const auto rows = parse_csv(r.out);
  ASSERT_GE(rows.size(), 2u);
  const auto& header = rows[0];
  EXPECT_EQ(header[0], "format_version");
  auto col = [&](const std::string& name) {
    const auto it = std::find(header.begin(), header.end(), name);
    EXPECT_NE(it, header.end()) << name;
    return static_cast<std::size_t>(it - header.begin());
  };
  EXPECT_EQ(rows.size() - 1, 68u);  // one per certified unit
  std::set<std::string> serials;
  for (std::size_t i = 1; i < rows.size(); ++i) {
    const auto& row = rows[i];
    ASSERT_EQ(row.size(), header.size()) << i;
    EXPECT_EQ(row[0], "1");
    EXPECT_TRUE(serials.insert(row[col("serial")]).second) << row[col("serial")];
  }
  // A retested unit is exported with its latest run (the pass at st3), from that store.
  const auto st3 = RunStore::open_read_only(stores_[2]);
  const auto run = *st3.latest_run("st1-2", RunState::completed);
  const auto cert = *st3.run_certificate(run.id);
  const auto cal = *st3.run_calibration(run.id);
  const auto it = std::find_if(rows.begin(), rows.end(), [&](const auto& row) { return row[1] == "st1-2"; });
  ASSERT_NE(it, rows.end());
  const auto& row = *it;
  EXPECT_EQ(row[col("station_id")], "st3");
  EXPECT_EQ(row[col("store_id")], st3.store_id());
  EXPECT_EQ(row[col("run_id")], std::to_string(run.id));
  EXPECT_EQ(row[col("verdict")], "pass");
  EXPECT_EQ(std::stod(row[col("peak_error_deg")]), cert.peak_error_deg);
  EXPECT_EQ(row[col("samples_sha256")], cert.samples_sha256);
  EXPECT_EQ(std::stod(row[col("mag_m01")]), cal.mag_matrix[1]);
  EXPECT_EQ(std::stod(row[col("mag_offset_y_uT")]), cal.mag_offset_uT[1]);
  EXPECT_EQ(std::stod(row[col("accel_m22")]), cal.accel_matrix[8]);
  // A signed one carries its signature (hex) and key fingerprint; its payload as base64.
  const auto st1 = RunStore::open_read_only(stores_[0]);
  const auto signed_cert = *st1.run_certificate(1);
  const auto jt = std::find_if(rows.begin(), rows.end(), [&](const auto& x) { return x[1] == "st1-0"; });
  ASSERT_NE(jt, rows.end());
  std::string hex;
  for (unsigned char c : *signed_cert.signature) hex += fmt::format("{:02x}", c);
  EXPECT_EQ((*jt)[col("signature_hex")], hex);
  EXPECT_EQ((*jt)[col("key_fingerprint")], *signed_cert.key_fingerprint);
  EXPECT_FALSE((*jt)[col("payload_base64")].empty());
  // The same table from one station store, and a date range: the runs of the last day only.
  const auto one = cli({"export", "--db", stores_[0].string(), "--format", "csv", "--units", "all"});
  ASSERT_EQ(one.exit_code, 0) << one.err;
  EXPECT_EQ(parse_csv(one.out).size() - 1, 34u);
  const std::string day3 = day_of(kDay0 + 2 * kDay);
  const auto last = cli({"export", "--pg", conninfo_, "--format", "csv", "--from", day3, "--to", day3});
  ASSERT_EQ(last.exit_code, 0) << last.err;
  const auto last_rows = parse_csv(last.out);
  std::size_t expected = 0;
  for (const auto& [key, t] : ended_) expected += day_of(t) == day3;
  EXPECT_EQ(last_rows.size() - 1, expected);
  for (std::size_t i = 1; i < last_rows.size(); ++i) EXPECT_EQ(last_rows[i][col("run_ended_utc")].substr(0, 10), day3);
  const auto bad = cli({"export", "--pg", conninfo_, "--format", "csv", "--from", "yesterday"});
  EXPECT_EQ(bad.exit_code, 1);
  EXPECT_NE(bad.err.find("not a date"), std::string::npos) << bad.err;
  const auto json = cli({"export", "--pg", conninfo_, "--unit", "st2-5", "--format", "json"});
  ASSERT_EQ(json.exit_code, 0) << json.err;
  EXPECT_NE(json.out.find("\"station\": \"st2\""), std::string::npos) << json.out;
}

}  // namespace
}  // namespace compass::db
