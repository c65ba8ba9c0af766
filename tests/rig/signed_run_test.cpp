// Whole runs on the simulated rig with and without a station key: a signed run's certificate
// verifies with `verify --trust` (and the demo's too), an unsigned run says so once, and a
// configured key that cannot be used refuses the run before anything is touched.
#include <sys/wait.h>

#include <algorithm>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/db/signing.hpp"
#include "compass/rig/cli.hpp"
#include "db/recorded_unit.hpp"
#include "rig_test_support.hpp"

#ifndef COMPASS_RIG_BINARY
#error "COMPASS_RIG_BINARY must name the compass-rig executable"
#endif

namespace compass::rig::test {
namespace {

using Result = db::CliResult;  // compass-rig in this process, output captured: db::cli()
using db::cli;

std::string slurp(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

/// The compass-rig binary with `args` (a shell word each, no quoting needed), from `cwd`; its
/// output is kept in `scratch` (default: cwd).
Result binary(const std::string& args, const std::filesystem::path& cwd, std::filesystem::path scratch = {}) {
  if (scratch.empty()) scratch = cwd;
  const auto out = scratch / ".out", err = scratch / ".err";
  const std::string command = "cd " + cwd.string() + " && exec " + COMPASS_RIG_BINARY + " " + args + " >" + out.string() +
                              " 2>" + err.string();
  const int status = std::system(command.c_str());
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, slurp(out), slurp(err)};
}

struct KeyPair {
  db::SigningKey key = db::SigningKey::generate();
  std::filesystem::path private_file, public_file;
  explicit KeyPair(const std::filesystem::path& dir) : private_file(dir / "st1.key"), public_file(dir / "st1.pub") {
    std::ofstream(private_file) << key.pem();
    std::ofstream(public_file) << key.public_key().pem();
  }
};

std::size_t events_of_kind(const std::filesystem::path& db_path, db::RunId run, const std::string& kind) {
  const auto events = db::RunStore::open_read_only(db_path).events(run);
  return static_cast<std::size_t>(std::count_if(events.begin(), events.end(), [&](const db::Event& e) { return e.kind == kind; }));
}

TEST(SignedRun, TheCertificateOfASignedSimulatedRunVerifiesWithTheStationKey) {
  TestRig t;
  const KeyPair keys(t.dir.path);
  t.config.signing_key = keys.private_file;
  std::ostringstream log;
  const RunResult r = run_station(t.config, [&] {
    RunOptions o;
    o.unit_serial = "SIM-0001";
    o.output = OutputMode::plain;
    o.out = &log;
    o.handle_signals = false;
    return o;
  }());
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  expect_complete_run(t.config.db_path, r.run_id, t.config);
  EXPECT_NE(log.str().find("signature       Ed25519, station key " + keys.key.fingerprint()), std::string::npos) << log.str();
  EXPECT_EQ(events_of_kind(t.config.db_path, r.run_id, "unsigned"), 0u);

  const auto store = db::RunStore::open_read_only(t.config.db_path);
  const db::Certificate c = store.run_certificate(r.run_id).value();
  ASSERT_TRUE(c.signature && c.payload && c.key_fingerprint);
  EXPECT_EQ(*c.key_fingerprint, keys.key.fingerprint());
  EXPECT_TRUE(keys.key.public_key().verify(*c.payload, *c.signature));
  const auto payload = nlohmann::json::parse(*c.payload);
  EXPECT_EQ(payload["unit"]["serial"], "SIM-0001");
  EXPECT_EQ(payload["unit"]["model"], store.unit("SIM-0001")->model);
  EXPECT_EQ(payload["run"]["station"], t.config.station_id);
  EXPECT_EQ(payload["certificate"]["verdict"], "pass");
  EXPECT_EQ(payload["samples"]["sha256"], store.samples_sha256(r.run_id));
  EXPECT_EQ(payload["samples"]["verification_sha256"], store.samples_sha256(r.run_id, db::Phase::verification));
  const auto held = t.rig->compass().stored_calibration();
  ASSERT_TRUE(held.has_value());
  for (int k = 0; k < 9; ++k)  // the coefficients written into the unit
    EXPECT_NEAR(held->numbers[k], payload["calibration"]["mag"]["matrix"][k / 3][k % 3].get<double>(), 1e-6);

  const Result v = cli({"verify", "--db", t.config.db_path.string(), "--trust", keys.public_file.string()});
  EXPECT_EQ(v.exit_code, 0) << v.out << v.err;
  EXPECT_EQ(v.out.rfind("OK ", 0), 0u) << v.out;
}

TEST(SignedRun, AUnitWhosePeakLiesInTheGuardBandIsMarginalPassesAndItsSignedCertificateSaysSo) {
  TestRig t;
  const KeyPair keys(t.dir.path);
  t.config.signing_key = keys.private_file;
  // A band as wide as the limit: any peak that passes lies within it.
  t.config.guard_band.kind = GuardBandConfig::Kind::fixed;
  t.config.guard_band.fixed_deg = t.config.max_heading_error_deg;
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();  // a marginal unit is shipped
  EXPECT_TRUE(r.marginal);
  EXPECT_NE(log.str().find("unit SIM-0001  MARGINAL"), std::string::npos) << log.str();
  EXPECT_NE(log.str().find(fmt::format("guard band {:.3f} deg", t.config.max_heading_error_deg)), std::string::npos);

  const auto store = db::RunStore::open_read_only(t.config.db_path);
  const db::Certificate c = store.run_certificate(r.run_id).value();
  EXPECT_EQ(c.verdict, db::Verdict::pass);
  ASSERT_TRUE(c.guard_band_deg.has_value());
  EXPECT_EQ(*c.guard_band_deg, t.config.max_heading_error_deg);
  EXPECT_TRUE(c.marginal);
  EXPECT_STREQ(db::grade(c), "marginal");
  ASSERT_TRUE(c.payload && c.signature);
  const auto payload = nlohmann::json::parse(*c.payload);
  EXPECT_EQ(payload["certificate"]["verdict"], "pass");
  EXPECT_EQ(payload["certificate"]["grade"], "marginal");
  EXPECT_EQ(payload["certificate"]["guard_band_deg"], t.config.max_heading_error_deg);

  const Result v = cli({"verify", "--db", t.config.db_path.string(), "--trust", keys.public_file.string()});
  EXPECT_EQ(v.exit_code, 0) << v.out << v.err;
  EXPECT_EQ(v.out.rfind("OK ", 0), 0u) << v.out;

  const auto html = t.dir.path / "unit.html", line = t.dir.path / "line.html";
  ASSERT_EQ(cli({"report", "--db", t.config.db_path.string(), "--unit", "SIM-0001", "--output", html.string()}).exit_code, 0);
  const std::string unit_page = slurp(html);
  EXPECT_NE(unit_page.find("<span class=\"verdict marginal\">MARGINAL</span>"), std::string::npos);
  EXPECT_NE(unit_page.find("this one is MARGINAL"), std::string::npos);
  ASSERT_EQ(cli({"report", "--db", t.config.db_path.string(), "--output", line.string()}).exit_code, 0);
  const std::string line_page = slurp(line);
  EXPECT_NE(line_page.find("<tr><th>of those marginal (within the guard band, shipped)</th><td>1</td></tr>"), std::string::npos)
      << line_page.substr(0, 3000);
  EXPECT_NE(line_page.find("<td class=\"marginal\">MARGINAL</td>"), std::string::npos);
}

TEST(SignedRun, AUnitOverEachLimitBeyondThePeakFailsWithItsReasonAndEverySignedCertificateVerifies) {
  TestRig t;
  const KeyPair keys(t.dir.path);
  t.config.signing_key = keys.private_file;
  struct Case {
    const char* key;
    const char* name;
    std::optional<double> ExtraLimitsConfig::*limit;
  };
  const Case cases[] = {
      {"max_rms_error_deg", "RMS heading error (per-position means)", &ExtraLimitsConfig::max_rms_error_deg},
      {"max_sample_error_deg", "largest single-sample heading error", &ExtraLimitsConfig::max_sample_error_deg},
      {"max_field_residual_uT", "calibrated field magnitude spread (sd)", &ExtraLimitsConfig::max_field_residual_uT},
      {"max_dip_spread_deg", "dip angle spread (sd)", &ExtraLimitsConfig::max_dip_spread_deg},
      {"max_hard_iron_uT", "hard-iron offset magnitude", &ExtraLimitsConfig::max_hard_iron_uT},
  };
  std::vector<db::RunId> failed_runs;
  for (const Case& k : cases) {
    SCOPED_TRACE(k.key);
    StationConfig config = t.config;
    config.limits.*k.limit = 1e-6;  // a real unit's figure is always over it
    std::ostringstream log;
    const RunResult r = run_quietly(config, "SIM-0001", log);
    ASSERT_EQ(r.exit_code, kExitFail) << r.message << "\n" << log.str();
    failed_runs.push_back(r.run_id);
    EXPECT_NE(log.str().find(fmt::format("reason          {} ", k.name)), std::string::npos) << log.str();
    EXPECT_NE(log.str().find(fmt::format("over the limit 1e-06")), std::string::npos) << log.str();
    EXPECT_NE(log.str().find(fmt::format("  limit           {} ", k.name)), std::string::npos) << log.str();

    const auto store = db::RunStore::open_read_only(t.config.db_path);
    const db::Certificate c = store.run_certificate(r.run_id).value();
    EXPECT_EQ(c.verdict, db::Verdict::fail);
    const auto outcomes = db::limit_outcomes(c);
    ASSERT_EQ(outcomes.size(), 1u);
    EXPECT_EQ(outcomes[0].key, k.key);
    EXPECT_FALSE(outcomes[0].pass);
    ASSERT_TRUE(outcomes[0].value.has_value());
    EXPECT_GT(*outcomes[0].value, 1e-6);
    ASSERT_TRUE(c.payload && c.signature);
    const auto payload = nlohmann::json::parse(*c.payload);
    ASSERT_EQ(payload["certificate"]["limits"].size(), 1u);
    EXPECT_EQ(payload["certificate"]["limits"][0]["key"], k.key);
    EXPECT_EQ(payload["certificate"]["limits"][0]["pass"], false);
    EXPECT_EQ(payload["certificate"]["limits"][0]["value"].get<double>(), *outcomes[0].value);
  }

  // Every limit set and generous: the unit passes, each limit is recorded with its outcome.
  StationConfig config = t.config;
  config.limits = {180.0, 180.0, 1000.0, 90.0, 10000.0};
  std::ostringstream log;
  const RunResult passed = run_quietly(config, "SIM-0001", log);
  ASSERT_EQ(passed.exit_code, kExitPass) << passed.message << "\n" << log.str();
  {
    const auto store = db::RunStore::open_read_only(t.config.db_path);
    const auto outcomes = db::limit_outcomes(store.run_certificate(passed.run_id).value());
    ASSERT_EQ(outcomes.size(), 5u);
    for (std::size_t i = 0; i < 5; ++i) {
      EXPECT_EQ(outcomes[i].key, cases[i].key);
      EXPECT_TRUE(outcomes[i].pass);
    }
  }

  // verify checks each signed payload, limits included, and shows the limits of each.
  const Result v = cli({"verify", "--db", t.config.db_path.string(), "--trust", keys.public_file.string()});
  EXPECT_EQ(v.exit_code, 0) << v.out << v.err;
  EXPECT_NE(v.out.find("6 certificate(s) checked: 6 OK"), std::string::npos) << v.out;
  EXPECT_NE(v.out.find("limits: max_hard_iron_uT "), std::string::npos) << v.out;
  EXPECT_NE(v.out.find(" FAIL"), std::string::npos) << v.out;

  // The report's limits table: each limit with its value, limit and outcome.
  const auto html = t.dir.path / "unit.html";
  ASSERT_EQ(cli({"report", "--db", t.config.db_path.string(), "--unit", "SIM-0001", "--run",
                 std::to_string(failed_runs.back()), "--output", html.string()})
                .exit_code,
            0);
  const std::string page = slurp(html);
  EXPECT_NE(page.find("<span class=\"verdict fail\">FAIL</span>"), std::string::npos);
  const auto at = page.find("<tr><td>hard-iron offset magnitude</td>");
  ASSERT_NE(at, std::string::npos) << page;
  EXPECT_NE(page.substr(at, 300).find("<td class=\"num\">0.0000</td><td>uT</td><td class=\"fail\">FAIL</td>"),
            std::string::npos)
      << page.substr(at, 300);

  // The stored certificate event says why the unit failed.
  {
    const auto store = db::RunStore::open_read_only(t.config.db_path);
    bool said = false;
    for (const db::Event& e : store.events(failed_runs.back()))
      said = said || (e.kind == "certificate" && e.detail.find("FAIL: ") == 0 &&
                      e.detail.find("hard-iron offset magnitude") != std::string::npos);
    EXPECT_TRUE(said);
  }

  // replay judges each run again on the limits its stored configuration had: the same verdicts,
  // each replayed certificate with its limit and outcome.
  for (std::size_t i = 0; i < failed_runs.size(); ++i) {
    SCOPED_TRACE(cases[i].key);
    const Result rp = cli({"replay", "--db", t.config.db_path.string(), "--unit", "SIM-0001", "--run",
                           std::to_string(failed_runs[i])});
    EXPECT_EQ(rp.exit_code, 0) << rp.out << rp.err;
    EXPECT_NE(rp.out.find("0 verdict change(s)"), std::string::npos) << rp.out;
    const auto store = db::RunStore::open_read_only(t.config.db_path);
    const auto certificates = store.certificates(failed_runs[i]);
    const auto replayed = std::find_if(certificates.begin(), certificates.end(),
                                       [](const db::Certificate& c) { return c.source == db::Source::replay; });
    ASSERT_NE(replayed, certificates.end());
    EXPECT_EQ(replayed->verdict, db::Verdict::fail);
    const auto outcomes = db::limit_outcomes(*replayed);
    ASSERT_EQ(outcomes.size(), 1u);
    EXPECT_EQ(outcomes[0].key, cases[i].key);
    EXPECT_FALSE(outcomes[0].pass);
  }
}

TEST(SignedRun, AnUnsignedRunSaysSoOnceAndInItsSummary) {
  TestRig t;
  std::ostringstream log;
  const RunResult r = run_quietly(t.config, "SIM-0001", log);
  ASSERT_EQ(r.exit_code, kExitPass) << r.message << "\n" << log.str();
  EXPECT_EQ(events_of_kind(t.config.db_path, r.run_id, "unsigned"), 1u);
  EXPECT_NE(log.str().find("no [station] signing_key is configured"), std::string::npos) << log.str();
  EXPECT_NE(log.str().find("signature       UNSIGNED"), std::string::npos) << log.str();
  const auto c = db::RunStore::open_read_only(t.config.db_path).run_certificate(r.run_id).value();
  EXPECT_FALSE(c.signature || c.payload || c.key_fingerprint);
}

TEST(SignedRun, RunRefusesAKeyItCannotUseBeforeTouchingAnything) {
  TestRig t;
  const KeyPair keys(t.dir.path);
  std::filesystem::create_directories(t.dir.path / "conf");
  for (const auto& [key_line, expected] : std::vector<std::pair<std::string, std::string>>{
           {"signing_key = \"missing.key\"", (t.dir.path / "conf" / "missing.key").string() + ": cannot read the key file"},
           {"signing_key = \"" + keys.public_file.string() + "\"", "not an unencrypted PEM private key"},
           {"signing_key = \"" + t.dir.path.string() + "\"", "is a directory"}}) {
    std::string text = to_toml(t.config);
    const std::string header = "[station]\n";
    text.insert(text.find(header) + header.size(), key_line + "\n");
    const auto config = t.dir.path / "conf" / "station.toml";
    std::ofstream(config) << text;
    const auto db_path = t.dir.path / "refused.db";
    // From another directory: the relative key is resolved beside the configuration file.
    const Result r = binary("run --config " + config.string() + " --unit SIM-0001 --db " + db_path.string() + " --plain", "/", t.dir.path);
    EXPECT_EQ(r.exit_code, 1) << key_line;
    EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << r.err;
    EXPECT_NE(r.err.find(config.string() + ": [station] signing_key: "), std::string::npos) << r.err;
    EXPECT_NE(r.err.find(expected), std::string::npos) << r.err;
    EXPECT_FALSE(std::filesystem::exists(db_path)) << "the store is not even created";
    EXPECT_EQ(t.rig->modbus_server().counters().commands, 0u);
  }
}

TEST(SignedRun, TheSignedDemoVerifiesWithTheKeyItWasGiven) {
  TempDir dir;
  const KeyPair keys(dir.path);
  const Result demo = binary("demo --db demo.db --signing-key st1.key --time-scale 200 --plain", dir.path);
  ASSERT_EQ(demo.exit_code, 0) << demo.out << demo.err;
  EXPECT_NE(demo.out.find("station key " + keys.key.fingerprint()), std::string::npos) << demo.out;
  const Result v = binary("verify --db demo.db --trust st1.pub", dir.path);
  EXPECT_EQ(v.exit_code, 0) << v.out << v.err;
  EXPECT_NE(v.out.find("1 certificate(s) checked: 1 OK"), std::string::npos) << v.out;
  const Result refused = binary("demo --db demo2.db --signing-key st1.pub --plain", dir.path);
  EXPECT_EQ(refused.exit_code, 1);
  EXPECT_NE(refused.err.find("--signing-key: st1.pub: not an unencrypted PEM private key"), std::string::npos) << refused.err;
  EXPECT_EQ(refused.out, "") << "refused before the simulators start";
}

TEST(SignedRun, ASigningKeyPathIsRelativeToTheConfigurationFile) {
  const StationConfig c = parse_station_config("[station]\nsigning_key = \"keys/st1.key\"\n", "conf/st.toml", "conf");
  EXPECT_EQ(c.signing_key, std::filesystem::path("conf/keys/st1.key"));
  EXPECT_NE(to_toml(c).find("signing_key = \"conf/keys/st1.key\""), std::string::npos);
  EXPECT_EQ(parse_station_config("[station]\nsigning_key = \"/etc/st.key\"\n", "st.toml", "conf").signing_key,
            std::filesystem::path("/etc/st.key"));
  EXPECT_TRUE(parse_station_config("[station]\n", "st.toml", "conf").signing_key.empty());
  EXPECT_ANY_THROW(parse_station_config("[station]\nsigning_key = \"\"\n", "st.toml", "conf"));
  EXPECT_ANY_THROW(parse_station_config("[station]\nsigning_key = 3\n", "st.toml", "conf"));
}

}  // namespace
}  // namespace compass::rig::test
