// `compass-rig report` on real store files: the per-unit certificate report and the line view,
// what they must show, the evidence check, escaping of stored text, and bad input.
#include <sqlite3.h>

#include <filesystem>
#include <string>

#include <gtest/gtest.h>

#include "recorded_unit.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

std::size_t count_of(const std::string& text, const std::string& what) {
  std::size_t n = 0;
  for (auto at = text.find(what); at != std::string::npos; at = text.find(what, at + what.size())) ++n;
  return n;
}

class Report : public ::testing::Test {
 protected:
  void SetUp() override {
    file_ = dir_ / "line.db";
    auto store = RunStore::open(file_);
    run_ = record_unit(store, "SIM-42", 99);
    sha_ = store.samples_sha256(run_);
  }
  std::string report(const std::vector<std::string>& extra, int expected_exit = 0) {
    std::vector<std::string> args = {"report", "--db", file_.string(), "--output", out_.string()};
    args.insert(args.end(), extra.begin(), extra.end());
    const auto r = cli(args);
    EXPECT_EQ(r.exit_code, expected_exit) << r.err;
    return expected_exit == 0 ? test::read_bytes(out_) : r.err;
  }

  test::TempDir dir_;
  std::filesystem::path file_;
  std::filesystem::path out_ = dir_ / "report.html";
  RunId run_ = 0;
  std::string sha_;
};

TEST_F(Report, UnitReportShowsVerdictFiguresEvidenceCalibrationAndEveryVerificationPosition) {
  const std::string html = report({"--unit", "SIM-42"});
  EXPECT_EQ(html.rfind("<!DOCTYPE html>", 0), 0u);
  EXPECT_NE(html.find("</html>"), std::string::npos);
  EXPECT_NE(html.find("Compass unit SIM-42"), std::string::npos);
  EXPECT_NE(html.find("<span class=\"verdict fail\">FAIL</span>"), std::string::npos);
  EXPECT_NE(html.find("9.9000 deg"), std::string::npos);   // peak
  EXPECT_NE(html.find("0.500 deg"), std::string::npos);    // limit
  EXPECT_NE(html.find("-9.4000 deg"), std::string::npos);  // margin = limit - peak
  // Evidence: the hash recorded with the certificate and the one computed now, which agree.
  EXPECT_EQ(count_of(html, sha_), 2u);
  EXPECT_NE(html.find("matches: the certificate rests on the recorded samples"), std::string::npos);
  // The certificate's own calibration (the fixture stored an ellipsoid with offset 1, 2, 3).
  EXPECT_NE(html.find("ellipsoid (fit ok)"), std::string::npos);
  EXPECT_NE(html.find("[1.0000, 2.0000, 3.0000]"), std::string::npos);
  EXPECT_NE(html.find("12.500 deg"), std::string::npos);  // north offset
  // One table row per verification position (level36 + tilt30).
  const std::size_t positions = calib::level36_tilt30_schedule().size();
  EXPECT_EQ(count_of(html, "<tr class=\"position\">"), positions);
  // One dot per position in the before-and-after charts: uncalibrated and the certificate's.
  EXPECT_EQ(count_of(html, "<title>position "), 2 * positions);
  EXPECT_EQ(html.find("<script"), std::string::npos);
  EXPECT_EQ(html.find("http://"), html.find("http://www.w3.org/2000/svg"));  // nothing fetched
}

TEST_F(Report, AReplayIsListedAndTheOriginalCertificateStaysTheOneShown) {
  ASSERT_EQ(cli({"replay", "--db", file_.string(), "--unit", "SIM-42"}).exit_code, 0);
  const std::string html = report({"--unit", "SIM-42"});
  EXPECT_NE(html.find("<h2>Replays</h2>"), std::string::npos);
  EXPECT_NE(html.find("<span class=\"verdict fail\">FAIL</span>"), std::string::npos);  // the run's own
  EXPECT_NE(html.find("<td class=\"pass\">PASS</td>"), std::string::npos);             // the replay
}

TEST_F(Report, SamplesChangedAfterCertificationAreFlagged) {
  ASSERT_NO_FATAL_FAILURE(tamper_with_a_sample(file_));
  const std::string html = report({"--unit", "SIM-42"});
  EXPECT_NE(html.find("DOES NOT MATCH"), std::string::npos);
  EXPECT_EQ(count_of(html, sha_), 1u);  // only as recorded; the samples now hash differently
  const std::string line = report({});
  EXPECT_NE(line.find("<span class=\"bad\">CHANGED</span>"), std::string::npos);
}

TEST_F(Report, TextFromTheStoreIsEscaped) {
  {
    auto store = RunStore::open(file_);
    const RunId run = begin_unfinished_run(store, "<script>alert(1)</script>&\"'", "<b>model</b>");
    store.record_event({0, run, 0, EventLevel::warning, "retry", "<img src=x onerror=alert(2)>"});
  }
  const std::string html = report({"--unit", "<script>alert(1)</script>&\"'"});
  EXPECT_EQ(html.find("<script"), std::string::npos);
  EXPECT_EQ(html.find("<img"), std::string::npos);
  EXPECT_EQ(html.find("<b>model"), std::string::npos);
  EXPECT_NE(html.find("&lt;script&gt;alert(1)&lt;/script&gt;&amp;&quot;&#39;"), std::string::npos);
  EXPECT_NE(html.find("&lt;img src=x onerror=alert(2)&gt;"), std::string::npos);
  const std::string line = report({});
  EXPECT_EQ(line.find("<script"), std::string::npos);
  EXPECT_EQ(line.find("<b>model"), std::string::npos);
}

TEST_F(Report, AnUnfinishedRunIsReportedAsNotCertified) {
  {
    auto store = RunStore::open(file_);
    begin_unfinished_run(store, "SIM-7");
  }
  const std::string html = report({"--unit", "SIM-7"});
  EXPECT_NE(html.find("<span class=\"verdict none\">NOT CERTIFIED</span>"), std::string::npos);
  EXPECT_NE(html.find("none: the run is running"), std::string::npos);
  EXPECT_NE(html.find("No verification position was recorded."), std::string::npos);
}

TEST_F(Report, LineViewCountsEveryUnitWithItsVerdictAndYield) {
  {
    auto store = RunStore::open(file_);
    record_unit(store, "SIM-43", 7, Verdict::pass, 0.1234);
    begin_unfinished_run(store, "SIM-44");
  }
  const std::string html = report({});
  EXPECT_NE(html.find("<h1>Line view</h1>"), std::string::npos);
  EXPECT_EQ(count_of(html, "<tr class=\"unit\">"), 3u);
  for (const char* serial : {"SIM-42", "SIM-43", "SIM-44"}) EXPECT_NE(html.find(serial), std::string::npos) << serial;
  EXPECT_NE(html.find("<tr><th>units</th><td>3</td></tr>"), std::string::npos);
  EXPECT_NE(html.find("<tr><th>pass</th><td>1</td></tr>"), std::string::npos);
  EXPECT_NE(html.find("<tr><th>fail</th><td>1</td></tr>"), std::string::npos);
  EXPECT_NE(html.find("<tr><th>not certified</th><td>1</td></tr>"), std::string::npos);
  EXPECT_NE(html.find("50.0 %"), std::string::npos);
  EXPECT_NE(html.find("0.1234"), std::string::npos);
  EXPECT_EQ(count_of(html, "<span class=\"ok\">matches</span>"), 2u);
  EXPECT_NE(html.find("aria-label=\"histogram of peak heading errors\""), std::string::npos);
}

TEST_F(Report, BadInputIsOneLineAndWritesNoFile) {
  test::write_bytes(out_, "earlier report");
  for (const std::vector<std::string>& extra :
       {std::vector<std::string>{"--unit", "NOPE"}, {"--run", "1"}, {"--unit", "SIM-42", "--run", "999"}}) {
    const std::string err = report(extra, 1);
    EXPECT_EQ(count_of(err, "\n"), 1u) << err;
    EXPECT_EQ(test::read_bytes(out_), "earlier report");
  }
  const auto not_a_store = dir_ / "notes.txt";
  test::write_bytes(not_a_store, "not a database at all, just some text that is long enough to have a header");
  const auto r = cli({"report", "--db", not_a_store.string(), "--output", (dir_ / "x.html").string()});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.err.find("not an SQLite database"), std::string::npos) << r.err;
  EXPECT_FALSE(std::filesystem::exists(dir_ / "x.html"));
  const auto missing_dir = cli({"report", "--db", file_.string(), "--output", (dir_ / "no" / "such" / "r.html").string()});
  EXPECT_EQ(missing_dir.exit_code, 1);
  EXPECT_EQ(count_of(missing_dir.err, "\n"), 1u) << missing_dir.err;
}

}  // namespace
}  // namespace compass::db
