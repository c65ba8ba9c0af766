// Claims on a run's resources: exclusive between processes, named in the refusal, released
// when the holder ends (even by SIGKILL), and taken by run_station before anything is touched.
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <sstream>

#include <fmt/format.h>
#include <gtest/gtest.h>

#include "compass/rig/station_lock.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

/// Every test claims in a directory of its own.
class LockDir : public ::testing::Test {
 protected:
  void SetUp() override { ::setenv("COMPASS_RIG_LOCK_DIR", (dir.path / "locks").c_str(), 1); }
  void TearDown() override { ::unsetenv("COMPASS_RIG_LOCK_DIR"); }
  TempDir dir;
};

TEST_F(LockDir, AClaimIsExclusiveNamesItsHolderAndEndsWithIt) {
  {
    const ResourceLock held = ResourceLock::acquire("turntable modbus tcp 10.0.0.7:502 unit 1", "station st1, unit A1");
    EXPECT_EQ(held.file().parent_path(), dir.path / "locks");
    try {
      ResourceLock::acquire("turntable modbus tcp 10.0.0.7:502 unit 1", "station st2, unit B2");
      ADD_FAILURE() << "claimed twice";
    } catch (const ResourceBusy& e) {
      const std::string what = e.what();
      EXPECT_NE(what.find("turntable modbus tcp 10.0.0.7:502 unit 1 is in use by another compass-rig run"), std::string::npos)
          << what;
      EXPECT_NE(what.find("pid " + std::to_string(::getpid()) + ", station st1, unit A1, since "), std::string::npos) << what;
      EXPECT_EQ(what.find('\n'), std::string::npos) << what;
    }
    // Another resource is free.
    EXPECT_NO_THROW(ResourceLock::acquire("turntable modbus tcp 10.0.0.7:502 unit 2", "x"));
  }
  EXPECT_NO_THROW(ResourceLock::acquire("turntable modbus tcp 10.0.0.7:502 unit 1", "station st2, unit B2"));
}

TEST_F(LockDir, AKilledHolderLeavesNoClaimBehind) {
  int fds[2];
  ASSERT_EQ(::pipe(fds), 0);
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::close(fds[0]);
    try {
      const ResourceLock held = ResourceLock::acquire("compass port /dev/ttyUSB9", "station st1, unit A1");
      (void)!::write(fds[1], "y", 1);
      ::pause();
    } catch (...) {
    }
    ::_exit(1);
  }
  ::close(fds[1]);
  char c = 0;
  ASSERT_EQ(::read(fds[0], &c, 1), 1);
  ::close(fds[0]);
  EXPECT_THROW(ResourceLock::acquire("compass port /dev/ttyUSB9", "me"), ResourceBusy);
  ::kill(pid, SIGKILL);
  int status = 0;
  ::waitpid(pid, &status, 0);
  EXPECT_NO_THROW(ResourceLock::acquire("compass port /dev/ttyUSB9", "me"));
}

TEST_F(LockDir, ResourcesNameTheTableEndpointTheResolvedPortAndTheUnitInItsStore) {
  StationConfig config;
  config.turntable.link.transport = "tcp";
  config.turntable.link.host = "192.168.1.20";
  config.turntable.link.port = 502;
  config.turntable.link.unit_id = 3;
  const auto port = dir.write("ttyUSB0", "");
  std::filesystem::create_symlink(port, dir.path / "by-id-usb-FTDI");
  config.compass.port = (dir.path / "by-id-usb-FTDI").string();
  config.db_path = dir.path / "line.db";
  const auto r = station_resources(config, "SN1");
  ASSERT_EQ(r.size(), 3u);
  EXPECT_EQ(r[0], "turntable modbus tcp 192.168.1.20:502 unit 3");
  EXPECT_EQ(r[1], "compass port " + std::filesystem::canonical(port).string());  // the symlink resolved
  EXPECT_EQ(r[2], "unit SN1 in " + std::filesystem::weakly_canonical(dir.path / "line.db").string());
  // An RTU line has one master: the unit id does not matter.
  config.turntable.link.transport = "rtu";
  config.turntable.link.device = port.string();
  const auto a = station_resources(config, "SN1")[0];
  config.turntable.link.unit_id = 9;
  EXPECT_EQ(station_resources(config, "SN1")[0], a);
  EXPECT_EQ(a, "turntable modbus rtu line " + std::filesystem::canonical(port).string());
}

TEST_F(LockDir, ARunOnAClaimedTableIsRefusedBeforeAnythingIsTouched) {
  TestRig t;
  const auto other = claim_station(t.config, "SIM-0777");  // another unit on the same table and port
  std::ostringstream log;
  try {
    run_quietly(t.config, "SIM-0001", log);
    ADD_FAILURE() << "ran on a claimed table";
  } catch (const ResourceBusy& e) {
    EXPECT_NE(std::string(e.what()).find(fmt::format("turntable modbus tcp 127.0.0.1:{} unit", t.rig->modbus_port())),
              std::string::npos)
        << e.what();
    EXPECT_NE(std::string(e.what()).find("unit SIM-0777"), std::string::npos) << e.what();
  }
  EXPECT_EQ(t.rig->modbus_server().counters().commands, 0u);
  EXPECT_FALSE(std::filesystem::exists(t.config.db_path));
}

TEST_F(LockDir, TheSameUnitInTheSameStoreIsNotRecordedTwiceAtOnce) {
  TestRig t;
  const auto unit_claim = ResourceLock::acquire(station_resources(t.config, "SIM-0001")[2], "station other, unit SIM-0001");
  std::ostringstream log;
  EXPECT_THROW(run_quietly(t.config, "SIM-0001", log), ResourceBusy);
  EXPECT_EQ(t.rig->modbus_server().counters().commands, 0u);
}

TEST_F(LockDir, ClaimsEndWithTheRunSoTheNextRunStarts) {
  TestRig t;
  std::ostringstream log;
  ASSERT_EQ(run_quietly(t.config, "SIM-0001", log).exit_code, kExitPass) << log.str();
  EXPECT_NO_THROW(claim_station(t.config, "SIM-0001"));
}

}  // namespace
}  // namespace compass::rig::test
