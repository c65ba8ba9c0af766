// Claims on a run's resources with flock(2): see station_lock.hpp.
#include "compass/rig/station_lock.hpp"

#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <system_error>
#include <utility>

#include <fmt/format.h>

namespace compass::rig {

namespace fs = std::filesystem;

namespace {

/// 64-bit FNV-1a: a stable short name for a resource string.
std::uint64_t fnv1a(const std::string& text) {
  std::uint64_t h = 1469598103934665603ull;
  for (const unsigned char c : text) {
    h ^= c;
    h *= 1099511628211ull;
  }
  return h;
}

/// A readable, collision-free file name: the resource's safe characters plus its hash.
std::string file_name_of(const std::string& resource) {
  std::string name;
  for (const char c : resource) {
    const bool safe = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '.' || c == '-';
    name += safe ? c : '_';
    if (name.size() >= 80) break;
  }
  return fmt::format("{}-{:016x}.lock", name, fnv1a(resource));
}

std::string holder_of(int fd) {
  char buf[512] = {};
  const ssize_t n = ::pread(fd, buf, sizeof buf - 1, 0);
  std::string text = n > 0 ? std::string(buf, static_cast<std::size_t>(n)) : std::string();
  while (!text.empty() && (text.back() == '\n' || text.back() == '\r')) text.pop_back();
  return text.empty() ? "another process" : text;
}

std::string now_utc() {
  const std::time_t t = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%d %H:%M:%S UTC", &tm);
  return buf;
}

bool writable_dir(const fs::path& p) { return ::access(p.c_str(), W_OK | X_OK) == 0; }

std::string endpoint_of(const ModbusLinkConfig& link) {
  if (link.transport == "rtu") {
    std::error_code ec;
    const fs::path canonical = fs::weakly_canonical(link.device, ec);
    return "modbus rtu line " + (ec ? link.device : canonical.string());  // the whole line: one master
  }
  return fmt::format("modbus tcp {}:{} unit {}", link.host, link.port, link.unit_id);
}

}  // namespace

fs::path lock_directory() {
  fs::path dir;
  if (const char* env = std::getenv("COMPASS_RIG_LOCK_DIR"); env != nullptr && *env != '\0') {
    dir = env;
  } else if (writable_dir("/run/lock")) {
    dir = "/run/lock/compass-rig";
  } else {
    dir = fs::temp_directory_path() / "compass-rig-locks";
  }
  std::error_code ec;
  if (fs::create_directories(dir, ec)) ::chmod(dir.c_str(), 01777);  // shared by every user, like /tmp
  if (ec) throw std::runtime_error(fmt::format("cannot create the lock directory {}: {}", dir.string(), ec.message()));
  return dir;
}

ResourceLock ResourceLock::acquire(const std::string& resource, const std::string& holder) {
  const fs::path file = lock_directory() / file_name_of(resource);
  const int fd = ::open(file.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0666);
  if (fd < 0)
    throw std::runtime_error(fmt::format("cannot open the lock file {}: {}", file.string(), std::strerror(errno)));
  ::fchmod(fd, 0666);  // another user's run must be able to claim it later
  if (::flock(fd, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    const std::string who = holder_of(fd);
    ::close(fd);
    if (err == EWOULDBLOCK)
      throw ResourceBusy(fmt::format("{} is in use by another compass-rig run ({}); not starting", resource, who));
    throw std::runtime_error(fmt::format("cannot lock {}: {}", file.string(), std::strerror(err)));
  }
  const std::string line = fmt::format("pid {}, {}, since {}\n", ::getpid(), holder, now_utc());
  if (::ftruncate(fd, 0) != 0 || ::pwrite(fd, line.data(), line.size(), 0) < 0) {
    // The claim holds without its description; a refusal then says "another process".
  }
  return ResourceLock(fd, file);
}

ResourceLock::ResourceLock(ResourceLock&& other) noexcept
    : fd_(std::exchange(other.fd_, -1)), file_(std::move(other.file_)) {}

ResourceLock& ResourceLock::operator=(ResourceLock&& other) noexcept {
  if (this != &other) {
    if (fd_ >= 0) ::close(fd_);
    fd_ = std::exchange(other.fd_, -1);
    file_ = std::move(other.file_);
  }
  return *this;
}

ResourceLock::~ResourceLock() {
  if (fd_ >= 0) ::close(fd_);  // closing the only descriptor drops the flock
}

std::vector<std::string> station_resources(const StationConfig& config, const std::string& unit_serial) {
  std::vector<std::string> out;
  out.push_back("turntable " + endpoint_of(config.turntable.link));
  std::string port = config.compass.port;
  if (port.rfind("tcp://", 0) != 0) {
    std::error_code ec;
    const fs::path canonical = fs::weakly_canonical(port, ec);  // /dev/serial/by-id/... -> /dev/ttyUSB0
    if (!ec) port = canonical.string();
  }
  out.push_back("compass port " + port);
  std::error_code ec;
  fs::path store = fs::weakly_canonical(fs::absolute(config.db_path, ec), ec);
  if (ec) store = config.db_path;
  out.push_back(fmt::format("unit {} in {}", unit_serial, store.string()));
  return out;
}

std::vector<ResourceLock> claim_station(const StationConfig& config, const std::string& unit_serial) {
  const std::string holder = fmt::format("station {}, unit {}", config.station_id, unit_serial);
  std::vector<ResourceLock> locks;
  for (const auto& resource : station_resources(config, unit_serial))
    locks.push_back(ResourceLock::acquire(resource, holder));  // a throw releases those taken
  return locks;
}

}  // namespace compass::rig
