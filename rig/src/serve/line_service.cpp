// The line service: stations, their status and event stream, and the HTTP API (line_service.hpp).
#include "compass/rig/line_service.hpp"

#include <chrono>
#include <deque>
#include <map>
#include <set>
#include <sstream>
#include <string_view>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/redirect_error.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/thread_pool.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/asio/write.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "compass/db/record_writer.hpp"
#include "compass/db/run_store.hpp"
#include "compass/rig/run_output.hpp"
#include "compass/rig/station/certificate_signing.hpp"
#include "compass/rig/station/engine.hpp"
#include "compass/rig/station/unit_serial.hpp"
#include "compass/rig/station_lock.hpp"
#include "config/toml_reader.hpp"
#include "report.hpp"
#include "serve/line_sync.hpp"

namespace compass::rig {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
using tcp = asio::ip::tcp;
using Clock = std::chrono::steady_clock;
using Request = http::request<http::string_body>;
using Response = http::response<http::string_body>;
using Json = nlohmann::json;
using namespace std::chrono_literals;

namespace {

/// How long a start request waits for its run's id before it answers without one.
constexpr auto kRunIdWait = 10s;
/// An idle keep-alive connection is closed after this.
constexpr auto kIdleTimeout = 60s;
/// An event stream with nothing to say sends a comment this often (a dead client is found).
constexpr auto kEventPing = 15s;
/// How often the sync state is looked at for a change to publish.
constexpr auto kSyncWatch = 500ms;

std::string dump(const Json& j) { return j.dump(-1, ' ', false, Json::error_handler_t::replace); }

/// One store and its writer, shared by the stations that record into it.
struct StoreSlot {
  explicit StoreSlot(const std::filesystem::path& path) : store(db::RunStore::open(path)), writer(store) {}
  db::RunStore store;
  db::RecordWriter writer;
};

/// One client of GET /api/events: what is still to be sent to it.
struct EventClient {
  explicit EventClient(const asio::any_io_executor& executor) : signal(executor) {}
  std::deque<std::string> queue;
  asio::steady_timer signal;  ///< cancelled when something is queued
  bool closed = false;
};

bool constant_time_equal(std::string_view a, std::string_view b) {
  unsigned char diff = a.size() == b.size() ? 0 : 1;
  for (std::size_t i = 0; i < a.size(); ++i) diff |= static_cast<unsigned char>(a[i] ^ b[i % (b.empty() ? 1 : b.size())]);
  return diff == 0 && !b.empty();
}

}  // namespace

/// One station of the line: its engine and what the API shows of it.
struct Station {
  StationConfig config;
  StoreSlot* store = nullptr;
  StationKey key;
  std::unique_ptr<RunObserver> observer;
  std::unique_ptr<StationEngine> engine;
  std::vector<ResourceLock> claims;

  bool busy = false;     ///< a start is accepted and its run has not ended
  bool spawned = false;  ///< the engine's run_unit() is under way
  std::string state = "idle";
  std::string unit;
  db::RunId run_id = 0;
  std::string phase;
  std::string activity;
  int done = 0;
  int total = 0;
  std::optional<double> eta_s;
  std::optional<db::Verdict> verdict;
  bool marginal = false;  ///< verdict pass within the guard band: "marginal"
  std::string reason;     ///< why a finished run failed or is marginal (empty otherwise)
  std::vector<db::LimitOutcome> limits;  ///< its limits beyond the peak, as certified
  std::optional<double> peak_error_deg;
  std::string message;
  std::optional<std::string> prompt;
  bool resumable = false;

  Clock::time_point last_position{};
  double seconds_per_position = 0.0;
  int positions_seen = 0;
  std::vector<std::shared_ptr<asio::steady_timer>> begun_waiters;

  void wake_waiters() {
    for (auto& w : begun_waiters) w->cancel();
    begun_waiters.clear();
  }

  Json status() const {
    const auto or_null = [](const auto& v) { return v ? Json(*v) : Json(nullptr); };
    Json j{{"id", config.station_id},
           {"state", state},
           {"unit", unit.empty() ? Json(nullptr) : Json(unit)},
           {"run_id", run_id == 0 ? Json(nullptr) : Json(run_id)},
           {"phase", phase},
           {"done", done},
           {"total", total},
           {"eta_s", or_null(eta_s)},
           {"verdict", verdict ? Json(marginal ? "marginal" : db::to_string(*verdict)) : Json(nullptr)},
           {"peak_error_deg", or_null(peak_error_deg)},
           {"limit_deg", config.max_heading_error_deg},
           {"reason", reason.empty() ? Json(nullptr) : Json(reason)},
           {"limits", limits_json(limits)},
           {"message", message},
           {"activity", activity},
           {"prompt", or_null(prompt)},
           {"resumable", resumable}};
    j["report"] = run_id == 0 ? Json(nullptr)
                              : Json(fmt::format("/api/stations/{}/report?run={}", config.station_id, run_id));
    return j;
  }
};

struct LineService::Impl {
  explicit Impl(LineConfig c);

  // What runs on the io_context (acceptor, engines, connections) is declared after it, so it
  // goes before it.
  LineConfig config;
  asio::io_context io;
  asio::thread_pool helper{1};  ///< claims and report pages: never on the io thread
  tcp::acceptor acceptor{io};
  std::map<std::filesystem::path, std::unique_ptr<StoreSlot>> stores;
  std::vector<std::unique_ptr<Station>> stations;
  std::vector<std::shared_ptr<EventClient>> clients;
  std::set<beast::tcp_stream*> streams;  ///< open connections, closed on stop
  bool stopping = false;
  std::atomic<int> bound_port{0};
  std::unique_ptr<LineSync> sync;  ///< [line] pg: a thread of its own (line_sync.hpp)

  Json sync_status() const {
    Json j = sync ? sync->status().to_json() : Json{{"enabled", false}, {"state", "off"}};
    j["version"] = kLineApiVersion;
    return j;
  }
  asio::awaitable<void> watch_sync();

  void publish(const Json& record);
  void publish_state(const Station& st) {
    Json j = st.status();
    j["type"] = "station";
    j["station"] = st.config.station_id;
    publish(j);
  }
  Station* find(std::string_view id) {
    for (auto& s : stations) {
      if (s->config.station_id == id) return s.get();
    }
    return nullptr;
  }

  /// Runs `work` on the helper thread and resumes on the io_context with its outcome.
  template <class Result, class Work>
  asio::awaitable<Result> off_thread(Work& work);

  asio::awaitable<void> accept_loop();
  asio::awaitable<void> session(tcp::socket socket);
  asio::awaitable<void> event_stream(beast::tcp_stream& stream);
  asio::awaitable<Response> handle(Request& req);
  asio::awaitable<Response> start(Request& req, Station& st);
  Response stop_station(const Request& req, Station& st);
  asio::awaitable<Response> report(const Request& req, Station& st, std::string_view query);
  asio::awaitable<void> drive(Station& st, UnitRequest request);
  void begin_shutdown();
  void finish_if_idle();
};

namespace {

/// The observer of one station: the records of `run --json` (RunOutput writes them; each gets
/// the station's id) and the station's status.
class StationObserver final : public RunObserver {
 public:
  StationObserver(LineService::Impl& line, Station& st) : line_(line), st_(st), json_(OutputMode::json, buffer_) {}

  void event(db::EventLevel level, std::string_view kind, std::string_view detail, EventRole role) override {
    json_.event(level, kind, detail, role);
    forward();
    if (level != db::EventLevel::debug) st_.message = std::string(detail);
    if (kind == "identity_mismatch") st_.prompt = std::string(detail);
    line_.publish_state(st_);
  }
  void progress(const ProgressState& s) override {
    st_.phase = s.phase;
    st_.activity = s.activity;
    st_.done = std::max(0, st_.total - s.remaining_total);
    if (s.activity.rfind("waiting: ", 0) == 0) {
      st_.prompt = s.activity.substr(9);
    } else if (st_.prompt && st_.state == "running" && s.activity.rfind("waiting", 0) != 0) {
      st_.prompt.reset();
    }
    if (st_.positions_seen > 0) st_.eta_s = s.remaining_total * st_.seconds_per_position;
    line_.publish_state(st_);
  }
  void position(const PositionReport& p) override {
    const auto now = Clock::now();
    const double dt = std::chrono::duration<double>(now - st_.last_position).count();
    st_.last_position = now;
    ++st_.positions_seen;
    st_.seconds_per_position = st_.positions_seen == 1 ? dt : 0.8 * st_.seconds_per_position + 0.2 * dt;
    json_.position(p);
    forward();
  }
  void summary(const RunSummary& s) override {
    json_.summary(s);
    forward();
    st_.verdict = s.verdict;
    st_.marginal = s.marginal;
    st_.reason = s.verdict != db::Verdict::pass || s.marginal ? s.reason : std::string();
    st_.limits = s.limits;
    if (s.certified) st_.peak_error_deg = s.peak_error_deg;
  }
  void run_begun(db::RunId run_id) override {
    st_.run_id = run_id;
    st_.wake_waiters();
    line_.publish_state(st_);
  }

 private:
  void forward() {
    const std::string text = buffer_.str();
    buffer_.str(std::string());
    buffer_.clear();
    std::size_t from = 0;
    while (from < text.size()) {
      std::size_t end = text.find('\n', from);
      if (end == std::string::npos) end = text.size();
      Json record = Json::parse(text.substr(from, end - from), nullptr, false);
      from = end + 1;
      if (record.is_discarded() || !record.is_object()) continue;
      record["station"] = st_.config.station_id;
      line_.publish(record);
    }
  }

  LineService::Impl& line_;
  Station& st_;
  std::ostringstream buffer_;
  RunOutput json_;
};

Response reply(const Request& req, http::status status, std::string body,
               std::string_view type = "application/json") {
  Response res{status, req.version()};
  res.set(http::field::server, "compass-rig");
  res.set(http::field::content_type, beast::string_view(type.data(), type.size()));
  res.set(http::field::cache_control, "no-store");
  res.set("X-Content-Type-Options", "nosniff");
  res.body() = std::move(body);
  return res;
}

Response error_reply(const Request& req, http::status status, const std::string& message) {
  return reply(req, status, dump(Json{{"error", message}}) + "\n");
}

Response not_allowed(const Request& req, std::string_view allow) {
  Response res = error_reply(req, http::status::method_not_allowed,
                             fmt::format("{} is not allowed here (allowed: {})", std::string(req.method_string()), allow));
  res.set(http::field::allow, beast::string_view(allow.data(), allow.size()));
  return res;
}

}  // namespace

LineService::Impl::Impl(LineConfig c) : config(std::move(c)) {
  for (const StationConfig& sc : config.stations) {
    auto st = std::make_unique<Station>();
    st->config = sc;
    st->key = load_station_key(st->config);
    std::error_code ec;
    std::filesystem::path canonical = std::filesystem::weakly_canonical(st->config.db_path, ec);
    if (ec) canonical = std::filesystem::absolute(st->config.db_path);
    auto& slot = stores[canonical];
    if (!slot) slot = std::make_unique<StoreSlot>(st->config.db_path);
    st->store = slot.get();
    st->total = static_cast<int>(st->config.schedule.positions.size() + st->config.verify.positions.size());
    st->observer = std::make_unique<StationObserver>(*this, *st);
    st->engine = std::make_unique<StationEngine>(io.get_executor(), st->config, st->store->store, st->store->writer,
                                                 *st->observer, st->key);
    stations.push_back(std::move(st));
  }
  boost::system::error_code ec;
  const tcp::endpoint endpoint(asio::ip::make_address(config.listen_host), static_cast<unsigned short>(config.listen_port));
  acceptor.open(endpoint.protocol(), ec);
  if (!ec) acceptor.set_option(asio::socket_base::reuse_address(true), ec);
  if (!ec) acceptor.bind(endpoint, ec);
  if (!ec) acceptor.listen(asio::socket_base::max_listen_connections, ec);
  if (ec)
    throw std::runtime_error(fmt::format("{}: [serve] listen: cannot listen on {}:{}: {}", config.source_name,
                                         config.listen_host, config.listen_port, ec.message()));
  bound_port = acceptor.local_endpoint().port();
  if (!config.pg_conninfo.empty()) {
    std::vector<std::filesystem::path> paths;
    for (const auto& [path, slot] : stores) paths.push_back(path);
    sync = std::make_unique<LineSync>(config.pg_conninfo, std::move(paths), LineSync::Options{});
  }
}

asio::awaitable<void> LineService::Impl::watch_sync() {
  std::uint64_t seen = 0;
  asio::steady_timer tick(io);
  boost::system::error_code ec;
  while (!stopping) {
    const LineSyncStatus s = sync->status();
    if (s.generation != seen) {
      seen = s.generation;
      Json j = s.to_json();
      j["type"] = "sync";
      publish(j);
    }
    tick.expires_after(kSyncWatch);
    co_await tick.async_wait(asio::redirect_error(asio::use_awaitable, ec));
  }
}

void LineService::Impl::publish(const Json& record) {
  const std::string frame = "data: " + dump(record) + "\n\n";
  for (auto& client : clients) {
    if (client->closed) continue;
    if (client->queue.size() >= kMaxQueuedEvents) {
      client->closed = true;  // too slow: dropped rather than waited for
    } else {
      client->queue.push_back(frame);
    }
    client->signal.cancel();
  }
  std::erase_if(clients, [](const auto& c) { return c->closed; });
}

template <class Result, class Work>
asio::awaitable<Result> LineService::Impl::off_thread(Work& work) {
  struct Outcome {
    std::optional<Result> value;
    std::exception_ptr error;
  };
  auto outcome = std::make_shared<Outcome>();
  auto done = std::make_shared<asio::steady_timer>(io, Clock::time_point::max());
  asio::post(helper, [&work, outcome, done, this] {
    try {
      outcome->value.emplace(work());
    } catch (...) {
      outcome->error = std::current_exception();
    }
    asio::post(io, [done] { done->cancel(); });
  });
  // Only the helper's post cancels the timer (it never expires), and that post cannot run before
  // this wait starts: the outcome is read after the helper wrote it.
  boost::system::error_code ec;
  co_await done->async_wait(asio::redirect_error(asio::use_awaitable, ec));
  if (outcome->error) std::rethrow_exception(outcome->error);
  co_return std::move(*outcome->value);
}

asio::awaitable<void> LineService::Impl::accept_loop() {
  while (acceptor.is_open()) {
    boost::system::error_code ec;
    tcp::socket socket = co_await acceptor.async_accept(asio::redirect_error(asio::use_awaitable, ec));
    if (ec) {
      if (!acceptor.is_open()) break;
      // Out of descriptors or the like: try again a little later instead of spinning.
      asio::steady_timer pause(io, 100ms);
      co_await pause.async_wait(asio::redirect_error(asio::use_awaitable, ec));
      continue;
    }
    asio::co_spawn(io, session(std::move(socket)), asio::detached);
  }
}

asio::awaitable<void> LineService::Impl::session(tcp::socket socket) {
  beast::tcp_stream stream(std::move(socket));
  streams.insert(&stream);
  struct Forget {
    std::set<beast::tcp_stream*>& set;
    beast::tcp_stream* stream;
    ~Forget() { set.erase(stream); }
  } forget{streams, &stream};
  beast::flat_buffer buffer;
  boost::system::error_code ec;
  while (!stopping) {
    http::request_parser<http::string_body> parser;
    parser.body_limit(kMaxRequestBodyBytes);
    parser.header_limit(16 * 1024);
    stream.expires_after(kIdleTimeout);
    co_await http::async_read(stream, buffer, parser, asio::redirect_error(asio::use_awaitable, ec));
    if (ec) {
      std::optional<Response> refusal;
      Request dummy;
      dummy.version(11);
      if (ec == http::error::body_limit) {
        refusal = error_reply(dummy, http::status::payload_too_large,
                              fmt::format("the request body is larger than {} bytes", kMaxRequestBodyBytes));
      } else if (ec == http::error::header_limit) {
        refusal = error_reply(dummy, http::status::request_header_fields_too_large, "the request head is too large");
      } else if (ec.category() == make_error_code(http::error::bad_target).category() && ec != http::error::end_of_stream &&
                 ec != http::error::partial_message) {
        refusal = error_reply(dummy, http::status::bad_request, "malformed HTTP request: " + ec.message());
      }
      if (refusal) {
        refusal->keep_alive(false);
        refusal->prepare_payload();
        co_await http::async_write(stream, *refusal, asio::redirect_error(asio::use_awaitable, ec));
      }
      break;
    }
    Request req = parser.release();
    const std::string_view target(req.target().data(), req.target().size());
    if (target.substr(0, target.find('?')) == "/api/events" && req.method() == http::verb::get) {
      co_await event_stream(stream);
      break;
    }
    Response res = co_await handle(req);
    res.keep_alive(req.keep_alive() && !stopping);
    res.prepare_payload();
    if (req.method() == http::verb::head) res.body().clear();
    stream.expires_after(kIdleTimeout);
    co_await http::async_write(stream, res, asio::redirect_error(asio::use_awaitable, ec));
    if (ec || !res.keep_alive()) break;
  }
  stream.socket().shutdown(tcp::socket::shutdown_send, ec);
  stream.socket().close(ec);
}

asio::awaitable<void> LineService::Impl::event_stream(beast::tcp_stream& stream) {
  stream.expires_never();
  auto client = std::make_shared<EventClient>(io.get_executor());
  client->queue.push_back(
      "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\nConnection: close\r\n"
      "X-Content-Type-Options: nosniff\r\n\r\nretry: 2000\n\n");
  Json hello{{"type", "hello"}, {"version", kLineApiVersion}, {"stations", Json::array()}};
  for (const auto& st : stations) hello["stations"].push_back(st->config.station_id);
  client->queue.push_back("data: " + dump(hello) + "\n\n");
  for (const auto& st : stations) {
    Json j = st->status();
    j["type"] = "station";
    j["station"] = st->config.station_id;
    client->queue.push_back("data: " + dump(j) + "\n\n");
  }
  if (sync) {
    Json j = sync_status();
    j["type"] = "sync";
    client->queue.push_back("data: " + dump(j) + "\n\n");
  }
  clients.push_back(client);
  boost::system::error_code ec;
  while (!client->closed && !stopping) {
    if (client->queue.empty()) {
      client->signal.expires_after(kEventPing);
      co_await client->signal.async_wait(asio::redirect_error(asio::use_awaitable, ec));
      if (!ec && client->queue.empty()) client->queue.push_back(": ping\n\n");
      continue;
    }
    std::string chunk;
    while (!client->queue.empty() && chunk.size() < 64 * 1024) {
      chunk += client->queue.front();
      client->queue.pop_front();
    }
    co_await asio::async_write(stream.socket(), asio::buffer(chunk), asio::redirect_error(asio::use_awaitable, ec));
    if (ec) break;
  }
  client->closed = true;
  std::erase_if(clients, [&](const auto& c) { return c == client; });
}

asio::awaitable<Response> LineService::Impl::handle(Request& req) {
  const std::string_view target(req.target().data(), req.target().size());
  const std::size_t q = target.find('?');
  const std::string_view path = target.substr(0, q);
  const std::string_view query = q == std::string_view::npos ? std::string_view() : target.substr(q + 1);
  const bool get = req.method() == http::verb::get || req.method() == http::verb::head;
  if (path == "/" || path == "/index.html") {
    if (!get) co_return not_allowed(req, "GET, HEAD");
    Response res = reply(req, http::status::ok, operator_panel_html(), "text/html; charset=utf-8");
    res.set("Content-Security-Policy",
            "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; connect-src 'self'; "
            "img-src 'self' data:; frame-ancestors 'none'");
    co_return res;
  }
  if (path == "/api/events") co_return not_allowed(req, "GET");
  if (path == "/api/sync") {
    if (!get) co_return not_allowed(req, "GET, HEAD");
    co_return reply(req, http::status::ok, dump(sync_status()) + "\n");
  }
  if (path == "/api/stations") {
    if (!get) co_return not_allowed(req, "GET, HEAD");
    Json j{{"version", kLineApiVersion}, {"stations", Json::array()}};
    for (const auto& st : stations) j["stations"].push_back(st->status());
    co_return reply(req, http::status::ok, dump(j) + "\n");
  }
  constexpr std::string_view prefix = "/api/stations/";
  if (path.substr(0, prefix.size()) != prefix) co_return error_reply(req, http::status::not_found, "no such resource");
  const std::string_view rest = path.substr(prefix.size());
  const std::size_t slash = rest.find('/');
  const std::string_view id = rest.substr(0, slash);
  const std::string_view action = slash == std::string_view::npos ? std::string_view() : rest.substr(slash + 1);
  const bool post_action = action == "start" || action == "stop";
  if (!post_action && action != "" && action != "report")
    co_return error_reply(req, http::status::not_found, "no such resource");
  if (post_action) {
    if (req.method() != http::verb::post) co_return not_allowed(req, "POST");
    if (!config.token.empty()) {
      const auto header = req[http::field::authorization];
      const std::string_view given(header.data(), header.size());
      if (given.substr(0, 7) != "Bearer " || !constant_time_equal(given.substr(7), config.token)) {
        Response res = error_reply(req, http::status::unauthorized, "this request needs Authorization: Bearer <token>");
        res.set(http::field::www_authenticate, "Bearer");
        co_return res;
      }
    }
  } else if (!get) {
    co_return not_allowed(req, "GET, HEAD");
  }
  Station* st = find(id);
  if (st == nullptr)
    co_return error_reply(req, http::status::not_found, fmt::format("no station \"{}\" on this line", std::string(id).substr(0, 64)));
  if (action == "start") co_return co_await start(req, *st);
  if (action == "stop") co_return stop_station(req, *st);
  if (action == "report") co_return co_await report(req, *st, query);
  co_return reply(req, http::status::ok, dump(st->status()) + "\n");
}

asio::awaitable<Response> LineService::Impl::start(Request& req, Station& st) {
  const Json body = Json::parse(req.body(), nullptr, false);
  if (body.is_discarded()) co_return error_reply(req, http::status::bad_request, "the body is not JSON");
  if (!body.is_object())
    co_return error_reply(req, http::status::bad_request, R"(the body must be an object {"unit": "SN", "resume": false})");
  for (const auto& [key, value] : body.items()) {
    if (key != "unit" && key != "resume")
      co_return error_reply(req, http::status::bad_request,
                            fmt::format("unknown key \"{}\" (known: unit, resume)", config::message_text(key, 40)));
  }
  if (!body.contains("unit")) co_return error_reply(req, http::status::bad_request, "unit: missing (the unit's serial)");
  if (!body["unit"].is_string()) co_return error_reply(req, http::status::bad_request, "unit: expected a string");
  UnitRequest request;
  request.unit_serial = body["unit"].get<std::string>();
  if (const std::string problem = unit_serial_problem(request.unit_serial); !problem.empty())
    co_return error_reply(req, http::status::bad_request, "unit: " + problem);
  if (body.contains("resume")) {
    if (!body["resume"].is_boolean()) co_return error_reply(req, http::status::bad_request, "resume: expected true or false");
    request.resume = body["resume"].get<bool>();
  }
  if (stopping) co_return error_reply(req, http::status::service_unavailable, "the line service is stopping");
  if (st.busy)
    co_return error_reply(req, http::status::conflict,
                          fmt::format("station {} is busy: {} unit {}", st.config.station_id, st.state, st.unit));
  st.busy = true;
  // The claims resolve host names and lock files: off the io thread.
  const StationConfig& sc = st.config;
  const std::string serial = request.unit_serial;
  auto claim = [&sc, &serial] { return claim_station(sc, serial); };
  std::vector<ResourceLock> claims;
  try {
    claims = co_await off_thread<std::vector<ResourceLock>>(claim);
  } catch (const ResourceBusy& e) {
    st.busy = false;
    co_return error_reply(req, http::status::conflict, e.what());
  } catch (const std::exception& e) {
    st.busy = false;
    co_return error_reply(req, http::status::internal_server_error, e.what());
  }
  if (stopping) {
    st.busy = false;
    finish_if_idle();
    co_return error_reply(req, http::status::service_unavailable, "the line service is stopping");
  }
  st.claims = std::move(claims);
  st.state = "running";
  st.unit = request.unit_serial;
  st.run_id = 0;
  st.phase = "connect";
  st.activity.clear();
  st.done = 0;
  st.eta_s.reset();
  st.verdict.reset();
  st.marginal = false;
  st.reason.clear();
  st.limits.clear();
  st.peak_error_deg.reset();
  st.message.clear();
  st.prompt.reset();
  st.resumable = false;
  st.positions_seen = 0;
  st.last_position = Clock::now();
  st.spawned = true;
  publish_state(st);
  auto waiter = std::make_shared<asio::steady_timer>(io, kRunIdWait);
  st.begun_waiters.push_back(waiter);
  asio::co_spawn(io, drive(st, request), asio::detached);
  boost::system::error_code ec;
  co_await waiter->async_wait(asio::redirect_error(asio::use_awaitable, ec));
  Json j{{"station", st.config.station_id}, {"run_id", st.run_id == 0 ? Json(nullptr) : Json(st.run_id)},
         {"state", st.state}};
  if (st.state != "running") j["message"] = st.message;
  co_return reply(req, http::status::accepted, dump(j) + "\n");
}

Response LineService::Impl::stop_station(const Request& req, Station& st) {
  if (!st.busy || !st.spawned || (st.state != "running" && st.state != "stopping"))
    return error_reply(req, http::status::conflict, fmt::format("station {} has no run in progress", st.config.station_id));
  st.engine->request_stop(StopRequest{0});
  st.state = "stopping";
  publish_state(st);
  return reply(req, http::status::accepted, dump(Json{{"station", st.config.station_id}, {"state", st.state}}) + "\n");
}

asio::awaitable<Response> LineService::Impl::report(const Request& req, Station& st, std::string_view query) {
  db::RunId run_id = 0;
  constexpr std::string_view key = "run=";
  if (query.substr(0, key.size()) == key) {
    const std::string_view digits = query.substr(key.size());
    if (!digits.empty() && digits.size() < 18 &&
        std::all_of(digits.begin(), digits.end(), [](char c) { return c >= '0' && c <= '9'; }))
      run_id = std::stoll(std::string(digits));
  }
  if (run_id == 0) co_return error_reply(req, http::status::bad_request, "report: expected ?run=<run id>");
  const std::filesystem::path db_path = st.config.db_path;
  const std::string station_id = st.config.station_id;
  auto work = [&]() -> std::optional<std::string> {
    db::RunStore store = db::RunStore::open(db_path, db::RunStore::Mode::read_only);
    const auto run = store.run(run_id);
    if (!run || run->station_id != station_id) return std::nullopt;
    std::error_code ec;
    const auto absolute = std::filesystem::absolute(db_path, ec);
    return unit_report_html(store, run->unit_serial, run_id, ec ? db_path.string() : absolute.string());
  };
  std::optional<std::string> html;
  try {
    html = co_await off_thread<std::optional<std::string>>(work);
  } catch (const std::exception& e) {
    co_return error_reply(req, http::status::internal_server_error, e.what());
  }
  if (!html)
    co_return error_reply(req, http::status::not_found, fmt::format("station {} has no run {}", station_id, run_id));
  co_return reply(req, http::status::ok, std::move(*html), "text/html; charset=utf-8");
}

asio::awaitable<void> LineService::Impl::drive(Station& st, UnitRequest request) {
  RunResult result;
  try {
    result = co_await st.engine->run_unit(request);
  } catch (const std::exception& e) {
    result.exit_code = kExitError;
    result.message = e.what();
  }
  // The claims go on the helper thread too (closing lock files), and before the station is
  // free again: the next start finds them released.
  auto claims = std::make_shared<std::vector<ResourceLock>>(std::move(st.claims));
  auto release = [claims] {
    claims->clear();
    return true;
  };
  try {
    (void)co_await off_thread<bool>(release);
  } catch (const std::exception&) {
  }
  if (result.verdict && (result.exit_code == kExitPass || result.exit_code == kExitFail)) {
    st.state = "finished";
  } else if (result.exit_code == kExitAborted || result.exit_code >= 128) {
    st.state = "aborted";
  } else {
    st.state = "error";
  }
  st.verdict = result.verdict;
  st.marginal = result.marginal;
  if (st.state == "finished") {
    st.peak_error_deg = result.peak_error_deg;
    st.done = st.total;
    st.eta_s = 0.0;
  }
  if (!result.message.empty()) st.message = result.message;
  st.resumable = st.state != "finished" && st.run_id != 0 && result.message.find("--resume") != std::string::npos;
  st.activity.clear();
  if (st.prompt && st.prompt->find("identity") == std::string::npos && st.prompt->find("serial") == std::string::npos)
    st.prompt.reset();
  st.busy = false;
  st.spawned = false;
  st.wake_waiters();
  publish_state(st);
  if (sync) sync->kick();  // its run ended: copied by the sync thread, never here
  if (stopping) finish_if_idle();
}

void LineService::Impl::begin_shutdown() {
  if (stopping) return;
  stopping = true;
  boost::system::error_code ec;
  acceptor.close(ec);
  for (auto& st : stations) {
    if (st->spawned) st->engine->request_stop(StopRequest{0});
  }
  finish_if_idle();
}

void LineService::Impl::finish_if_idle() {
  for (auto& st : stations) {
    if (st->busy) return;
  }
  for (auto& client : clients) {
    client->closed = true;
    client->signal.cancel();
  }
  clients.clear();
  for (beast::tcp_stream* s : streams) {
    boost::system::error_code ec;
    s->socket().close(ec);
  }
}

LineService::LineService(LineConfig config) : impl_(std::make_unique<Impl>(std::move(config))) {}

LineService::~LineService() {
  impl_->helper.join();
}

int LineService::port() const noexcept { return impl_->bound_port; }

void LineService::run() {
  asio::co_spawn(impl_->io, impl_->accept_loop(), asio::detached);
  if (impl_->sync) asio::co_spawn(impl_->io, impl_->watch_sync(), asio::detached);
  impl_->io.run();
  if (impl_->sync) impl_->sync->stop();  // once the stations have ended
}

void LineService::stop() {
  asio::post(impl_->io, [impl = impl_.get()] { impl->begin_shutdown(); });
}

}  // namespace compass::rig
