// A real, throwaway PostgreSQL server for the line store tests: a cluster (initdb'ed once per
// machine and PostgreSQL version, then copied) in a fresh temporary directory, the server on a
// Unix socket in that directory (no TCP), run as the `postgres`
// user when the tests run as root (PostgreSQL refuses to run as root), stopped and removed by
// the destructor. Readiness is a connection attempt in a loop with a generous deadline, never a
// fixed sleep. Should the test process die, the server gets SIGQUIT (immediate shutdown) through
// PR_SET_PDEATHSIG, set after the user switch, which would clear it.
//
// A test process shares one server (shared_server()) and gives each test its own database;
// the restart test starts one of its own.
#pragma once

#include <gtest/gtest.h>
#include <libpq-fe.h>
#include <grp.h>
#include <pwd.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <fcntl.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <functional>
#include <filesystem>
#include <fstream>
#include <memory>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace compass::db::test {

/// Runs `argv` (as the postgres user when root), stdout and stderr appended to `log`; returns
/// the child's pid.
inline pid_t spawn_as_postgres(const std::vector<std::string>& argv, const std::filesystem::path& log,
                               bool die_with_parent) {
  const passwd* pw = ::geteuid() == 0 ? ::getpwnam("postgres") : nullptr;
  if (::geteuid() == 0 && pw == nullptr) throw std::runtime_error("no 'postgres' user (install the postgresql package)");
  const uid_t uid = pw ? pw->pw_uid : ::geteuid();
  const gid_t gid = pw ? pw->pw_gid : ::getegid();
  const pid_t parent = ::getpid();
  std::vector<std::string> args = argv;
  std::vector<char*> c_argv;
  for (auto& a : args) c_argv.push_back(a.data());
  c_argv.push_back(nullptr);
  const pid_t pid = ::fork();
  if (pid != 0) return pid;
  // Child: only async-signal-safe calls from here on.
  const int fd = ::open(log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
  if (fd >= 0) {
    ::dup2(fd, STDOUT_FILENO);
    ::dup2(fd, STDERR_FILENO);
    ::close(fd);
  }
  if (pw != nullptr && (::setgroups(0, nullptr) != 0 || ::setgid(gid) != 0 || ::setuid(uid) != 0)) ::_exit(126);
  if (die_with_parent) {
    ::prctl(PR_SET_PDEATHSIG, SIGQUIT);
    if (::getppid() != parent) ::_exit(125);
  }
  ::execv(c_argv[0], c_argv.data());
  ::_exit(127);
}

/// The directory of the PostgreSQL server binaries (`postgres` with `initdb` beside it, links
/// resolved): the newest /usr/lib/postgresql/N/bin (Debian's), else the first on PATH or in
/// /usr/local/bin. Empty when there are none.
inline std::filesystem::path postgres_bin_dir() {
  namespace fs = std::filesystem;
  std::error_code ec;
  auto usable = [&](const fs::path& dir) {
    return ::access((dir / "postgres").c_str(), X_OK) == 0 && ::access((dir / "initdb").c_str(), X_OK) == 0;
  };
  fs::path best;
  long best_version = -1;
  for (const auto& e : fs::directory_iterator("/usr/lib/postgresql", ec)) {
    const long version = std::strtol(e.path().filename().c_str(), nullptr, 10);
    if (usable(e.path() / "bin") && version > best_version) {
      best = e.path() / "bin";
      best_version = version;
    }
  }
  if (!best.empty()) return best;
  std::vector<fs::path> dirs;
  if (const char* path = std::getenv("PATH")) {
    std::stringstream ss(path);
    for (std::string d; std::getline(ss, d, ':');)
      if (!d.empty()) dirs.emplace_back(d);
  }
  dirs.emplace_back("/usr/local/bin");
  for (const auto& d : dirs)
    if (usable(d)) {
      const fs::path real = fs::canonical(d / "postgres", ec);
      if (!ec && usable(real.parent_path())) return real.parent_path();
    }
  return {};
}

/// Why the line store tests cannot start a server here, or empty when they can.
inline std::string postgres_unavailable() {
  if (postgres_bin_dir().empty())
    return "no PostgreSQL server binaries (postgres and initdb in /usr/lib/postgresql/*/bin, on PATH or in "
           "/usr/local/bin): install the postgresql package (scripts/setup.sh) to run the line store tests";
  if (::geteuid() == 0 && ::getpwnam("postgres") == nullptr)
    return "running as root and there is no 'postgres' user to run the PostgreSQL server as (the postgresql "
           "package creates it)";
  return {};
}

/// Skips the current test, with the reason, when no PostgreSQL server can be started.
#define COMPASS_REQUIRE_POSTGRES()                                                        \
  do {                                                                                    \
    if (const std::string why = ::compass::db::test::postgres_unavailable(); !why.empty()) \
      GTEST_SKIP() << why;                                                                \
  } while (false)

/// Runs SQL on the database at `conninfo` through libpq; throws on failure. Returns the first
/// column of the first row, if any.
inline std::string pg_exec(const std::string& conninfo, const std::string& sql) {
  std::unique_ptr<PGconn, decltype(&PQfinish)> c(PQconnectdb(conninfo.c_str()), &PQfinish);
  if (PQstatus(c.get()) != CONNECTION_OK) throw std::runtime_error(PQerrorMessage(c.get()));
  std::unique_ptr<PGresult, decltype(&PQclear)> r(PQexec(c.get(), sql.c_str()), &PQclear);
  const auto status = PQresultStatus(r.get());
  if (status != PGRES_COMMAND_OK && status != PGRES_TUPLES_OK)
    throw std::runtime_error(sql + ": " + PQresultErrorMessage(r.get()));
  if (status == PGRES_TUPLES_OK && PQntuples(r.get()) > 0 && PQnfields(r.get()) > 0) return PQgetvalue(r.get(), 0, 0);
  return {};
}

class PgServer {
 public:
  PgServer() {
    std::random_device rd;
    dir_ = std::filesystem::temp_directory_path() /
           ("compass-pg-test-" + std::to_string(::getpid()) + "-" + std::to_string(rd()));
    std::filesystem::create_directories(dir_);
    ::chmod(dir_.c_str(), 0755);
    bin_ = postgres_bin_dir();
    if (bin_.empty()) throw std::runtime_error(postgres_unavailable());
    data_ = dir_ / "data";
    socket_ = dir_ / "sock";
    log_ = dir_ / "server.log";
    std::filesystem::create_directories(socket_);
    chown_to_postgres(dir_);
    chown_to_postgres(socket_);
    // A cluster made by initdb once per machine and PostgreSQL version (initdb takes seconds
    // on a busy machine), copied for every server.
    const std::filesystem::path tmpl = template_cluster();
    const pid_t copy = spawn_as_postgres({"/bin/cp", "-a", tmpl.string(), data_.string()}, log_, true);
    int status = 0;
    ::waitpid(copy, &status, 0);
    if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
      const std::string log = log_text();
      remove();
      throw std::runtime_error("copying the PostgreSQL template cluster failed: " + log);
    }
    start();
  }
  ~PgServer() {
    stop(false);
    remove();
  }
  PgServer(const PgServer&) = delete;
  PgServer& operator=(const PgServer&) = delete;

  /// Starts the server (again) and waits until it accepts connections (up to 120 s).
  void start() {
    pid_ = spawn_as_postgres({(bin_ / "postgres").string(), "-D", data_.string(), "-k", socket_.string(), "-p",
                              std::to_string(kPort), "-c", "listen_addresses=", "-c", "fsync=off", "-c",
                              "max_connections=40", "-c", "shared_buffers=64MB", "-c", "log_min_messages=warning"},
                             log_, true);
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
    const std::string info = conninfo("postgres");
    while (PQping(info.c_str()) != PQPING_OK) {
      int status = 0;
      if (::waitpid(pid_, &status, WNOHANG) == pid_) {
        pid_ = -1;
        throw std::runtime_error("the PostgreSQL server exited while starting: " + log_text());
      }
      if (std::chrono::steady_clock::now() > deadline)
        throw std::runtime_error("the PostgreSQL server did not accept connections within 120 s: " + log_text());
      std::this_thread::sleep_for(std::chrono::milliseconds(20));  // poll interval of the readiness loop
    }
  }

  /// Stops the server: `immediate` as a crash would (SIGQUIT, recovery at the next start), else
  /// a fast shutdown (SIGINT); SIGKILL if it has not gone after 60 s.
  void stop(bool immediate) {
    if (pid_ <= 0) return;
    ::kill(pid_, immediate ? SIGQUIT : SIGINT);
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    int status = 0;
    while (::waitpid(pid_, &status, WNOHANG) != pid_) {
      if (std::chrono::steady_clock::now() > deadline) {
        ::kill(pid_, SIGKILL);
        ::waitpid(pid_, &status, 0);
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    pid_ = -1;
  }

  std::string conninfo(const std::string& database) const {
    return "host=" + socket_.string() + " port=" + std::to_string(kPort) + " user=postgres dbname=" + database +
           " connect_timeout=10";
  }

  /// A new database of its own for one test, empty or a copy of database `from_template` (which
  /// nothing may be connected to); returns its conninfo.
  std::string create_database(const std::string& from_template = {}) {
    const std::string name = "t" + std::to_string(::getpid()) + "_" + std::to_string(++databases_);
    exec("postgres", "CREATE DATABASE " + name + (from_template.empty() ? "" : " TEMPLATE " + from_template));
    return conninfo(name);
  }

  /// Runs SQL (as the superuser) on a database given by conninfo or name; see pg_exec().
  std::string exec(const std::string& database_or_conninfo, const std::string& sql) const;

  const std::filesystem::path& dir() const { return dir_; }
  std::string log_text() const {
    std::ifstream in(log_);
    std::stringstream s;
    s << in.rdbuf();
    return s.str();
  }

 private:
  static constexpr int kPort = 5432;  // the socket lives in our own directory: no clash with anything
  /// The initdb'ed cluster to copy: made in a directory of its own and renamed into place, so
  /// that processes starting together make at most one each and never see half of one.
  std::filesystem::path template_cluster() const {
    // Keyed by the binaries' directory (Debian's names the version): a cluster is only for them.
    const std::string version = bin_.parent_path().filename().string() + "-" +
                                std::to_string(std::hash<std::string>{}(bin_.string()) % 1000000);
    const std::filesystem::path base = std::filesystem::temp_directory_path() /
                                       ("compass-pg-template-" + std::to_string(::geteuid()) + "-" + version);
    const std::filesystem::path data = base / "data";
    if (std::filesystem::exists(data / "PG_VERSION")) return data;
    std::filesystem::create_directories(base);
    ::chmod(base.c_str(), 0755);
    chown_to_postgres(base);
    const std::filesystem::path mine = base / ("making-" + std::to_string(::getpid()));
    const pid_t initdb = spawn_as_postgres({(bin_ / "initdb").string(), "-D", mine.string(), "-U", "postgres",
                                            "--auth=trust", "-E", "UTF8", "--locale=C", "--no-sync", "--no-instructions"},
                                           log_, true);
    int status = 0;
    ::waitpid(initdb, &status, 0);
    if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) throw std::runtime_error("initdb failed: " + log_text());
    if (::rename(mine.c_str(), data.c_str()) != 0) {  // another process was first: use its cluster
      std::error_code ec;
      std::filesystem::remove_all(mine, ec);
    }
    return data;
  }
  static void chown_to_postgres(const std::filesystem::path& p) {
    if (::geteuid() != 0) return;
    if (const passwd* pw = ::getpwnam("postgres")) {
      if (::chown(p.c_str(), pw->pw_uid, pw->pw_gid) != 0) throw std::runtime_error("chown " + p.string() + " failed");
    }
  }
  void remove() {
    std::error_code ec;
    std::filesystem::remove_all(dir_, ec);
  }
  std::filesystem::path dir_, bin_, data_, socket_, log_;
  pid_t pid_ = -1;
  int databases_ = 0;
};

inline std::string PgServer::exec(const std::string& database_or_conninfo, const std::string& sql) const {
  return pg_exec(database_or_conninfo.find('=') == std::string::npos ? conninfo(database_or_conninfo)
                                                                      : database_or_conninfo,
                 sql);
}

/// The server shared by the tests of this process, started on first use.
inline PgServer& shared_server() {
  static PgServer server;
  return server;
}

}  // namespace compass::db::test
