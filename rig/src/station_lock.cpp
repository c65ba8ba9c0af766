// Claims on a run's resources with flock(2): see station_lock.hpp.
#include "compass/rig/station_lock.hpp"

#include <arpa/inet.h>
#include <fcntl.h>
#include <ifaddrs.h>
#include <netdb.h>
#include <netinet/in.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <optional>
#include <set>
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

/// Numeric text of an address (IPv4-mapped IPv6 as the IPv4 it maps).
std::string numeric(const sockaddr* sa) {
  char buf[INET6_ADDRSTRLEN] = {};
  if (sa->sa_family == AF_INET) {
    ::inet_ntop(AF_INET, &reinterpret_cast<const sockaddr_in*>(sa)->sin_addr, buf, sizeof buf);
    return buf;
  }
  const in6_addr& a = reinterpret_cast<const sockaddr_in6*>(sa)->sin6_addr;
  if (IN6_IS_ADDR_V4MAPPED(&a)) {
    in_addr v4{};
    std::memcpy(&v4, a.s6_addr + 12, 4);
    ::inet_ntop(AF_INET, &v4, buf, sizeof buf);
    return buf;
  }
  ::inet_ntop(AF_INET6, &a, buf, sizeof buf);
  return buf;
}

/// Loopback, or the unspecified address (a connection to it reaches this host too).
bool loopback(const std::string& address) {
  return address.rfind("127.", 0) == 0 || address == "::1" || address == "0.0.0.0" || address == "::";
}

/// The numeric addresses of this host's interfaces.
std::set<std::string> own_addresses() {
  std::set<std::string> out;
  ifaddrs* list = nullptr;
  if (::getifaddrs(&list) != 0) return out;
  for (const ifaddrs* i = list; i != nullptr; i = i->ifa_next) {
    if (i->ifa_addr != nullptr && (i->ifa_addr->sa_family == AF_INET || i->ifa_addr->sa_family == AF_INET6))
      out.insert(numeric(i->ifa_addr));
  }
  ::freeifaddrs(list);
  return out;
}

std::string with_port(const std::string& address, int port) {
  return address.find(':') != std::string::npos ? fmt::format("[{}]:{}", address, port)
                                                 : fmt::format("{}:{}", address, port);
}

/// (device, inode) of a path (symlinks followed), if it exists.
std::optional<std::string> file_identity(const fs::path& p) {
  struct stat st {};
  if (::stat(p.c_str(), &st) != 0) return std::nullopt;
  return fmt::format("{}:{}", static_cast<unsigned long long>(st.st_dev), static_cast<unsigned long long>(st.st_ino));
}

}  // namespace

std::vector<std::string> canonical_host_addresses(const std::string& host) {
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* found = nullptr;
  if (::getaddrinfo(host.c_str(), nullptr, &hints, &found) != 0 || found == nullptr) return {host};
  std::set<std::string> addresses;
  std::set<std::string> own;
  bool own_read = false;
  for (const addrinfo* a = found; a != nullptr; a = a->ai_next) {
    if (a->ai_family != AF_INET && a->ai_family != AF_INET6) continue;
    const std::string text = numeric(a->ai_addr);
    if (!loopback(text) && !own_read) {
      own = own_addresses();
      own_read = true;
    }
    addresses.insert(loopback(text) || own.contains(text) ? std::string("local") : text);
  }
  ::freeaddrinfo(found);
  if (addresses.empty()) return {host};
  return {addresses.begin(), addresses.end()};
}

namespace {

std::vector<StationResource> table_resources(const ModbusLinkConfig& link) {
  if (link.transport == "rtu") {
    std::error_code ec;
    const fs::path canonical = fs::weakly_canonical(link.device, ec);
    const std::string line = "turntable modbus rtu line " + (ec ? link.device : canonical.string());
    return {{line, line}};  // the whole line: one master
  }
  const std::string description = fmt::format("turntable modbus tcp {} unit {}", with_port(link.host, link.port), link.unit_id);
  std::vector<StationResource> out;
  for (const std::string& address : canonical_host_addresses(link.host))
    out.push_back({fmt::format("turntable modbus tcp {} unit {}", with_port(address, link.port), link.unit_id), description});
  return out;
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
  return acquire(resource, holder, resource);
}

ResourceLock ResourceLock::acquire(const std::string& id, const std::string& holder, const std::string& description) {
  const fs::path file = lock_directory() / file_name_of(id);
  const int fd = ::open(file.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0666);
  if (fd < 0)
    throw std::runtime_error(fmt::format("cannot open the lock file {}: {}", file.string(), std::strerror(errno)));
  ::fchmod(fd, 0666);  // another user's run must be able to claim it later
  if (::flock(fd, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    const std::string who = holder_of(fd);
    ::close(fd);
    if (err == EWOULDBLOCK)
      throw ResourceBusy(fmt::format("{} is in use by another compass-rig run ({}); not starting", description, who));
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

std::vector<StationResource> station_resources(const StationConfig& config, const std::string& unit_serial) {
  std::vector<StationResource> out = table_resources(config.turntable.link);
  std::string port = config.compass.port;
  if (port.rfind("tcp://", 0) != 0) {
    std::error_code ec;
    const fs::path canonical = fs::weakly_canonical(port, ec);  // /dev/serial/by-id/... -> /dev/ttyUSB0
    if (!ec) port = canonical.string();
  }
  out.push_back({"compass port " + port, "compass port " + port});

  std::error_code ec;
  fs::path store = fs::weakly_canonical(fs::absolute(config.db_path, ec), ec);
  if (ec) store = fs::absolute(config.db_path, ec);
  const std::string description = fmt::format("unit {} in {}", unit_serial, store.string());
  // The file (hard links and symlinks share it) once it exists; its directory entry always,
  // which is what a run about to create the store and a run on the created store share.
  if (const auto file = file_identity(store))
    out.push_back({fmt::format("unit {} in store file {}", unit_serial, *file), description});
  const auto dir = file_identity(store.parent_path());
  out.push_back({dir ? fmt::format("unit {} in store {} in directory {}", unit_serial, store.filename().string(), *dir)
                     : "unit " + unit_serial + " in " + store.string(),
                 description});
  return out;
}

std::vector<ResourceLock> claim_station(const StationConfig& config, const std::string& unit_serial) {
  // SQLite keeps a store's WAL and locks beside it by name: through a second hard link a run
  // would write a second WAL into the same file, and one of the two would be lost.
  struct stat st {};
  if (::stat(config.db_path.c_str(), &st) == 0 && S_ISREG(st.st_mode) && st.st_nlink > 1) {
    throw std::runtime_error(fmt::format(
        "{}: the run store has {} hard links; a store is written through one name only (remove the other links, "
        "or copy the file instead of linking it); not starting",
        config.db_path.string(), static_cast<unsigned long long>(st.st_nlink)));
  }
  const std::string holder = fmt::format("station {}, unit {}", config.station_id, unit_serial);
  std::vector<ResourceLock> locks;
  for (const auto& resource : station_resources(config, unit_serial))
    locks.push_back(ResourceLock::acquire(resource.id, holder, resource.description));  // a throw releases those taken
  return locks;
}

}  // namespace compass::rig
