// The line service's continuous sync (`[line] pg`) against a real throwaway PostgreSQL server:
// two stations' runs in the line store exactly once; the server stopped while serve runs and a
// unit finished meanwhile, then restarted and the run arrives; a station that runs its whole
// unit while the sync is stuck in a connection attempt (a server that accepts and never
// answers); the sync state in GET /api/sync and on the event stream; one log line per state
// change, not per attempt.
#include <sys/socket.h>

#include <atomic>
#include <chrono>
#include <mutex>
#include <optional>
#include <thread>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/write.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/db/pg/line_store.hpp"
#include "compass/db/pg/replicator.hpp"
#include "compass/rig/line_service.hpp"
#include "config/toml_reader.hpp"
#include "pg/pg_server.hpp"
#include "rig_test_support.hpp"
#include "serve/line_sync.hpp"

namespace compass::rig::test {
namespace {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
using tcp = asio::ip::tcp;
using Json = nlohmann::json;
using db::test::PgServer;
using db::test::shared_server;
using namespace std::chrono_literals;

constexpr auto kRunDeadline = 240s;   // a whole run on a busy machine
constexpr auto kSyncDeadline = 120s;  // a sync pass, or a backoff of at most 30 s, on a busy machine

Json get_json(int port, const std::string& target) {
  asio::io_context io;
  tcp::socket socket(io);
  socket.connect(tcp::endpoint(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)));
  http::request<http::string_body> req{http::verb::get, target, 11};
  req.set(http::field::host, "127.0.0.1");
  http::write(socket, req);
  beast::flat_buffer buffer;
  http::response<http::string_body> res;
  http::read(socket, buffer, res);
  return Json::parse(res.body(), nullptr, false);
}

int post_start(int port, const std::string& id, const std::string& unit) {
  asio::io_context io;
  tcp::socket socket(io);
  socket.connect(tcp::endpoint(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)));
  http::request<http::string_body> req{http::verb::post, "/api/stations/" + id + "/start", 11};
  req.set(http::field::host, "127.0.0.1");
  req.set(http::field::content_type, "application/json");
  req.body() = Json{{"unit", unit}}.dump();
  req.prepare_payload();
  http::write(socket, req);
  beast::flat_buffer buffer;
  http::response<http::string_body> res;
  http::read(socket, buffer, res);
  return static_cast<int>(res.result_int());
}

/// The first records of GET /api/events, up to the first one of type `type` (empty if none came).
Json first_event_of_type(int port, const std::string& type) {
  asio::io_context io;
  tcp::socket socket(io);
  socket.connect(tcp::endpoint(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)));
  const timeval timeout{30, 0};  // the start of the stream is sent at once; a missing record ends here
  ::setsockopt(socket.native_handle(), SOL_SOCKET, SO_RCVTIMEO, &timeout, sizeof timeout);
  asio::write(socket, asio::buffer(std::string("GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")));
  std::string text;
  char chunk[4096];
  for (;;) {
    boost::system::error_code ec;
    const std::size_t n = socket.read_some(asio::buffer(chunk), ec);
    if (ec) return Json();
    text.append(chunk, n);
    for (std::size_t at = 0; (at = text.find("data: ", at)) != std::string::npos; ++at) {
      const std::size_t end = text.find("\n\n", at);
      if (end == std::string::npos) break;
      const Json r = Json::parse(text.substr(at + 6, end - at - 6), nullptr, false);
      if (r.is_object() && r["type"] == type) return r;
    }
  }
}

Json station(int port, const std::string& id) {
  const Json all = get_json(port, "/api/stations");
  for (const Json& s : all["stations"])
    if (s["id"] == id) return s;
  return Json();
}

/// A line of simulated stations, each with its own store, syncing into `conninfo`.
struct SyncLine {
  TempDir dir;
  std::vector<std::unique_ptr<TestRig>> rigs;
  std::unique_ptr<LineService> service;
  std::thread thread;
  int port = 0;

  SyncLine(int stations, const std::string& conninfo) {
    std::string line = fmt::format("[serve]\nlisten = \"127.0.0.1:0\"\n[line]\npg = \"{}\"\n", conninfo);
    for (int i = 0; i < stations; ++i) {
      auto rig = std::make_unique<TestRig>(fmt::format("SIM-000{}", i + 1));
      rig->config.station_id = fmt::format("line1-st{}", i + 1);
      dir.write(fmt::format("st{}.toml", i + 1), to_toml(rig->config));
      line += fmt::format("[[station]]\nconfig = \"st{}.toml\"\n", i + 1);
      rigs.push_back(std::move(rig));
    }
    service = std::make_unique<LineService>(load_line_config(dir.write("line.toml", line)));
    port = service->port();
    thread = std::thread([this] { service->run(); });
  }
  ~SyncLine() {
    service->stop();
    thread.join();
  }
  Json sync() const { return get_json(port, "/api/sync"); }
  bool wait_state(const std::string& id, const std::string& state) const {
    return wait_until([&] { return station(port, id)["state"] == state; }, kRunDeadline);
  }
  /// Starts a unit and waits for its verdict; returns the run id.
  db::RunId run_unit(const std::string& id, const std::string& unit) const {
    EXPECT_EQ(post_start(port, id, unit), 202);
    EXPECT_TRUE(wait_state(id, "finished")) << station(port, id).dump();
    const Json s = station(port, id);
    EXPECT_EQ(s["verdict"], "pass") << s.dump();
    return s["run_id"].is_number() ? s["run_id"].get<db::RunId>() : 0;
  }
  bool wait_copied(std::size_t runs) const {
    return wait_until([&] {
      const Json s = sync();
      return s["runs_copied"] == runs && s["state"] == "idle";
    }, kSyncDeadline);
  }
};

std::int64_t count(const std::string& conninfo, const std::string& sql) {
  return std::stoll(db::test::pg_exec(conninfo, sql));
}

/// Every finished run of the store is in the line store, once, with all its samples.
void expect_store_copied(const std::string& conninfo, const std::filesystem::path& file) {
  const auto store = db::RunStore::open_read_only(file);
  const auto line = db::pg::LineStore::connect(conninfo);
  EXPECT_TRUE(line.incomplete_runs().empty());
  for (const db::Run& run : store.runs()) {
    EXPECT_EQ(line.has_run(store.store_id(), run.id), db::is_final(run.state)) << file << " run " << run.id;
    const std::size_t samples = store.sample_count(run.id);
    EXPECT_EQ(count(conninfo, fmt::format("SELECT count(*) FROM runs r JOIN stores s ON s.id = r.store_id WHERE "
                                          "s.store_uuid = '{}' AND r.local_run_id = {}",
                                          store.store_id(), run.id)),
              1);
    EXPECT_EQ(count(conninfo, fmt::format("SELECT count(*) FROM samples x JOIN runs r ON r.id = x.run_id JOIN stores "
                                          "s ON s.id = r.store_id WHERE s.store_uuid = '{}' AND r.local_run_id = {}",
                                          store.store_id(), run.id)),
              static_cast<std::int64_t>(samples));
  }
}

TEST(LineSyncServe, TwoStationsRunsAppearInTheLineStoreExactlyOnce) {
  COMPASS_REQUIRE_POSTGRES();
  const std::string conninfo = shared_server().create_database();
  SyncLine line(2, conninfo);
  ASSERT_TRUE(wait_until([&] { return line.sync()["state"] == "idle"; }, kSyncDeadline)) << line.sync().dump();
  const Json idle = line.sync();
  EXPECT_EQ(idle["version"], kLineApiVersion);
  EXPECT_EQ(idle["enabled"], true);
  EXPECT_EQ(idle["runs_copied"], 0);
  ASSERT_EQ(idle["stores"].size(), 2u);
  EXPECT_EQ(idle["message"], "");
  EXPECT_TRUE(idle["last_success_utc_ms"].is_number());
  EXPECT_EQ(idle.dump().find(conninfo), std::string::npos);  // never the connection string

  EXPECT_EQ(post_start(line.port, "line1-st1", "SIM-0001"), 202);
  EXPECT_EQ(post_start(line.port, "line1-st2", "SIM-0002"), 202);
  ASSERT_TRUE(line.wait_state("line1-st1", "finished"));
  ASSERT_TRUE(line.wait_state("line1-st2", "finished"));
  ASSERT_TRUE(line.wait_copied(2)) << line.sync().dump();
  EXPECT_EQ(count(conninfo, "SELECT count(*) FROM runs"), 2);
  EXPECT_EQ(count(conninfo, "SELECT count(DISTINCT station_id) FROM runs"), 2);
  // A second unit on one station: one more run, the earlier ones not again.
  const db::RunId second = line.run_unit("line1-st1", "SIM-0001");
  EXPECT_EQ(second, 2);
  ASSERT_TRUE(line.wait_copied(3)) << line.sync().dump();
  const Json after = line.sync();
  EXPECT_EQ(after["last_copied"]["station"], "line1-st1");
  EXPECT_EQ(after["last_copied"]["run_id"], 2);
  EXPECT_EQ(count(conninfo, "SELECT count(*) FROM runs"), 3);
  EXPECT_EQ(count(conninfo, "SELECT count(*) FROM samples"), after["samples_copied"].get<std::int64_t>());
  for (const auto& rig : line.rigs) expect_store_copied(conninfo, rig->config.db_path);
  const Json event = first_event_of_type(line.port, "sync");
  EXPECT_EQ(event["runs_copied"], 3) << event.dump();
  EXPECT_EQ(event["state"], "idle");
  // sync by hand finds nothing left to copy
  db::pg::Replicator replicator(conninfo);
  for (const auto& rig : line.rigs) EXPECT_TRUE(replicator.sync_once(rig->config.db_path).copied.empty());
}

TEST(LineSyncServe, AServerStoppedWhileServingGetsTheRunFinishedMeanwhileOnceItIsBack) {
  COMPASS_REQUIRE_POSTGRES();
  PgServer server;
  const std::string conninfo = server.create_database();
  SyncLine line(1, conninfo);
  line.run_unit("line1-st1", "SIM-0001");
  ASSERT_TRUE(line.wait_copied(1)) << line.sync().dump();

  server.stop(false);
  line.run_unit("line1-st1", "SIM-0001");  // the station goes on with the server down
  ASSERT_TRUE(wait_until([&] { return line.sync()["state"] == "unreachable"; }, kSyncDeadline)) << line.sync().dump();
  const Json down = line.sync();
  EXPECT_EQ(down["runs_copied"], 1);
  EXPECT_GE(down["failures"].get<int>(), 1);
  EXPECT_TRUE(down["retry_in_s"].is_number());
  EXPECT_NE(down["message"].get<std::string>(), "");
  EXPECT_EQ(down["message"].get<std::string>().find('\n'), std::string::npos);

  server.start();
  ASSERT_TRUE(line.wait_copied(2)) << line.sync().dump();
  EXPECT_EQ(count(conninfo, "SELECT count(*) FROM runs"), 2);
  EXPECT_EQ(line.sync()["failures"], 0);
  expect_store_copied(conninfo, line.rigs[0]->config.db_path);
}

/// A TCP server that accepts connections and never says a word: a connection attempt to it
/// waits as long as the client lets it.
class SilentServer {
 public:
  SilentServer() : acceptor_(io_, tcp::endpoint(asio::ip::make_address("127.0.0.1"), 0)) {
    thread_ = std::thread([this] {
      for (;;) {
        boost::system::error_code ec;
        tcp::socket s(io_);
        acceptor_.accept(s, ec);
        if (ec) return;
        std::lock_guard lock(mutex_);
        if (closed_) return;
        sockets_.push_back(std::move(s));
      }
    });
  }
  ~SilentServer() { close(); }
  int port() const { return acceptor_.local_endpoint().port(); }
  std::size_t accepted() const {
    std::lock_guard lock(mutex_);
    return sockets_.size();
  }
  /// Closes every connection (the client sees the server go away) and the listener.
  void close() {
    {
      std::lock_guard lock(mutex_);
      if (closed_) return;
      closed_ = true;
      for (auto& s : sockets_) {
        boost::system::error_code ec;
        s.shutdown(tcp::socket::shutdown_both, ec);
        s.close(ec);
      }
    }
    ::shutdown(acceptor_.native_handle(), SHUT_RDWR);  // wakes the blocking accept
    thread_.join();
  }

 private:
  asio::io_context io_;
  tcp::acceptor acceptor_;
  std::thread thread_;
  mutable std::mutex mutex_;
  std::vector<tcp::socket> sockets_;
  bool closed_ = false;
};

TEST(LineSyncServe, AStationRunsItsWholeUnitWhileTheSyncIsStuckConnecting) {
  COMPASS_REQUIRE_POSTGRES();
  SilentServer silent;
  // No connect_timeout: the sync's first attempt waits on the silent server for ever.
  SyncLine line(2, fmt::format("host=127.0.0.1 port={} dbname=line connect_timeout=0 sslmode=disable", silent.port()));
  ASSERT_TRUE(wait_until([&] { return silent.accepted() == 1; }, kSyncDeadline));
  EXPECT_EQ(line.sync()["state"], "syncing");
  // Both stations record a whole unit while the sync thread is inside that one attempt: neither
  // station's positions, heartbeat or store writer ever waited for it.
  EXPECT_EQ(post_start(line.port, "line1-st1", "SIM-0001"), 202);
  EXPECT_EQ(post_start(line.port, "line1-st2", "SIM-0002"), 202);
  for (const char* id : {"line1-st1", "line1-st2"}) {
    ASSERT_TRUE(line.wait_state(id, "finished")) << station(line.port, id).dump();
    const Json s = station(line.port, id);
    EXPECT_EQ(s["verdict"], "pass");
    EXPECT_EQ(s["done"], s["total"]);
  }
  for (const auto& rig : line.rigs) expect_complete_run(rig->config.db_path, 1, rig->config);
  EXPECT_EQ(silent.accepted(), 1u);  // still the first attempt: the whole runs happened during it
  EXPECT_EQ(line.sync()["state"], "syncing");
  EXPECT_EQ(line.sync()["runs_copied"], 0);
  // The server goes away: the attempt fails and the sync backs off; the service stops promptly.
  silent.close();
  ASSERT_TRUE(wait_until([&] { return line.sync()["state"] == "unreachable"; }, kSyncDeadline)) << line.sync().dump();
}

TEST(LineSync, LogsOneLinePerStateChangeNotPerAttempt) {
  COMPASS_REQUIRE_POSTGRES();
  TempDir dir;
  const auto store_path = dir.path / "runs.db";
  { (void)db::RunStore::open(store_path); }
  LineSync::Options options;
  options.retry = RetryPolicy{20ms, 100ms, -1, 0ms};
  std::mutex mutex;
  std::vector<std::string> lines;
  options.log = [&](const std::string& l) {
    std::lock_guard lock(mutex);
    lines.push_back(l);
  };
  const auto logged = [&] {
    std::lock_guard lock(mutex);
    return lines;
  };

  // A database that does not exist yet: refused (not a connection trouble), retried at the cap.
  PgServer& server = shared_server();
  const std::string name = fmt::format("later_{}", ::getpid());
  const std::string conninfo = server.conninfo(name);
  LineSync sync(conninfo, {store_path}, options);
  ASSERT_TRUE(wait_until([&] { return sync.status().failures >= 4; }, kSyncDeadline));
  EXPECT_EQ(sync.status().state, "error") << sync.status().message;
  ASSERT_EQ(logged().size(), 1u);
  EXPECT_NE(logged()[0].find(name), std::string::npos) << logged()[0];
  EXPECT_EQ(logged()[0].find('\n'), std::string::npos);
  server.exec("postgres", "CREATE DATABASE " + name);
  ASSERT_TRUE(wait_until([&] { return sync.status().state == "idle"; }, kSyncDeadline)) << sync.status().message;
  ASSERT_EQ(logged().size(), 2u);
  EXPECT_NE(logged()[1].find("reachable again"), std::string::npos) << logged()[1];
  EXPECT_EQ(sync.status().stores.at(0).store_id, db::RunStore::open_read_only(store_path).store_id());
  sync.stop();

  // Nothing listening: unreachable, retried with backoff, logged once.
  lines.clear();
  LineSync down(fmt::format("host={} port=1 dbname=line", (dir.path / "nothing").string()), {store_path}, options);
  ASSERT_TRUE(wait_until([&] { return down.status().failures >= 4; }, kSyncDeadline));
  EXPECT_EQ(down.status().state, "unreachable");
  EXPECT_EQ(logged().size(), 1u);
  down.kick();  // a kick while failing waits for the backoff: still one line
  ASSERT_TRUE(wait_until([&] { return down.status().failures >= 6; }, kSyncDeadline));
  EXPECT_EQ(logged().size(), 1u);
}

TEST(LineConfig, LinePgIsTheLineStoresConnectionString) {
  TestRig rig;
  TempDir dir;
  dir.write("st1.toml", to_toml(rig.config));
  const auto parse = [&](const std::string& line) {
    return parse_line_config(line + "[[station]]\nconfig = \"st1.toml\"\n", "line.toml", dir.path);
  };
  EXPECT_EQ(parse("[line]\npg = \"host=/run/postgresql dbname=line\"\n").pg_conninfo, "host=/run/postgresql dbname=line");
  EXPECT_EQ(parse("").pg_conninfo, "");
  for (const auto& [text, part] : std::vector<std::pair<std::string, std::string>>{
           {"[line]\npg = \"\"\n", "[line] pg: must not be empty"},
           {"[line]\npg = 3\n", "[line] pg: expected a string"},
           {"[line]\npgg = \"x\"\n", "unknown key"},
           {"line = 1\n", "[line]: must be a table"}}) {
    try {
      parse(text);
      ADD_FAILURE() << "accepted: " << text;
    } catch (const config::ConfigError& e) {
      EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
      EXPECT_EQ(std::string(e.what()).find('\n'), std::string::npos);
    }
  }
}

}  // namespace
}  // namespace compass::rig::test
