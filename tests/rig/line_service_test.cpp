// The line service against simulated stations, through a real HTTP client (Beast): starts,
// progress, PASS, stop and resume, two stations at once, a dropped table on one station while
// the other finishes, bad requests, the token, the line file's validation and the panel.
#include <chrono>
#include <mutex>
#include <optional>
#include <thread>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/rig/line_service.hpp"
#include "config/toml_reader.hpp"
#include "line_test_support.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
using tcp = asio::ip::tcp;
using Json = nlohmann::json;
using namespace std::chrono_literals;

/// GET /api/events on a thread of its own: every record, in order.
class EventReader {
 public:
  explicit EventReader(int port) : socket_(io_) {
    socket_.connect(tcp::endpoint(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)));
    const std::string req = "GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n";
    asio::write(socket_, asio::buffer(req));
    thread_ = std::thread([this] { read(); });
  }
  ~EventReader() {
    boost::system::error_code ec;
    socket_.shutdown(tcp::socket::shutdown_both, ec);
    thread_.join();
  }
  std::vector<Json> records() const {
    std::lock_guard lock(mutex_);
    return records_;
  }
  std::string head() const {
    std::lock_guard lock(mutex_);
    return head_;
  }

 private:
  void read() {
    std::string text;
    char chunk[4096];
    boost::system::error_code ec;
    for (;;) {
      const std::size_t n = socket_.read_some(asio::buffer(chunk), ec);
      if (ec) return;
      text.append(chunk, n);
      std::lock_guard lock(mutex_);
      if (head_.empty()) {
        const auto end = text.find("\r\n\r\n");
        if (end == std::string::npos) continue;
        head_ = text.substr(0, end);
        text.erase(0, end + 4);
      }
      for (std::size_t end; (end = text.find("\n\n")) != std::string::npos;) {
        const std::string frame = text.substr(0, end);
        text.erase(0, end + 2);
        if (frame.rfind("data: ", 0) == 0) records_.push_back(Json::parse(frame.substr(6), nullptr, false));
      }
    }
  }
  asio::io_context io_;
  tcp::socket socket_;
  std::thread thread_;
  mutable std::mutex mutex_;
  std::vector<Json> records_;
  std::string head_;
};

TEST(LineService, TwoStationsRunAtOnceAndBothPassWithProgressAndEventsOfEach) {
  TestLine line(2);
  EventReader events(line.port);
  ASSERT_TRUE(wait_until([&] { return events.records().size() >= 3; }, 30s));  // hello + two stations
  EXPECT_NE(events.head().find("text/event-stream"), std::string::npos);
  EXPECT_EQ(events.records()[0]["type"], "hello");
  EXPECT_EQ(events.records()[0]["version"], kLineApiVersion);

  const Json idle = stations(line.port);
  EXPECT_EQ(idle["version"], kLineApiVersion);
  ASSERT_EQ(idle["stations"].size(), 2u);
  EXPECT_EQ(idle["stations"][0]["state"], "idle");

  const Reply a = line.start("line1-st1", "SIM-0001");
  const Reply b = line.start("line1-st2", "SIM-0002");
  ASSERT_EQ(a.status, 202) << a.body;
  ASSERT_EQ(b.status, 202) << b.body;
  ASSERT_TRUE(a.json()["run_id"].is_number()) << a.body;
  ASSERT_TRUE(b.json()["run_id"].is_number()) << b.body;
  // (each station has its own store here, so both may be run 1)

  ASSERT_TRUE(line.wait_state("line1-st1", "finished")) << station(line.port, "line1-st1").dump();
  ASSERT_TRUE(line.wait_state("line1-st2", "finished")) << station(line.port, "line1-st2").dump();
  for (int i = 0; i < 2; ++i) {
    const std::string id = fmt::format("line1-st{}", i + 1);
    const Json s = station(line.port, id);
    EXPECT_EQ(s["verdict"], "pass") << s.dump();
    EXPECT_TRUE(s["reason"].is_null()) << s.dump();
    EXPECT_EQ(s["limits"], Json::array());  // none configured
    EXPECT_EQ(s["done"], s["total"]);
    EXPECT_LT(s["peak_error_deg"].get<double>(), s["limit_deg"].get<double>());
    const db::RunId run_id = s["run_id"].get<db::RunId>();
    EXPECT_EQ(run_id, (i == 0 ? a : b).json()["run_id"].get<db::RunId>());
    expect_complete_run(line.rigs[i]->config.db_path, run_id, line.rigs[i]->config);
    // the report of the run, from the link the status gives
    const Reply report = request(line.port, http::verb::get, s["report"].get<std::string>());
    EXPECT_EQ(report.status, 200);
    EXPECT_NE(report.body.find(fmt::format("SIM-000{}", i + 1)), std::string::npos);
  }

  // The stream carried each station's `run --json` records and its progress.
  ASSERT_TRUE(wait_until(
      [&] {
        int summaries = 0;
        for (const Json& r : events.records()) summaries += r["type"] == "summary";
        return summaries == 2;
      },
      30s));
  for (int i = 0; i < 2; ++i) {
    const std::string id = fmt::format("line1-st{}", i + 1);
    std::size_t positions = 0;
    bool partway = false;
    bool summary_pass = false;
    for (const Json& r : events.records()) {
      if (r.value("station", "") != id) continue;
      if (r["type"] == "position") ++positions;
      if (r["type"] == "station" && r["state"] == "running" && r["done"].get<int>() > 0 &&
          r["done"].get<int>() < r["total"].get<int>())
        partway = true;
      if (r["type"] == "summary") summary_pass = r["verdict"] == "pass" && r["unit"] == fmt::format("SIM-000{}", i + 1);
      if (r["type"] == "event") {
        EXPECT_TRUE(r.contains("kind") && r.contains("level") && r.contains("detail"));
      }
    }
    const auto& c = line.rigs[i]->config;
    EXPECT_EQ(positions, c.schedule.positions.size() + c.verify.positions.size()) << id;
    EXPECT_TRUE(partway) << id;
    EXPECT_TRUE(summary_pass) << id;
  }
}

TEST(LineService, StopLeavesTheRunResumableAndResumeFinishesIt) {
  TestLine line(1);
  const Reply started = line.start("line1-st1", "SIM-0001");
  ASSERT_EQ(started.status, 202) << started.body;
  const db::RunId run_id = started.json()["run_id"].get<db::RunId>();
  ASSERT_TRUE(wait_until([&] { return station(line.port, "line1-st1")["done"].get<int>() >= 3; }, kRunDeadline));
  const Reply stop = request(line.port, http::verb::post, "/api/stations/line1-st1/stop");
  ASSERT_EQ(stop.status, 202) << stop.body;
  ASSERT_TRUE(line.wait_state("line1-st1", "aborted"));
  const Json stopped = station(line.port, "line1-st1");
  EXPECT_TRUE(stopped["resumable"].get<bool>()) << stopped.dump();
  EXPECT_TRUE(stopped["verdict"].is_null());
  {
    db::RunStore store = db::RunStore::open(line.rigs[0]->config.db_path, db::RunStore::Mode::read_only);
    EXPECT_EQ(store.run(run_id)->state, db::RunState::interrupted);
  }
  EXPECT_EQ(request(line.port, http::verb::post, "/api/stations/line1-st1/stop").status, 409);

  const Reply resumed = line.start("line1-st1", "SIM-0001", true);
  ASSERT_EQ(resumed.status, 202) << resumed.body;
  EXPECT_EQ(resumed.json()["run_id"].get<db::RunId>(), run_id);
  ASSERT_TRUE(line.wait_state("line1-st1", "finished"));
  EXPECT_EQ(station(line.port, "line1-st1")["verdict"], "pass");
  expect_complete_run(line.rigs[0]->config.db_path, run_id, line.rigs[0]->config);
}

TEST(LineService, ATableDroppedOnOneStationLeavesTheOtherToFinish) {
  TestLine line(2);
  ASSERT_EQ(line.start("line1-st1", "SIM-0001").status, 202);
  ASSERT_EQ(line.start("line1-st2", "SIM-0002").status, 202);
  ASSERT_TRUE(wait_until([&] { return station(line.port, "line1-st1")["done"].get<int>() >= 2; }, kRunDeadline));
  // Station 1's table goes away for good: every connection is closed, new ones at once.
  auto& server = line.rigs[0]->rig->modbus_server();
  server.close_on_accept(-1);
  server.drop_connection_after(0);
  ASSERT_TRUE(wait_until(
      [&] {
        const std::string s = station(line.port, "line1-st1")["state"];
        return s == "aborted" || s == "error";
      },
      kRunDeadline));
  const Json failed = station(line.port, "line1-st1");
  EXPECT_FALSE(failed["message"].get<std::string>().empty());
  EXPECT_TRUE(failed["verdict"].is_null());
  ASSERT_TRUE(line.wait_state("line1-st2", "finished"));
  const Json other = station(line.port, "line1-st2");
  EXPECT_EQ(other["verdict"], "pass") << other.dump();
  expect_complete_run(line.rigs[1]->config.db_path, other["run_id"].get<db::RunId>(), line.rigs[1]->config);
  EXPECT_FALSE(has_event(line.rigs[1]->config.db_path, other["run_id"].get<db::RunId>(), "connection_lost"));
}

TEST(LineService, AUnitOverALimitBeyondThePeakFailsAndTheStatusGivesTheReasonAndEachLimit) {
  TestLine line(1, "", [](StationConfig& c) {
    c.limits.max_rms_error_deg = 180.0;
    c.limits.max_hard_iron_uT = 1e-6;  // any real hard iron is over it
  });
  ASSERT_EQ(line.start("line1-st1", "SIM-0001").status, 202);
  ASSERT_TRUE(line.wait_state("line1-st1", "finished")) << station(line.port, "line1-st1").dump();
  const Json s = station(line.port, "line1-st1");
  EXPECT_EQ(s["verdict"], "fail") << s.dump();
  ASSERT_TRUE(s["reason"].is_string()) << s.dump();
  EXPECT_EQ(s["reason"].get<std::string>().rfind("hard-iron offset magnitude ", 0), 0u) << s.dump();
  EXPECT_NE(s["reason"].get<std::string>().find("over the limit 1e-06 uT"), std::string::npos) << s.dump();
  ASSERT_EQ(s["limits"].size(), 2u) << s.dump();
  EXPECT_EQ(s["limits"][0]["key"], "max_rms_error_deg");
  EXPECT_EQ(s["limits"][0]["pass"], true);
  EXPECT_EQ(s["limits"][1]["key"], "max_hard_iron_uT");
  EXPECT_EQ(s["limits"][1]["unit"], "uT");
  EXPECT_EQ(s["limits"][1]["limit"], 1e-6);
  EXPECT_GT(s["limits"][1]["value"].get<double>(), 1e-6);
  EXPECT_EQ(s["limits"][1]["pass"], false);
}

TEST(LineService, BadRequestsGetTheirStatusAndOneLineReason) {
  TestLine line(1);
  const auto post = [&](const std::string& target, const std::string& body) {
    return request(line.port, http::verb::post, target, body);
  };
  const auto expect_reason = [](const Reply& r, int status, const std::string& part) {
    EXPECT_EQ(r.status, status) << r.body;
    const Json j = r.json();
    ASSERT_TRUE(j.is_object() && j["error"].is_string()) << r.body;
    const std::string e = j["error"];
    EXPECT_EQ(e.find('\n'), std::string::npos);
    EXPECT_NE(e.find(part), std::string::npos) << e;
  };
  const std::string start = "/api/stations/line1-st1/start";
  expect_reason(post(start, "{"), 400, "not JSON");
  expect_reason(post(start, "[1]"), 400, "object");
  expect_reason(post(start, "{}"), 400, "unit: missing");
  expect_reason(post(start, R"({"unit": 7})"), 400, "unit: expected a string");
  expect_reason(post(start, R"({"unit": "../etc"})"), 400, "unit: ");
  expect_reason(post(start, R"({"unit": ""})"), 400, "unit: ");
  expect_reason(post(start, R"({"unit": "SIM-0001", "resume": "yes"})"), 400, "resume");
  expect_reason(post(start, R"({"unit": "SIM-0001", "operator": "x"})"), 400, "unknown key");
  expect_reason(post("/api/stations/nope/start", R"({"unit": "SIM-0001"})"), 404, "nope");
  expect_reason(request(line.port, http::verb::get, "/api/nothing"), 404, "no such");
  const Reply get_start = request(line.port, http::verb::get, start);
  expect_reason(get_start, 405, "GET");
  EXPECT_EQ(get_start.allow, "POST");
  expect_reason(post("/api/stations", "{}"), 405, "POST");
  expect_reason(post("/api/stations/line1-st1/stop", ""), 409, "no run in progress");
  expect_reason(post(start, std::string(kMaxRequestBodyBytes + 1, ' ')), 413, "larger");

  // Busy: a second start while the first runs (nothing was recorded for it).
  const Reply first = post(start, R"({"unit": "SIM-0001"})");
  ASSERT_EQ(first.status, 202) << first.body;
  expect_reason(post(start, R"({"unit": "SIM-0001"})"), 409, "busy");
  ASSERT_EQ(request(line.port, http::verb::post, "/api/stations/line1-st1/stop").status, 202);
  ASSERT_TRUE(line.wait_state("line1-st1", "aborted"));
  db::RunStore store = db::RunStore::open(line.rigs[0]->config.db_path, db::RunStore::Mode::read_only);
  EXPECT_EQ(store.runs().size(), 1u);
}

TEST(LineService, EveryPostNeedsTheTokenWhenTheLineHasOne) {
  const std::string token = "s3cret-token-for-the-line";
  TestLine line(1, token);
  const std::string stop = "/api/stations/line1-st1/stop";
  EXPECT_EQ(request(line.port, http::verb::post, stop).status, 401);
  EXPECT_EQ(request(line.port, http::verb::post, stop, "", "wrong-token-of-the-same-size").status, 401);
  EXPECT_EQ(request(line.port, http::verb::post, "/api/stations/line1-st1/start", R"({"unit":"SIM-0001"})").status, 401);
  EXPECT_EQ(request(line.port, http::verb::post, "/api/stations/nope/start", R"({"unit":"SIM-0001"})").status, 401);
  EXPECT_EQ(request(line.port, http::verb::post, stop, "", token).status, 409);  // through: nothing to stop
  EXPECT_EQ(request(line.port, http::verb::get, "/api/stations").status, 200);
  EXPECT_EQ(station(line.port, "line1-st1")["state"], "idle");  // nothing was started
}

TEST(LineService, ThePanelIsOneSelfContainedPage) {
  TestLine line(1);
  const Reply panel = request(line.port, http::verb::get, "/");
  ASSERT_EQ(panel.status, 200);
  EXPECT_NE(panel.body.find("EventSource(\"/api/events\")"), std::string::npos);
  EXPECT_EQ(panel.body.find("http://"), std::string::npos);
  EXPECT_EQ(panel.body.find("https://"), std::string::npos);
  EXPECT_EQ(panel.body.find("src="), std::string::npos);
}

TEST(LineConfig, TheLineFileIsValidatedInOneLine) {
  TestRig rig;
  TempDir dir;
  dir.write("st1.toml", to_toml(rig.config));
  const auto parse = [&](const std::string& text) { return parse_line_config(text, "line.toml", dir.path); };
  const auto expect_error = [&](const std::string& text, const std::string& part) {
    try {
      parse(text);
      ADD_FAILURE() << "accepted: " << text;
    } catch (const config::ConfigError& e) {
      const std::string m = e.what();
      EXPECT_EQ(m.find('\n'), std::string::npos) << m;
      EXPECT_EQ(m.rfind("line.toml", 0), 0u) << m;
      EXPECT_NE(m.find(part), std::string::npos) << m;
    }
  };
  const LineConfig ok = parse("[serve]\nlisten = \"127.0.0.1:9000\"\n[[station]]\nconfig = \"st1.toml\"\n");
  EXPECT_EQ(ok.listen_port, 9000);
  ASSERT_EQ(ok.stations.size(), 1u);
  EXPECT_EQ(ok.stations[0].station_id, rig.config.station_id);
  EXPECT_EQ(parse("[[station]]\nconfig = \"st1.toml\"\n").listen_host, "127.0.0.1");

  expect_error("", "names no station");
  expect_error("[serve]\nlisten = \"0.0.0.0:8080\"\n[[station]]\nconfig = \"st1.toml\"\n", "token_file");
  expect_error("[serve]\nlisten = \"localhost:8080\"\n[[station]]\nconfig = \"st1.toml\"\n", "numeric IP");
  expect_error("[serve]\nlisten = \"127.0.0.1:99999\"\n[[station]]\nconfig = \"st1.toml\"\n", "0..65535");
  expect_error("[serve]\nlisen = \"127.0.0.1:80\"\n[[station]]\nconfig = \"st1.toml\"\n", "[serve] lisen: unknown key");
  expect_error("[serve]\ntoken_file = \"missing.token\"\n[[station]]\nconfig = \"st1.toml\"\n", "cannot read");
  expect_error("[[station]]\nconfig = \"st1.toml\"\n[[station]]\nconfig = \"st1.toml\"\n", "already");
  expect_error("[[station]]\nconfg = \"st1.toml\"\n", "unknown key");
  expect_error("[[station]]\n", "config: missing");
  expect_error("station = 3\n", "array of tables");
  expect_error("[stations]\n", "unknown section");
  expect_error("[serve\n", "TOML syntax error");
  dir.write("short.token", "abc\n");
  expect_error("[serve]\ntoken_file = \"short.token\"\n[[station]]\nconfig = \"st1.toml\"\n", "16 characters");
  // a station file's own error names that file
  try {
    parse("[[station]]\nconfig = \"nope.toml\"\n");
    ADD_FAILURE();
  } catch (const config::ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("nope.toml"), std::string::npos) << e.what();
  }
  dir.write("good.token", "0123456789abcdef0123\n");
  const LineConfig open =
      parse("[serve]\nlisten = \"0.0.0.0:8080\"\ntoken_file = \"good.token\"\n[[station]]\nconfig = \"st1.toml\"\n");
  EXPECT_EQ(open.token, "0123456789abcdef0123");
}

}  // namespace
}  // namespace compass::rig::test
