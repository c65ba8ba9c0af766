// Helpers shared by the compass integration tests: running one driver coroutine to completion
// on an io_context, a thread-safe true attitude for the simulated unit, and a loopback TCP
// server that forwards a pty (a serial device server in raw TCP mode).
#pragma once

#include <utility>

#include <fcntl.h>
#include <poll.h>
#include <termios.h>
#include <unistd.h>

#include <linux/sockios.h>
#include <sys/ioctl.h>
#include <sys/socket.h>

#include <atomic>
#include <cerrno>
#include <exception>
#include <filesystem>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>

#include "compass/drivers/compass_unit.hpp"
#include "compass/drivers/turntable.hpp"

namespace compass::test {

namespace asio = boost::asio;

/// Runs `op` on `io` until it completes (the driver's reader keeps the context busy forever,
/// so run() would not return).
template <class T>
T run_op(asio::io_context& io, asio::awaitable<T> op) {
  std::optional<T> result;
  std::exception_ptr error;
  bool done = false;
  asio::co_spawn(io, std::move(op), [&](std::exception_ptr e, T value) {
    error = e;
    if (!e) result = std::move(value);
    done = true;
  });
  while (!done) {
    if (io.run_one() == 0) io.restart();
  }
  if (error) std::rethrow_exception(error);
  return std::move(*result);
}

inline void run_op(asio::io_context& io, asio::awaitable<void> op) {
  std::exception_ptr error;
  bool done = false;
  asio::co_spawn(io, std::move(op), [&](std::exception_ptr e) {
    error = e;
    done = true;
  });
  while (!done) {
    if (io.run_one() == 0) io.restart();
  }
  if (error) std::rethrow_exception(error);
}

/// The table angles the simulated unit sits at, settable from the test thread.
class TrueAngles {
 public:
  void set(drivers::AxisAngles angles) {
    std::lock_guard lock(mutex_);
    angles_ = angles;
  }
  drivers::AxisAngles get() const {
    std::lock_guard lock(mutex_);
    return angles_;
  }

 private:
  mutable std::mutex mutex_;
  drivers::AxisAngles angles_;
};

/// A unique path for a pty symlink in the test's temporary directory.
inline std::string temp_link_path(const std::string& name) {
  const auto dir = std::filesystem::temp_directory_path() / ("compass-test-" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const auto path = dir / name;
  std::filesystem::remove(path);
  return path.string();
}

/// Accepts TCP connections on 127.0.0.1 (any free port) and forwards each, byte for byte, to
/// a freshly opened pty path (raw mode), like a serial device server. drop_client() closes the
/// current connection (the device server losing its network).
class PtyTcpForwarder {
 public:
  explicit PtyTcpForwarder(std::string pty_path)
      : pty_path_(std::move(pty_path)), acceptor_(io_, {asio::ip::make_address("127.0.0.1"), 0}) {
    port_ = acceptor_.local_endpoint().port();
    thread_ = std::thread([this] { serve(); });
  }
  ~PtyTcpForwarder() {
    stop_ = true;
    thread_.join();
  }

  unsigned short port() const { return port_; }
  std::string url() const { return "tcp://127.0.0.1:" + std::to_string(port_); }
  void drop_client() { drop_ = true; }
  int connections() const { return connections_; }
  /// Bytes of the device passed on to the client so far (sent; see unacknowledged_bytes()).
  std::uint64_t bytes_to_client() const { return to_client_; }
  /// Bytes sent to the client that its side has not acknowledged yet (still in flight in the
  /// kernel, e.g. held back by Nagle's algorithm); 0 once everything sent is in its socket.
  int unacknowledged_bytes() const {
    int n = 0;
    const int fd = net_fd_;
    return fd >= 0 && ::ioctl(fd, SIOCOUTQ, &n) == 0 ? n : 0;
  }

 private:
  void serve() {
    while (!stop_) {
      pollfd listening{acceptor_.native_handle(), POLLIN, 0};
      if (::poll(&listening, 1, 20) <= 0) continue;
      boost::system::error_code ec;
      asio::ip::tcp::socket socket(io_);
      acceptor_.accept(socket, ec);
      if (ec) continue;
      ++connections_;
      forward(socket);
    }
  }

  void forward(asio::ip::tcp::socket& socket) {
    const int tty = ::open(pty_path_.c_str(), O_RDWR | O_NOCTTY | O_NONBLOCK | O_CLOEXEC);
    if (tty < 0) return;
    termios tio{};
    ::tcgetattr(tty, &tio);
    ::cfmakeraw(&tio);
    ::tcsetattr(tty, TCSANOW, &tio);
    const int net = socket.native_handle();
    net_fd_ = net;
    char buffer[4096];
    while (!stop_ && !drop_) {
      pollfd fds[2] = {{tty, POLLIN, 0}, {net, POLLIN, 0}};
      if (::poll(fds, 2, 20) <= 0) continue;
      if (fds[0].revents & (POLLIN | POLLHUP | POLLERR)) {
        const ssize_t n = ::read(tty, buffer, sizeof buffer);
        if (n <= 0 && errno != EAGAIN) break;
        if (n > 0 && ::send(net, buffer, static_cast<std::size_t>(n), MSG_NOSIGNAL) != n) break;
        if (n > 0) to_client_ += static_cast<std::uint64_t>(n);
      }
      if (fds[1].revents & (POLLIN | POLLHUP | POLLERR)) {
        const ssize_t n = ::recv(net, buffer, sizeof buffer, 0);
        if (n <= 0) break;
        if (::write(tty, buffer, static_cast<std::size_t>(n)) != n) break;
      }
    }
    drop_ = false;
    net_fd_ = -1;
    ::close(tty);
    boost::system::error_code ignored;
    socket.shutdown(asio::ip::tcp::socket::shutdown_both, ignored);
    socket.close(ignored);
  }

  std::string pty_path_;
  asio::io_context io_;
  asio::ip::tcp::acceptor acceptor_;
  unsigned short port_ = 0;
  std::thread thread_;
  std::atomic<bool> stop_{false};
  std::atomic<bool> drop_{false};
  std::atomic<int> connections_{0};
  std::atomic<std::uint64_t> to_client_{0};
  std::atomic<int> net_fd_{-1};
};

}  // namespace compass::test
