// A headless chromium for the panel's browser tests, and a small client of its DevTools
// protocol over a Beast websocket (no node, no npm).
//
// Flow: Chromium::launch() starts the system chromium in a process group of its own with a
// temporary profile and --remote-debugging-port=0, reads the port it chose from the profile's
// DevToolsActivePort and opens the first page target; DevTools::call() sends one command and
// reads until its answer (any event in between is skipped), each read under a deadline, so a
// hung browser fails the test instead of hanging it. The destructor kills the whole group, and
// PR_SET_PDEATHSIG kills the browser if the test process dies without unwinding.
//
// Thread safety: none; one test thread drives one browser.
#pragma once

#include <fcntl.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/connect.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/core/detail/base64.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>
#include <nlohmann/json.hpp>

#include "rig_test_support.hpp"

namespace compass::rig::test {

/// The chromium executable: $COMPASS_CHROMIUM, else `chromium` on PATH; nullopt when absent.
inline std::optional<std::filesystem::path> find_chromium() {
  if (const char* given = std::getenv("COMPASS_CHROMIUM"); given != nullptr && *given != '\0') {
    if (::access(given, X_OK) == 0) return std::filesystem::path(given);
    return std::nullopt;
  }
  const char* path = std::getenv("PATH");
  std::stringstream dirs(path != nullptr ? path : "/usr/bin:/bin");
  for (std::string dir; std::getline(dirs, dir, ':');) {
    if (dir.empty()) continue;
    const std::filesystem::path candidate = std::filesystem::path(dir) / "chromium";
    if (::access(candidate.c_str(), X_OK) == 0) return candidate;
  }
  return std::nullopt;
}

/// One DevTools session on a page target.
class DevTools {
 public:
  using Json = nlohmann::json;
  static constexpr auto kReplyTimeout = std::chrono::seconds(60);

  DevTools(int port, const std::string& path) : ws_(io_) {
    namespace asio = boost::asio;
    ws_.next_layer().connect(
        asio::ip::tcp::endpoint(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)));
    ws_.read_message_max(64 * 1024 * 1024);  // screenshots
    ws_.handshake("127.0.0.1:" + std::to_string(port), path);
  }

  /// Sends `method` and returns its result; throws with chromium's error or on the deadline.
  Json call(const std::string& method, const Json& params = Json::object()) {
    const int id = ++next_id_;
    ws_.write(boost::asio::buffer(Json{{"id", id}, {"method", method}, {"params", params}}.dump()));
    for (;;) {
      const Json message = read_message();
      if (!message.contains("id") || message["id"] != id) continue;  // an event, or an old answer
      if (message.contains("error")) throw std::runtime_error(method + ": " + message["error"].dump());
      return message["result"];
    }
  }

  /// The value of a JavaScript expression (promises awaited); throws on a JavaScript exception.
  Json evaluate(const std::string& expression) {
    const Json result =
        call("Runtime.evaluate", {{"expression", expression}, {"returnByValue", true}, {"awaitPromise", true}});
    if (result.contains("exceptionDetails"))
      throw std::runtime_error("javascript: " + expression + ": " + result["exceptionDetails"].dump());
    return result["result"].value("value", Json());
  }

  /// Polls `expression` until it is true (a condition with a deadline, never a blind sleep).
  bool wait_for(const std::string& expression, std::chrono::milliseconds timeout) {
    return wait_until([&] { return evaluate(expression) == true; }, timeout);
  }

  /// A left click at the centre of the element `selector` (scrolled into view first), as a
  /// user's: the page sees mousedown, mouseup and click, and focus moves.
  void click(const std::string& selector) {
    const Json at = evaluate("(() => { const e = document.querySelector(" + Json(selector).dump() +
                             "); if (!e) return null; e.scrollIntoView({block: 'center'});"
                             " const r = e.getBoundingClientRect();"
                             " return {x: r.x + r.width / 2, y: r.y + r.height / 2}; })()");
    if (!at.is_object()) throw std::runtime_error("no element " + selector + " to click");
    for (const char* type : {"mousePressed", "mouseReleased"}) {
      call("Input.dispatchMouseEvent",
           {{"type", type}, {"x", at["x"]}, {"y", at["y"]}, {"button", "left"}, {"clickCount", 1}});
    }
  }

  /// Types `text` into the focused element (as an input method or a scanner would).
  void type(const std::string& text) { call("Input.insertText", {{"text", text}}); }

  /// Presses and releases Enter on the focused element (a scanner ends a serial with it).
  void press_enter() {
    call("Input.dispatchKeyEvent", {{"type", "keyDown"}, {"key", "Enter"}, {"code", "Enter"},
                                    {"windowsVirtualKeyCode", 13}, {"text", "\r"}});
    call("Input.dispatchKeyEvent",
         {{"type", "keyUp"}, {"key", "Enter"}, {"code", "Enter"}, {"windowsVirtualKeyCode", 13}});
  }

  /// The page as a PNG file.
  void screenshot(const std::filesystem::path& file) {
    const std::string data = call("Page.captureScreenshot", {{"format", "png"}})["data"];
    std::string png(boost::beast::detail::base64::decoded_size(data.size()), '\0');
    const auto [written, read] = boost::beast::detail::base64::decode(png.data(), data.data(), data.size());
    (void)read;
    png.resize(written);
    std::ofstream(file, std::ios::binary) << png;
  }

 private:
  Json read_message() {
    boost::beast::flat_buffer buffer;
    boost::system::error_code ec;
    bool done = false;
    ws_.async_read(buffer, [&](boost::system::error_code e, std::size_t) {
      ec = e;
      done = true;
    });
    io_.restart();
    io_.run_for(kReplyTimeout);
    if (!done) {
      boost::system::error_code ignored;
      ws_.next_layer().close(ignored);  // completes the read with an error
      io_.restart();
      io_.run();
      throw std::runtime_error("chromium did not answer within 60 s");
    }
    if (ec) throw std::runtime_error("DevTools connection: " + ec.message());
    return Json::parse(boost::beast::buffers_to_string(buffer.data()));
  }

  boost::asio::io_context io_;
  boost::beast::websocket::stream<boost::asio::ip::tcp::socket> ws_;
  int next_id_ = 0;
};

/// A headless chromium with a profile of its own, killed (its whole process group) on
/// destruction.
class Chromium {
 public:
  static constexpr auto kStartTimeout = std::chrono::seconds(90);

  explicit Chromium(const std::filesystem::path& executable, int width = 1280, int height = 800) {
    const std::filesystem::path profile = profile_.path / "profile";
    std::filesystem::create_directories(profile);
    log_path_ = profile_.path / "chromium.log";
    std::vector<std::string> args = {
        executable.string(), "--headless=new",
        // the sandbox needs user namespaces or a setuid helper, which containers and root lack;
        // the page is the test's own, on loopback
        "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
        "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--mute-audio", "--hide-scrollbars",
        "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
        "--user-data-dir=" + profile.string(), "--window-size=" + std::to_string(width) + "," + std::to_string(height),
        "about:blank"};
    std::vector<char*> argv;
    for (std::string& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    const int log_fd = ::open(log_path_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (log_fd < 0) throw std::runtime_error("cannot create " + log_path_.string());
    const pid_t parent = ::getpid();
    pid_ = ::fork();
    if (pid_ == 0) {
      // only async-signal-safe calls between fork and exec (the test process has threads)
      ::setpgid(0, 0);
      ::prctl(PR_SET_PDEATHSIG, SIGKILL);
      if (::getppid() != parent) ::_exit(127);
      ::dup2(log_fd, 1);
      ::dup2(log_fd, 2);
      const int null_fd = ::open("/dev/null", O_RDONLY);
      if (null_fd >= 0) ::dup2(null_fd, 0);
      ::execv(argv[0], argv.data());
      ::_exit(127);
    }
    ::close(log_fd);
    if (pid_ < 0) throw std::runtime_error("fork failed");
    ::setpgid(pid_, pid_);  // also here: no race with the kill below

    // The port chromium chose, and the browser's path, are the two lines of DevToolsActivePort.
    const std::filesystem::path active = profile / "DevToolsActivePort";
    int port = 0;
    const bool up = wait_until(
        [&] {
          if (exited()) return true;
          std::ifstream in(active);
          std::string port_line, path_line;
          if (!std::getline(in, port_line) || !std::getline(in, path_line)) return false;
          port = std::atoi(port_line.c_str());
          return port > 0;
        },
        kStartTimeout);
    if (!up || port <= 0) {
      const std::string why = exited() ? "exited" : "wrote no DevToolsActivePort within 90 s";
      kill_all();
      throw std::runtime_error("chromium " + why + "; its log: " + log_tail());
    }
    port_ = port;
    page_path_ = first_page_path();
  }

  ~Chromium() { kill_all(); }
  Chromium(const Chromium&) = delete;
  Chromium& operator=(const Chromium&) = delete;

  int port() const { return port_; }
  /// The websocket path of the page target chromium opened (about:blank).
  const std::string& page_path() const { return page_path_; }
  std::string log_tail() const {
    std::ifstream in(log_path_);
    std::stringstream s;
    s << in.rdbuf();
    const std::string text = s.str();
    return text.size() > 2000 ? text.substr(text.size() - 2000) : text;
  }

 private:
  /// The browser has exited (not reaped: its zombie keeps the process group's id for kill()).
  bool exited() {
    siginfo_t info{};
    return ::waitid(P_PID, static_cast<id_t>(pid_), &info, WEXITED | WNOHANG | WNOWAIT) == 0 && info.si_pid == pid_;
  }

  std::string first_page_path() {
    namespace http = boost::beast::http;
    boost::asio::io_context io;
    boost::asio::ip::tcp::socket socket(io);
    socket.connect(boost::asio::ip::tcp::endpoint(boost::asio::ip::make_address("127.0.0.1"),
                                                  static_cast<unsigned short>(port_)));
    http::request<http::empty_body> req{http::verb::get, "/json/list", 11};
    req.set(http::field::host, "127.0.0.1:" + std::to_string(port_));
    http::write(socket, req);
    boost::beast::flat_buffer buffer;
    http::response<http::string_body> res;
    http::read(socket, buffer, res);
    for (const auto& target : nlohmann::json::parse(res.body())) {
      if (target.value("type", "") != "page") continue;
      const std::string url = target.value("webSocketDebuggerUrl", "");
      const auto at = url.find("/devtools/");
      if (at != std::string::npos) return url.substr(at);
    }
    throw std::runtime_error("chromium lists no page target: " + res.body());
  }

  void kill_all() {
    if (pid_ <= 0) return;
    ::kill(-pid_, SIGTERM);
    if (!wait_until([&] { return exited(); }, std::chrono::seconds(15))) ::kill(-pid_, SIGKILL);
    ::kill(-pid_, SIGKILL);  // its helpers (zygote, renderers), whatever the browser left
    int status = 0;
    ::waitpid(pid_, &status, 0);
    pid_ = -1;
  }

  TempDir profile_;
  std::filesystem::path log_path_;
  pid_t pid_ = -1;
  int port_ = 0;
  std::string page_path_;
};

}  // namespace compass::rig::test
