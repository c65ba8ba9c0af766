// Byte links under the compass protocol: one interface, three transports.
//
// A port string selects the transport (select_link): "tcp://host:port" is a serial device
// server in raw TCP mode; "usb:<serial number>" is the USB serial port with that serial number;
// anything else is a device path, resolved through symlinks. A pty (/dev/pts/N, or a character
// device with a pty slave major) is opened with termios directly, because libserialport 0.1.1
// refuses ptys (it looks port names up in /sys/class/tty); every other device goes through
// libserialport, falling back to termios if libserialport refuses a path that is a tty.
// All links are Boost.Asio objects on the caller's executor; a deadline is a steady_timer that
// cancels the I/O object when it expires. Bytes flow unchanged in both directions.
//
// Thread safety: a link is used from its executor only, by one reader and one writer at a time.
#pragma once

#include <chrono>
#include <cstddef>
#include <memory>
#include <string>
#include <vector>

#include <boost/asio/buffer.hpp>

#include "compass/drivers/async.hpp"

namespace compass::drivers {

enum class LinkKind {
  termios,        ///< POSIX tty opened with termios (ptys)
  libserialport,  ///< serial port configured through libserialport
  tcp,            ///< raw TCP to a serial device server
};

const char* to_string(LinkKind kind) noexcept;

/// Where a port string leads.
struct LinkTarget {
  LinkKind kind = LinkKind::termios;
  std::string device;  ///< resolved device path (termios, libserialport)
  std::string host;    ///< tcp
  std::string service; ///< tcp port
};

/// Decides the transport of `port` (no bytes are exchanged; resolves symlinks and, for "usb:",
/// lists the ports). Errors: Errc::open_failed with no device/host behind the name.
Result<LinkTarget> select_link(const std::string& port);

/// True when the character device at `path` (symlinks resolved) is a pseudo-terminal slave.
bool is_pty_device(const std::string& path);

class ByteLink {
 public:
  virtual ~ByteLink() = default;

  /// Reads what is available (at least one byte). timeout zero = no deadline.
  /// Errors: Errc::timeout, Errc::connection_lost (EOF, EIO, reset), Errc::cancelled (close()).
  virtual asio::awaitable<Result<std::size_t>> async_read_some(asio::mutable_buffer buffer,
                                                              std::chrono::milliseconds timeout) = 0;
  /// Writes all of `bytes`. Errors as async_read_some.
  virtual asio::awaitable<std::error_code> async_write(std::string bytes, std::chrono::milliseconds timeout) = 0;
  /// Drops input received but not yet read (tcflush for ttys, drains the socket for TCP).
  virtual std::error_code flush_input() = 0;
  /// Closes the link; pending operations complete with Errc::cancelled. Idempotent.
  virtual void close() noexcept = 0;
  virtual bool is_open() const noexcept = 0;
  virtual LinkKind kind() const noexcept = 0;
  /// e.g. "termios /dev/pts/3", "tcp 127.0.0.1:4001".
  virtual std::string description() const = 0;
};

/// Opens the link `port` leads to, configured for `baud` 8N1, no flow control.
/// Errors: Errc::open_failed (no such port, refused, unsupported baud), Errc::timeout (TCP
/// connect did not complete within open_timeout).
asio::awaitable<Result<std::unique_ptr<ByteLink>>> async_open_link(asio::any_io_executor executor,
                                                                   const std::string& port, int baud,
                                                                   std::chrono::milliseconds open_timeout);

/// A serial port as the operating system and libserialport describe it (`compass-rig ports`).
struct SerialPortInfo {
  std::string name;         ///< e.g. /dev/ttyUSB0
  std::string transport;    ///< "usb", "native", "bluetooth" or "unknown"
  std::string description;
  int usb_vendor_id = -1;   ///< -1 when not a USB port or unknown
  int usb_product_id = -1;
  int usb_bus = -1;
  int usb_address = -1;
  std::string manufacturer;
  std::string product;
  std::string serial_number;
  std::string bluetooth_address;
};

/// Every serial port libserialport finds (ptys are not listed: see select_link).
/// Throws std::runtime_error when the operating system's port list cannot be read.
std::vector<SerialPortInfo> list_serial_ports();

}  // namespace compass::drivers
