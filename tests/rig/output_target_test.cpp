// Where command output goes: an output path that is a device, a FIFO or a symbolic link is
// written through and never replaced by a regular file, and a write error on a file or on
// stdout is a one-line error with a non-zero exit, never a truncated success.
#include <fcntl.h>
#include <sys/stat.h>
#include <sys/sysmacros.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <filesystem>
#include <fstream>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "calibration_io.hpp"
#include "db/recorded_unit.hpp"

#ifndef COMPASS_RIG_EXE
#error "COMPASS_RIG_EXE must name the compass-rig executable"
#endif

namespace compass::rig {
namespace {

namespace fs = std::filesystem;

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

struct Exit {
  int code = -1;
  std::string err;
};

/// Runs the compass-rig binary with stdout on `stdout_fd`.
Exit run_binary_fd(const std::vector<std::string>& args, int stdout_fd, const fs::path& dir) {
  const fs::path err = dir / "stderr.txt";
  const pid_t pid = ::fork();
  if (pid == 0) {
    const int o = ::dup(stdout_fd);
    const int e = ::open(err.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (o < 0 || e < 0) ::_exit(126);
    ::dup2(o, 1);
    ::dup2(e, 2);
    std::string binary = COMPASS_RIG_EXE;
    std::vector<std::string> copy = args;
    std::vector<char*> argv{binary.data()};
    for (auto& a : copy) argv.push_back(a.data());
    argv.push_back(nullptr);
    ::execv(binary.c_str(), argv.data());
    ::_exit(127);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status), slurp(err)};
}

/// Runs the compass-rig binary with stdout on `stdout_path` (opened for writing, not created).
Exit run_binary(const std::vector<std::string>& args, const fs::path& stdout_path, const fs::path& dir) {
  const int fd = ::open(stdout_path.c_str(), O_WRONLY | O_CLOEXEC);
  if (fd < 0) return {-1, "cannot open " + stdout_path.string()};
  Exit r = run_binary_fd(args, fd, dir);
  ::close(fd);
  return r;
}

bool is_char_device(const fs::path& p, dev_t rdev) {
  struct stat st {};
  return ::lstat(p.c_str(), &st) == 0 && S_ISCHR(st.st_mode) && st.st_rdev == rdev;
}

/// A device node like /dev/null (1, 3) or /dev/full (1, 7) for a test to write to. As root a
/// private node in `dir` (so that a regression replaces that node, never the system's); as
/// anyone else the system's own node, which an unprivileged process cannot replace anyway.
std::optional<fs::path> device_node(const fs::path& dir, const std::string& name, unsigned minor_number) {
  const dev_t rdev = makedev(1, minor_number);
  if (::geteuid() != 0) return fs::path("/dev") / name;
  const fs::path node = dir / name;
  if (::mknod(node.c_str(), S_IFCHR | 0666, rdev) != 0) return std::nullopt;
  const int fd = ::open(node.c_str(), O_WRONLY);  // a nodev mount refuses to open it
  if (fd < 0) return std::nullopt;
  ::close(fd);
  return node;
}

int line_count(const std::string& text) { return static_cast<int>(std::count(text.begin(), text.end(), '\n')); }

class OutputTarget : public ::testing::Test {
 protected:
  db::test::TempDir dir_;
  const std::string text_ = "heading_deg,pitch_deg\n1,2\n";
};

TEST_F(OutputTarget, ADeviceIsWrittenThroughAndStaysADevice) {
  const auto null = device_node(dir_.path(), "null", 3);
  if (!null) GTEST_SKIP() << "cannot make a device node here";
  EXPECT_NO_THROW(write_file_atomically(*null, text_));
  EXPECT_TRUE(is_char_device(*null, makedev(1, 3)));
  // Through the command line too: the example CSV written to the device.
  EXPECT_EQ(db::cli({"calibrate", "--generate-example", null->string()}).exit_code, 0);
  EXPECT_TRUE(is_char_device(*null, makedev(1, 3)));
  for (const auto& entry : fs::directory_iterator(dir_.path()))
    EXPECT_EQ(entry.path().filename().string().find(".tmp-"), std::string::npos) << entry.path();
}

TEST_F(OutputTarget, AWriteErrorOnADeviceIsOneLineAndTheDeviceStays) {
  const auto full = device_node(dir_.path(), "full", 7);
  if (!full) GTEST_SKIP() << "cannot make a device node here";
  try {
    write_file_atomically(*full, text_);
    ADD_FAILURE() << "a write to a full device succeeded";
  } catch (const InputError& e) {
    EXPECT_NE(std::string(e.what()).find("cannot write the output (No space left on device)"), std::string::npos)
        << e.what();
  }
  EXPECT_TRUE(is_char_device(*full, makedev(1, 7)));
  const auto r = db::cli({"calibrate", "--generate-example", full->string()});
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_EQ(line_count(r.err), 1) << r.err;
  EXPECT_NE(r.err.find("No space left on device"), std::string::npos) << r.err;
  EXPECT_TRUE(is_char_device(*full, makedev(1, 7)));
}

TEST_F(OutputTarget, AFifoGetsTheDataAndStaysAFifo) {
  const fs::path fifo = dir_ / "pipe";
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0);
  // A descriptor of our own on the FIFO, open for writing too: the reader's open never waits,
  // and the reader sees the end once this and the writer's are closed (whatever the writer did).
  const int keep = ::open(fifo.c_str(), O_RDWR | O_CLOEXEC);
  ASSERT_GE(keep, 0);
  const int read_end = ::open(fifo.c_str(), O_RDONLY | O_CLOEXEC);  // does not wait: `keep` writes
  ASSERT_GE(read_end, 0);
  std::string received;
  std::thread reader([&] {
    char buf[4096];
    for (ssize_t n; (n = ::read(read_end, buf, sizeof buf)) != 0;) {
      if (n > 0) received.append(buf, static_cast<std::size_t>(n));
      else if (errno != EINTR) break;
    }
    ::close(read_end);
  });
  EXPECT_NO_THROW(write_file_atomically(fifo, text_));
  ::close(keep);
  reader.join();
  EXPECT_EQ(received, text_);
  EXPECT_TRUE(fs::is_fifo(fs::symlink_status(fifo)));
}

TEST_F(OutputTarget, ASymlinkToAFileIsFollowedAndStaysASymlink) {
  fs::create_directories(dir_ / "real");
  const fs::path target = dir_ / "real" / "cal.json";
  db::test::write_bytes(target, "old\n");
  ::chmod(target.c_str(), 0600);
  const fs::path link = dir_ / "cal.json";
  fs::create_symlink("real/cal.json", link);  // relative to the link's directory
  write_file_atomically(link, text_);
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(link)));
  EXPECT_EQ(fs::read_symlink(link), fs::path("real/cal.json"));
  EXPECT_EQ(slurp(target), text_);
  EXPECT_EQ(fs::status(target).permissions() & fs::perms::all, fs::perms::owner_read | fs::perms::owner_write);
  // A dangling link: its target is created, the link stays.
  const fs::path dangling = dir_ / "new.json";
  fs::create_symlink(dir_ / "real" / "new-target.json", dangling);
  write_file_atomically(dangling, text_);
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(dangling)));
  EXPECT_EQ(slurp(dir_ / "real" / "new-target.json"), text_);
}

TEST_F(OutputTarget, ASymlinkToADeviceWritesTheDevice) {
  const auto null = device_node(dir_.path(), "null", 3);
  if (!null) GTEST_SKIP() << "cannot make a device node here";
  const fs::path link = dir_ / "out.csv";
  fs::create_symlink(*null, link);
  EXPECT_NO_THROW(write_file_atomically(link, text_));
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(link)));
  EXPECT_TRUE(is_char_device(*null, makedev(1, 3)));
}

TEST_F(OutputTarget, DevStdoutOnAPipeIsThePipe) {
  int fds[2];
  ASSERT_EQ(::pipe(fds), 0);
  std::string received;
  std::thread reader([&] {
    char buf[4096];
    for (ssize_t n; (n = ::read(fds[0], buf, sizeof buf)) != 0;) {
      if (n > 0) received.append(buf, static_cast<std::size_t>(n));
      else if (errno != EINTR) break;
    }
  });
  // /dev/stdout -> /proc/self/fd/1 -> "pipe:[N]", which is no path: the pipe is written.
  const Exit r = run_binary_fd({"calibrate", "--generate-example", "/dev/stdout"}, fds[1], dir_.path());
  ::close(fds[1]);
  reader.join();
  ::close(fds[0]);
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_EQ(received.rfind("heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az\n", 0), 0u) << received.substr(0, 200);
  EXPECT_EQ(std::count(received.begin(), received.end(), '\n'), 461);  // header + paper46 x 10
}

TEST_F(OutputTarget, ARegularFileIsReplacedAtomicallyAndADirectoryRefused) {
  const fs::path file = dir_ / "out.csv";
  db::test::write_bytes(file, "old\n");
  write_file_atomically(file, text_);
  EXPECT_EQ(slurp(file), text_);
  fs::create_directories(dir_ / "adir");
  try {
    write_file_atomically(dir_ / "adir", text_);
    ADD_FAILURE() << "wrote over a directory";
  } catch (const InputError& e) {
    EXPECT_NE(std::string(e.what()).find("is a directory"), std::string::npos) << e.what();
  }
  EXPECT_TRUE(fs::is_directory(dir_ / "adir"));
}

/// A store with one completed, certified unit.
class StdoutFull : public ::testing::Test {
 protected:
  void SetUp() override {
    if (::access("/dev/full", W_OK) != 0) GTEST_SKIP() << "no /dev/full";
    db_ = dir_ / "line.db";
    auto store = db::RunStore::open(db_);
    db::record_unit(store, "SIM-42", 7);
  }
  Exit to_full(const std::vector<std::string>& args) { return run_binary(args, "/dev/full", dir_.path()); }
  void expect_write_error(const Exit& r) {
    EXPECT_NE(r.code, 0);
    EXPECT_NE(r.err.find("compass-rig: cannot write to standard output (No space left on device)"), std::string::npos)
        << r.err;
    EXPECT_EQ(line_count(r.err), 1) << r.err;
  }
  db::test::TempDir dir_;
  fs::path db_;
};

TEST_F(StdoutFull, ExportFailsInsteadOfTruncating) {
  for (const char* format : {"csv", "json", "c-header"})
    expect_write_error(to_full({"export", "--db", db_.string(), "--unit", "SIM-42", "--format", format}));
  // The same command to a working stdout succeeds: the failure above is the write.
  EXPECT_EQ(run_binary({"export", "--db", db_.string(), "--unit", "SIM-42", "--format", "csv"}, "/dev/null",
                       dir_.path())
                .code,
            0);
}

TEST_F(StdoutFull, ReportToStdoutFails) {
  expect_write_error(to_full({"report", "--db", db_.string(), "--unit", "SIM-42", "--output", "-"}));
  expect_write_error(to_full({"report", "--db", db_.string(), "--output", "-"}));
}

TEST_F(StdoutFull, VerifyFails) { expect_write_error(to_full({"verify", "--db", db_.string()})); }

TEST_F(StdoutFull, ReplayFails) { expect_write_error(to_full({"replay", "--db", db_.string()})); }

TEST_F(StdoutFull, CalibrateSummaryFails) {
  const fs::path csv = dir_ / "s.csv";
  ASSERT_EQ(db::cli({"calibrate", "--generate-example", csv.string()}).exit_code, 0);
  expect_write_error(
      to_full({"calibrate", "--input", csv.string(), "--method", "cia", "--output", (dir_ / "c.json").string()}));
}

}  // namespace
}  // namespace compass::rig
