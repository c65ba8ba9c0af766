// The operator panel in a real browser: the line service with simulated stations in-process,
// Debian's chromium headless driven over the DevTools protocol (devtools_client.hpp). A unit is
// started through the panel's own serial field and buttons, and its tile must reach PASS live
// over the event stream, without a reload; with a token, the panel's token field is the way in.
// Skipped, saying so, when chromium is not installed.
//
// With COMPASS_PANEL_SCREENSHOTS=<dir> the PASS test also writes panel-idle.png,
// panel-running.png and panel-pass.png there (scripts/panel-screenshots.sh, docs/serve.md).
#include <cstdlib>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>

#include <fmt/format.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "devtools_client.hpp"
#include "line_test_support.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

using Json = nlohmann::json;
using namespace std::chrono_literals;

constexpr auto kPageDeadline = 60s;  // the page loaded, a click answered, on a busy machine

std::string tile(const std::string& station) { return "section.tile[data-station=\"" + station + "\"]"; }

/// `expression` on the tile of `station` (bound to `t`), as JavaScript.
std::string on_tile(const std::string& station, const std::string& expression) {
  return "(() => { const t = document.querySelector(" + Json(tile(station)).dump() +
         "); return t !== null && (" + expression + "); })()";
}

/// A browser on the panel of `line`, loaded and live (its event stream open).
struct PanelSession {
  std::unique_ptr<Chromium> chromium;
  std::unique_ptr<DevTools> page;

  static std::optional<std::filesystem::path> browser() { return find_chromium(); }

  PanelSession(const std::filesystem::path& executable, const TestLine& line, int tiles) {
    chromium = std::make_unique<Chromium>(executable);
    page = std::make_unique<DevTools>(chromium->port(), chromium->page_path());
    page->call("Emulation.setDeviceMetricsOverride",
               {{"width", 1280}, {"height", 800}, {"deviceScaleFactor", 1}, {"mobile", false}});
    page->call("Page.navigate", {{"url", "http://127.0.0.1:" + std::to_string(line.port) + "/"}});
    const bool ready = page->wait_for("document.readyState === 'complete' && document.querySelectorAll('section.tile')"
                                      ".length === " + std::to_string(tiles) +
                                      " && document.getElementById('link').textContent === 'live'",
                                      kPageDeadline);
    if (!ready) throw std::runtime_error("the panel did not load and go live; chromium: " + chromium->log_tail());
    // A reload would lose this, and every state and progress the tiles went through is kept.
    page->evaluate(R"JS((() => {
      window.loadMarker = 'kept';
      window.seen = {};
      for (const t of document.querySelectorAll('section.tile')) {
        const id = t.dataset.station;
        window.seen[id] = {states: [t.dataset.state], partway: false};
        new MutationObserver(() => {
          const s = window.seen[id];
          if (s.states[s.states.length - 1] !== t.dataset.state) s.states.push(t.dataset.state);
          const w = parseFloat(t.querySelector('.bar div').style.width);
          if (w > 0 && w < 100) s.partway = true;
        }).observe(t, {subtree: true, attributes: true, childList: true, characterData: true});
      }
      return true;
    })())JS");
  }
};

#define SKIP_WITHOUT_CHROMIUM(executable)                                                                 \
  const std::optional<std::filesystem::path> executable = PanelSession::browser();                        \
  if (!(executable))                                                                                      \
  GTEST_SKIP() << "chromium is not installed (scripts/setup.sh installs it; or set COMPASS_CHROMIUM): "   \
                  "the operator panel is not tested in a browser"

TEST(PanelInBrowser, AUnitStartedFromTheSerialFieldGoesToPassWithoutAReload) {
  SKIP_WITHOUT_CHROMIUM(executable);
  const char* shots_env = std::getenv("COMPASS_PANEL_SCREENSHOTS");
  const std::filesystem::path shots = shots_env != nullptr ? shots_env : "";
  TestLine line(2);
  PanelSession panel(*executable, line, 2);
  DevTools& page = *panel.page;
  const std::string st1 = "line1-st1";
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.dataset.state")), "idle");
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.querySelector('.verdict').textContent")), "");
  if (!shots.empty()) page.screenshot(shots / "panel-idle.png");

  // The operator scans the serial into station 1's field and presses Start.
  page.click(tile(st1) + " form.start input");
  page.type("SIM-0001");
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.querySelector('form.start input').value")), "SIM-0001");
  page.click(tile(st1) + " form.start button");

  ASSERT_TRUE(page.wait_for(on_tile(st1, "t.dataset.state === 'running'"), kPageDeadline))
      << station(line.port, st1).dump();
  EXPECT_EQ(station(line.port, st1)["unit"], "SIM-0001");  // the API saw the panel's start
  if (!shots.empty()) {
    ASSERT_TRUE(page.wait_for(on_tile(st1, "t.dataset.state === 'running' && "
                                           "parseFloat(t.querySelector('.bar div').style.width) >= 30"),
                              kRunDeadline));
    page.screenshot(shots / "panel-running.png");
  }

  ASSERT_TRUE(page.wait_for(on_tile(st1, "t.dataset.state === 'finished'"), kRunDeadline))
      << station(line.port, st1).dump();
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.querySelector('.verdict').textContent")), "PASS");
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.querySelector('.verdict').classList.contains('pass')")), true);
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.querySelector('.bar div').style.width")), "100%");
  const Json status = station(line.port, st1);
  EXPECT_EQ(status["verdict"], "pass") << status.dump();
  // the tile shows the peak error against the limit, and links the run's report
  const std::string peak = page.evaluate(on_tile(st1, "t.querySelector('.peak').textContent"));
  EXPECT_NE(peak.find(fmt::format("{:.3f}", status["peak_error_deg"].get<double>())), std::string::npos) << peak;
  EXPECT_NE(peak.find(fmt::format("limit {:.3f}", status["limit_deg"].get<double>())), std::string::npos) << peak;
  EXPECT_EQ(page.evaluate(on_tile(st1, "new URL(t.querySelector('a.report').href).pathname + "
                                       "new URL(t.querySelector('a.report').href).search")),
            status["report"]);
  const Json events = page.evaluate(on_tile(st1, "[...t.querySelectorAll('.events li')].map(e => e.textContent)"));
  ASSERT_TRUE(events.is_array());
  ASSERT_FALSE(events.empty());
  EXPECT_NE(events[0].get<std::string>().find("summary: PASS"), std::string::npos) << events.dump();

  // Live all the way: the same page (no reload) went through running, partway, to finished.
  EXPECT_EQ(page.evaluate("window.loadMarker"), "kept");
  const Json seen = page.evaluate("window.seen[" + Json(st1).dump() + "]");
  EXPECT_EQ(seen["states"], Json({"idle", "running", "finished"})) << seen.dump();
  EXPECT_EQ(seen["partway"], true) << seen.dump();
  // the other station was left alone
  EXPECT_EQ(page.evaluate(on_tile("line1-st2", "t.dataset.state")), "idle");
  EXPECT_EQ(station(line.port, "line1-st2")["state"], "idle");
  expect_complete_run(line.rigs[0]->config.db_path, status["run_id"].get<db::RunId>(), line.rigs[0]->config);
  if (!shots.empty()) page.screenshot(shots / "panel-pass.png");
}

TEST(PanelInBrowser, WithATokenThePanelIsRefusedUntilTheTokenFieldIsFilled) {
  SKIP_WITHOUT_CHROMIUM(executable);
  const std::string token = "panel-token-0123456789abcdef";
  TestLine line(1, token);
  PanelSession panel(*executable, line, 1);
  DevTools& page = *panel.page;
  const std::string st1 = "line1-st1";

  // No token yet: a scanner's serial and Enter reach the service, which refuses; the tile says so.
  page.click(tile(st1) + " form.start input");
  page.type("SIM-0001");
  page.press_enter();
  ASSERT_TRUE(page.wait_for(on_tile(st1, "t.querySelector('.message').textContent.startsWith('401')"), kPageDeadline))
      << page.evaluate(on_tile(st1, "t.querySelector('.message').textContent")).dump();
  EXPECT_EQ(station(line.port, st1)["state"], "idle");
  {
    db::RunStore store = db::RunStore::open(line.rigs[0]->config.db_path, db::RunStore::Mode::read_only);
    EXPECT_TRUE(store.runs().empty());
  }

  // The token typed in the field at the top (kept in local storage once the field is left).
  page.click("#token");
  page.type(token);
  page.click(tile(st1) + " form.start input");
  EXPECT_EQ(page.evaluate("localStorage.getItem('compass-rig-token')"), token);
  page.click(tile(st1) + " form.start button");
  ASSERT_TRUE(page.wait_for(on_tile(st1, "t.dataset.state === 'running'"), kPageDeadline))
      << page.evaluate(on_tile(st1, "t.querySelector('.message').textContent")).dump();
  ASSERT_TRUE(wait_until([&] { return station(line.port, st1)["done"].get<int>() >= 2; }, kRunDeadline));

  // Stop from the panel: the run stops resumable, and Resume continues the same run to PASS.
  ASSERT_TRUE(page.wait_for(on_tile(st1, "!t.querySelector('button.stop').disabled"), kPageDeadline));
  page.click(tile(st1) + " button.stop");
  ASSERT_TRUE(page.wait_for(on_tile(st1, "t.dataset.state === 'aborted'"), kRunDeadline))
      << station(line.port, st1).dump();
  const Json stopped = station(line.port, st1);
  ASSERT_TRUE(stopped["resumable"].get<bool>()) << stopped.dump();
  ASSERT_TRUE(page.wait_for(on_tile(st1, "!t.querySelector('button.resume').disabled"), kPageDeadline));
  page.click(tile(st1) + " button.resume");
  ASSERT_TRUE(page.wait_for(on_tile(st1, "t.dataset.state === 'finished'"), kRunDeadline))
      << station(line.port, st1).dump();
  EXPECT_EQ(page.evaluate(on_tile(st1, "t.querySelector('.verdict').textContent")), "PASS");
  const Json finished = station(line.port, st1);
  EXPECT_EQ(finished["run_id"], stopped["run_id"]);  // resumed, not a new run
  EXPECT_EQ(page.evaluate("window.loadMarker"), "kept");
  // ("stopping" lasts until the table has stopped: the tile may go past it between two frames)
  const Json seen = page.evaluate("window.seen[" + Json(st1).dump() + "].states.filter(s => s !== 'stopping')");
  EXPECT_EQ(seen, Json({"idle", "running", "aborted", "running", "finished"})) << seen.dump();
  expect_complete_run(line.rigs[0]->config.db_path, finished["run_id"].get<db::RunId>(), line.rigs[0]->config);
}

}  // namespace
}  // namespace compass::rig::test
