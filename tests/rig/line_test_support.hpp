// Shared pieces of the line service's tests: a line of simulated stations served in-process on a
// free loopback port, and a small blocking HTTP client (Beast) for its API.
#pragma once

#include <chrono>
#include <functional>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "compass/rig/line_service.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {

namespace line_http = boost::beast::http;

using namespace std::chrono_literals;
using LineJson = nlohmann::json;

inline constexpr auto kRunDeadline = 240s;  // a whole run on a busy machine

struct Reply {
  int status = 0;
  std::string body;
  std::string allow;
  LineJson json() const { return LineJson::parse(body, nullptr, false); }
};

inline Reply request(int port, line_http::verb verb, const std::string& target, const std::string& body = "",
              const std::string& token = "") {
  boost::asio::io_context io;
  boost::asio::ip::tcp::socket socket(io);
  socket.connect(boost::asio::ip::tcp::endpoint(boost::asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)));
  line_http::request<line_http::string_body> req{verb, target, 11};
  req.set(line_http::field::host, "127.0.0.1");
  if (!token.empty()) req.set(line_http::field::authorization, "Bearer " + token);
  if (verb == line_http::verb::post) {
    req.set(line_http::field::content_type, "application/json");
    req.body() = body;
  }
  req.prepare_payload();
  line_http::write(socket, req);
  boost::beast::flat_buffer buffer;
  line_http::response<line_http::string_body> res;
  line_http::read(socket, buffer, res);
  Reply r;
  r.status = static_cast<int>(res.result_int());
  r.body = res.body();
  r.allow = std::string(res[line_http::field::allow]);
  return r;
}

inline LineJson stations(int port) { return request(port, line_http::verb::get, "/api/stations").json(); }

inline LineJson station(int port, const std::string& id) {
  const LineJson all = stations(port);  // kept: a range-for over a temporary's member would dangle
  for (const LineJson& s : all["stations"]) {
    if (s["id"] == id) return s;
  }
  return LineJson();
}

/// A line of simulated stations served on a free loopback port.
struct TestLine {
  TempDir dir;
  std::vector<std::unique_ptr<TestRig>> rigs;
  std::unique_ptr<LineService> service;
  std::thread thread;
  int port = 0;
  std::string token;

  /// `tweak` changes each station's configuration before it is written.
  explicit TestLine(int stations, const std::string& token_text = "",
                    const std::function<void(StationConfig&)>& tweak = {})
      : token(token_text) {
    std::string line = "[serve]\nlisten = \"127.0.0.1:0\"\n";
    if (!token.empty()) {
      dir.write("line.token", token + "\n");
      line += "token_file = \"line.token\"\n";
    }
    for (int i = 0; i < stations; ++i) {
      auto rig = std::make_unique<TestRig>(fmt::format("SIM-000{}", i + 1));
      rig->config.station_id = fmt::format("line1-st{}", i + 1);
      if (tweak) tweak(rig->config);
      dir.write(fmt::format("st{}.toml", i + 1), to_toml(rig->config));
      line += fmt::format("[[station]]\nconfig = \"st{}.toml\"\n", i + 1);
      rigs.push_back(std::move(rig));
    }
    const auto path = dir.write("line.toml", line);
    service = std::make_unique<LineService>(load_line_config(path));
    port = service->port();
    thread = std::thread([this] { service->run(); });
  }
  ~TestLine() {
    service->stop();
    thread.join();
  }
  Reply start(const std::string& id, const std::string& unit, bool resume = false) const {
    return request(port, line_http::verb::post, "/api/stations/" + id + "/start",
                   LineJson{{"unit", unit}, {"resume", resume}}.dump(), token);
  }
  bool wait_state(const std::string& id, const std::string& state, std::chrono::seconds timeout = kRunDeadline) const {
    return wait_until([&] { return station(port, id)["state"] == state; }, timeout);
  }
};

}  // namespace compass::rig::test
