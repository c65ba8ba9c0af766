// The byte links (serial_link.hpp): termios and libserialport ports wrapped in an Asio
// stream_descriptor, and raw TCP sockets; plus transport selection and the port list.
#include "compass/drivers/serial_link.hpp"

#include <fcntl.h>
#include <libserialport.h>
#include <sys/stat.h>
#include <sys/sysmacros.h>
#include <termios.h>
#include <unistd.h>

#include <cerrno>
#include <climits>
#include <cstdlib>
#include <stdexcept>

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/posix/stream_descriptor.hpp>
#include <boost/asio/redirect_error.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/asio/write.hpp>

namespace compass::drivers {

namespace {

using boost::system::error_code;
using tcp = asio::ip::tcp;

/// A deadline for one operation: when the timer expires first, `cancel` aborts the I/O object.
/// The guard lives on the operation's frame; `cancel` never runs after the guard is gone.
class Deadline {
 public:
  template <class Cancel>
  Deadline(const asio::any_io_executor& executor, std::chrono::milliseconds timeout, Cancel cancel)
      : timer_(executor) {
    if (timeout.count() <= 0) return;
    timer_.expires_after(timeout);
    timer_.async_wait([state = state_, cancel](const error_code& ec) {
      if (ec || state->done) return;
      state->expired = true;
      cancel();
    });
  }
  ~Deadline() {
    state_->done = true;
    timer_.cancel();
  }
  Deadline(const Deadline&) = delete;
  Deadline& operator=(const Deadline&) = delete;

  bool expired() const noexcept { return state_->expired; }

 private:
  struct State {
    bool done = false;
    bool expired = false;
  };
  std::shared_ptr<State> state_ = std::make_shared<State>();
  asio::steady_timer timer_;
};

std::error_code map_io_error(const error_code& ec, bool expired) {
  if (expired) return Errc::timeout;
  if (ec == asio::error::operation_aborted) return Errc::cancelled;
  return Errc::connection_lost;  // EOF, EIO (pty master closed), reset, broken pipe, bad fd
}

bool baud_to_speed(int baud, speed_t& speed) {
  switch (baud) {
    case 1200: speed = B1200; return true;
    case 2400: speed = B2400; return true;
    case 4800: speed = B4800; return true;
    case 9600: speed = B9600; return true;
    case 19200: speed = B19200; return true;
    case 38400: speed = B38400; return true;
    case 57600: speed = B57600; return true;
    case 115200: speed = B115200; return true;
    case 230400: speed = B230400; return true;
    case 460800: speed = B460800; return true;
    case 921600: speed = B921600; return true;
    default: return false;
  }
}

/// Common read/write over an Asio stream (stream_descriptor or tcp::socket).
template <class Stream>
class StreamLink : public ByteLink {
 public:
  explicit StreamLink(asio::any_io_executor executor) : executor_(executor), stream_(executor) {}

  asio::awaitable<Result<std::size_t>> async_read_some(asio::mutable_buffer buffer,
                                                      std::chrono::milliseconds timeout) override {
    if (!stream_.is_open()) co_return Result<std::size_t>{make_error_code(Errc::not_connected), 0};
    Deadline deadline(executor_, timeout, [this] { cancel_io(); });
    error_code ec;
    const std::size_t n = co_await stream_.async_read_some(buffer, asio::redirect_error(asio::use_awaitable, ec));
    if (ec) co_return Result<std::size_t>{map_io_error(ec, deadline.expired()), n};
    co_return Result<std::size_t>{{}, n};
  }

  asio::awaitable<std::error_code> async_write(std::string bytes, std::chrono::milliseconds timeout) override {
    if (!stream_.is_open()) co_return make_error_code(Errc::not_connected);
    Deadline deadline(executor_, timeout, [this] { cancel_io(); });
    error_code ec;
    co_await asio::async_write(stream_, asio::buffer(bytes), asio::redirect_error(asio::use_awaitable, ec));
    if (ec) co_return map_io_error(ec, deadline.expired());
    co_return std::error_code{};
  }

  bool is_open() const noexcept override { return stream_.is_open(); }

 protected:
  void cancel_io() noexcept {
    error_code ignored;
    stream_.cancel(ignored);
  }

  asio::any_io_executor executor_;
  Stream stream_;
};

class TtyLink final : public StreamLink<asio::posix::stream_descriptor> {
 public:
  TtyLink(asio::any_io_executor executor, LinkKind kind, std::string device, sp_port* port)
      : StreamLink(executor), kind_(kind), device_(std::move(device)), port_(port) {}
  ~TtyLink() override { close(); }

  void assign(int fd) { stream_.assign(fd); }

  std::error_code flush_input() override {
    if (!stream_.is_open()) return Errc::not_connected;
    if (::tcflush(stream_.native_handle(), TCIFLUSH) != 0) return Errc::connection_lost;
    return {};
  }

  void close() noexcept override {
    if (port_) {
      // libserialport owns the descriptor: take it back from Asio before sp_close().
      if (stream_.is_open()) {
        cancel_io();
        stream_.release();
      }
      sp_close(port_);
      sp_free_port(port_);
      port_ = nullptr;
    } else if (stream_.is_open()) {
      error_code ignored;
      stream_.close(ignored);
    }
  }

  LinkKind kind() const noexcept override { return kind_; }
  std::string description() const override { return std::string(to_string(kind_)) + " " + device_; }

 private:
  LinkKind kind_;
  std::string device_;
  sp_port* port_;
};

class TcpLink final : public StreamLink<tcp::socket> {
 public:
  TcpLink(asio::any_io_executor executor, std::string host, std::string service)
      : StreamLink(executor), host_(std::move(host)), service_(std::move(service)) {}
  ~TcpLink() override { close(); }

  asio::awaitable<std::error_code> async_connect(std::chrono::milliseconds timeout) {
    tcp::resolver resolver(executor_);
    Deadline deadline(executor_, timeout, [this, &resolver] {
      resolver.cancel();
      error_code ignored;
      stream_.close(ignored);
    });
    error_code ec;
    const auto endpoints =
        co_await resolver.async_resolve(host_, service_, asio::redirect_error(asio::use_awaitable, ec));
    if (ec) co_return deadline.expired() ? make_error_code(Errc::timeout) : make_error_code(Errc::open_failed);
    co_await asio::async_connect(stream_, endpoints, asio::redirect_error(asio::use_awaitable, ec));
    if (ec) co_return deadline.expired() ? make_error_code(Errc::timeout) : make_error_code(Errc::open_failed);
    stream_.set_option(tcp::no_delay(true), ec);
    stream_.set_option(asio::socket_base::keep_alive(true), ec);
    co_return std::error_code{};
  }

  std::error_code flush_input() override {
    if (!stream_.is_open()) return Errc::not_connected;
    char buffer[4096];
    for (;;) {
      error_code ec;
      const std::size_t available = stream_.available(ec);
      if (ec) return Errc::connection_lost;
      if (available == 0) return {};
      stream_.read_some(asio::buffer(buffer, std::min(available, sizeof buffer)), ec);
      if (ec) return Errc::connection_lost;
    }
  }

  void close() noexcept override {
    if (!stream_.is_open()) return;
    error_code ignored;
    stream_.shutdown(tcp::socket::shutdown_both, ignored);
    stream_.close(ignored);
  }

  LinkKind kind() const noexcept override { return LinkKind::tcp; }
  std::string description() const override { return "tcp " + host_ + ":" + service_; }

 private:
  std::string host_;
  std::string service_;
};

using LinkResult = Result<std::unique_ptr<ByteLink>>;

LinkResult fail(Errc e) { return LinkResult{make_error_code(e), nullptr}; }

LinkResult open_termios(const asio::any_io_executor& executor, const std::string& device, int baud) {
  speed_t speed{};
  if (!baud_to_speed(baud, speed)) return fail(Errc::open_failed);
  const int fd = ::open(device.c_str(), O_RDWR | O_NOCTTY | O_NONBLOCK | O_CLOEXEC);
  if (fd < 0) return fail(Errc::open_failed);
  termios tio{};
  if (!::isatty(fd) || ::tcgetattr(fd, &tio) != 0) {
    ::close(fd);
    return fail(Errc::open_failed);
  }
  ::cfmakeraw(&tio);
  tio.c_cflag &= ~static_cast<tcflag_t>(CSIZE | CSTOPB | PARENB | CRTSCTS);
  tio.c_cflag |= CS8 | CLOCAL | CREAD;
  tio.c_iflag &= ~static_cast<tcflag_t>(IXON | IXOFF | IXANY);
  tio.c_cc[VMIN] = 1;
  tio.c_cc[VTIME] = 0;
  ::cfsetispeed(&tio, speed);
  ::cfsetospeed(&tio, speed);
  if (::tcsetattr(fd, TCSANOW, &tio) != 0) {
    ::close(fd);
    return fail(Errc::open_failed);
  }
  ::tcflush(fd, TCIOFLUSH);
  auto link = std::make_unique<TtyLink>(executor, LinkKind::termios, device, nullptr);
  link->assign(fd);
  return LinkResult{{}, std::move(link)};
}

LinkResult open_libserialport(const asio::any_io_executor& executor, const std::string& device, int baud) {
  sp_port* port = nullptr;
  if (sp_get_port_by_name(device.c_str(), &port) != SP_OK) return fail(Errc::open_failed);
  if (sp_open(port, SP_MODE_READ_WRITE) != SP_OK) {
    sp_free_port(port);
    return fail(Errc::open_failed);
  }
  int fd = -1;
  if (sp_set_baudrate(port, baud) != SP_OK || sp_set_bits(port, 8) != SP_OK ||
      sp_set_parity(port, SP_PARITY_NONE) != SP_OK || sp_set_stopbits(port, 1) != SP_OK ||
      sp_set_flowcontrol(port, SP_FLOWCONTROL_NONE) != SP_OK || sp_get_port_handle(port, &fd) != SP_OK || fd < 0) {
    sp_close(port);
    sp_free_port(port);
    return fail(Errc::open_failed);
  }
  sp_flush(port, SP_BUF_INPUT);
  auto link = std::make_unique<TtyLink>(executor, LinkKind::libserialport, device, port);
  link->assign(fd);
  return LinkResult{{}, std::move(link)};
}

bool is_tty_path(const std::string& device) {
  const int fd = ::open(device.c_str(), O_RDWR | O_NOCTTY | O_NONBLOCK | O_CLOEXEC);
  if (fd < 0) return false;
  const bool tty = ::isatty(fd) != 0;
  ::close(fd);
  return tty;
}

std::string copy_or_empty(const char* text) { return text ? std::string(text) : std::string(); }

}  // namespace

const char* to_string(LinkKind kind) noexcept {
  switch (kind) {
    case LinkKind::termios: return "termios";
    case LinkKind::libserialport: return "libserialport";
    case LinkKind::tcp: return "tcp";
  }
  return "unknown";
}

bool is_pty_device(const std::string& path) {
  char resolved[PATH_MAX];
  if (!::realpath(path.c_str(), resolved)) return false;
  const std::string target(resolved);
  if (target.rfind("/dev/pts/", 0) == 0) return true;
  struct stat st {};
  if (::stat(resolved, &st) != 0 || !S_ISCHR(st.st_mode)) return false;
  const unsigned major_number = major(st.st_rdev);
  // 136-143: UNIX98 pty slaves; 3: legacy BSD pty slaves (/dev/ttyp*).
  return (major_number >= 136 && major_number <= 143) || major_number == 3;
}

Result<LinkTarget> select_link(const std::string& port) {
  LinkTarget target;
  if (port.rfind("tcp://", 0) == 0) {
    const std::string rest = port.substr(6);
    std::size_t colon = std::string::npos;
    if (!rest.empty() && rest.front() == '[') {
      const std::size_t close = rest.find(']');
      if (close == std::string::npos || close + 1 >= rest.size() || rest[close + 1] != ':') {
        return {make_error_code(Errc::open_failed), {}};
      }
      target.host = rest.substr(1, close - 1);
      colon = close + 1;
    } else {
      colon = rest.rfind(':');
      if (colon == std::string::npos) return {make_error_code(Errc::open_failed), {}};
      target.host = rest.substr(0, colon);
    }
    target.service = rest.substr(colon + 1);
    char* end = nullptr;
    const long number = std::strtol(target.service.c_str(), &end, 10);
    if (target.host.empty() || target.service.empty() || *end != '\0' || number < 1 || number > 65535) {
      return {make_error_code(Errc::open_failed), {}};
    }
    target.kind = LinkKind::tcp;
    return {{}, target};
  }
  if (port.rfind("usb:", 0) == 0) {
    const std::string wanted = port.substr(4);
    sp_port** list = nullptr;
    if (wanted.empty() || sp_list_ports(&list) != SP_OK) return {make_error_code(Errc::open_failed), {}};
    for (sp_port** p = list; *p; ++p) {
      if (sp_get_port_transport(*p) == SP_TRANSPORT_USB && copy_or_empty(sp_get_port_usb_serial(*p)) == wanted) {
        target.device = sp_get_port_name(*p);
        break;
      }
    }
    sp_free_port_list(list);
    if (target.device.empty()) return {make_error_code(Errc::open_failed), {}};
    target.kind = LinkKind::libserialport;
    return {{}, target};
  }
  char resolved[PATH_MAX];
  if (port.empty() || !::realpath(port.c_str(), resolved)) return {make_error_code(Errc::open_failed), {}};
  target.device = resolved;
  target.kind = is_pty_device(target.device) ? LinkKind::termios : LinkKind::libserialport;
  return {{}, target};
}

asio::awaitable<Result<std::unique_ptr<ByteLink>>> async_open_link(asio::any_io_executor executor,
                                                                   const std::string& port, int baud,
                                                                   std::chrono::milliseconds open_timeout) {
  const auto target = select_link(port);
  if (!target) co_return LinkResult{target.error, nullptr};
  switch (target.value.kind) {
    case LinkKind::tcp: {
      auto link = std::make_unique<TcpLink>(executor, target.value.host, target.value.service);
      const std::error_code ec = co_await link->async_connect(open_timeout);
      if (ec) co_return LinkResult{ec, nullptr};
      co_return LinkResult{{}, std::move(link)};
    }
    case LinkKind::termios:
      co_return open_termios(executor, target.value.device, baud);
    case LinkKind::libserialport: {
      auto result = open_libserialport(executor, target.value.device, baud);
      if (!result && is_tty_path(target.value.device)) result = open_termios(executor, target.value.device, baud);
      co_return result;
    }
  }
  co_return fail(Errc::open_failed);
}

std::vector<SerialPortInfo> list_serial_ports() {
  sp_port** list = nullptr;
  if (sp_list_ports(&list) != SP_OK) {
    char* message = sp_last_error_message();
    const std::string text = copy_or_empty(message);
    sp_free_error_message(message);
    throw std::runtime_error("cannot list serial ports: " + (text.empty() ? std::string("unknown error") : text));
  }
  std::vector<SerialPortInfo> ports;
  for (sp_port** p = list; *p; ++p) {
    SerialPortInfo info;
    info.name = copy_or_empty(sp_get_port_name(*p));
    info.description = copy_or_empty(sp_get_port_description(*p));
    switch (sp_get_port_transport(*p)) {
      case SP_TRANSPORT_USB: {
        info.transport = "usb";
        int vid = -1, pid = -1, bus = -1, address = -1;
        if (sp_get_port_usb_vid_pid(*p, &vid, &pid) == SP_OK) {
          info.usb_vendor_id = vid;
          info.usb_product_id = pid;
        }
        if (sp_get_port_usb_bus_address(*p, &bus, &address) == SP_OK) {
          info.usb_bus = bus;
          info.usb_address = address;
        }
        info.manufacturer = copy_or_empty(sp_get_port_usb_manufacturer(*p));
        info.product = copy_or_empty(sp_get_port_usb_product(*p));
        info.serial_number = copy_or_empty(sp_get_port_usb_serial(*p));
        break;
      }
      case SP_TRANSPORT_BLUETOOTH:
        info.transport = "bluetooth";
        info.bluetooth_address = copy_or_empty(sp_get_port_bluetooth_address(*p));
        break;
      case SP_TRANSPORT_NATIVE: info.transport = "native"; break;
      default: info.transport = "unknown"; break;
    }
    ports.push_back(std::move(info));
  }
  sp_free_port_list(list);
  return ports;
}

}  // namespace compass::drivers
