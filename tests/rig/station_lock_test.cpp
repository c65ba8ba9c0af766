// Claims on a run's resources: exclusive between processes, named in the refusal, released
// when the holder ends (even by SIGKILL), and taken by run_station before anything is touched.
#include <arpa/inet.h>
#include <ifaddrs.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <gtest/gtest.h>

#include "compass/rig/station_lock.hpp"
#include "rig_test_support.hpp"

namespace compass::rig::test {
namespace {

std::string read_all(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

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

std::vector<std::string> ids_of(const std::vector<StationResource>& resources) {
  std::vector<std::string> out;
  for (const auto& r : resources) out.push_back(r.id);
  return out;
}

TEST_F(LockDir, ResourcesNameTheTableEndpointTheResolvedPortAndTheUnitInItsStore) {
  StationConfig config;
  config.turntable.link.transport = "tcp";
  config.turntable.link.host = "192.0.2.20";  // TEST-NET-1: never an address of this host
  config.turntable.link.port = 502;
  config.turntable.link.unit_id = 3;
  const auto port = dir.write("ttyUSB0", "");
  std::filesystem::create_symlink(port, dir.path / "by-id-usb-FTDI");
  config.compass.port = (dir.path / "by-id-usb-FTDI").string();
  config.db_path = dir.path / "line.db";
  const auto r = station_resources(config, "SN1");
  ASSERT_EQ(r.size(), 3u);
  EXPECT_EQ(r[0].id, "turntable modbus tcp 192.0.2.20:502 unit 3");
  EXPECT_EQ(r[0].description, "turntable modbus tcp 192.0.2.20:502 unit 3");
  EXPECT_EQ(r[1].id, "compass port " + std::filesystem::canonical(port).string());  // the symlink resolved
  // A store not created yet: its directory and name.
  struct stat st {};
  ASSERT_EQ(::stat(dir.path.c_str(), &st), 0);
  EXPECT_EQ(r[2].id, fmt::format("unit SN1 in store line.db in directory {}:{}", st.st_dev, st.st_ino));
  EXPECT_EQ(r[2].description, "unit SN1 in " + std::filesystem::weakly_canonical(dir.path / "line.db").string());
  // An RTU line has one master: the unit id does not matter.
  config.turntable.link.transport = "rtu";
  config.turntable.link.device = port.string();
  const auto a = station_resources(config, "SN1")[0].id;
  config.turntable.link.unit_id = 9;
  EXPECT_EQ(station_resources(config, "SN1")[0].id, a);
  EXPECT_EQ(a, "turntable modbus rtu line " + std::filesystem::canonical(port).string());
}

TEST_F(LockDir, EveryNameOfThisHostIsOneTable) {
  for (const char* alias : {"127.0.0.1", "localhost", "127.0.0.01", "2130706433", "127.1", "0x7f.0.0.1", "127.0.0.2", "0.0.0.0"})
    EXPECT_EQ(canonical_host_addresses(alias), std::vector<std::string>{"local"}) << alias;
  // An address of one of this host's interfaces reaches the same server as loopback does.
  ifaddrs* list = nullptr;
  ASSERT_EQ(::getifaddrs(&list), 0);
  for (const ifaddrs* i = list; i != nullptr; i = i->ifa_next) {
    if (i->ifa_addr == nullptr || i->ifa_addr->sa_family != AF_INET) continue;
    char text[INET_ADDRSTRLEN] = {};
    ::inet_ntop(AF_INET, &reinterpret_cast<const sockaddr_in*>(i->ifa_addr)->sin_addr, text, sizeof text);
    EXPECT_EQ(canonical_host_addresses(text), std::vector<std::string>{"local"}) << text;
  }
  ::freeifaddrs(list);
}

TEST_F(LockDir, ATableClaimedUnderOneNameIsRefusedUnderEachAlias) {
  StationConfig config;
  config.compass.port = (dir.path / "compass-a").string();
  config.db_path = dir.path / "a.db";
  config.turntable.link.host = "127.0.0.1";
  config.turntable.link.port = 1502;
  const auto held = claim_station(config, "SN1");
  for (const char* alias : {"localhost", "127.0.0.01", "2130706433"}) {
    StationConfig other = config;
    other.turntable.link.host = alias;
    other.compass.port = (dir.path / "compass-b").string();
    other.db_path = dir.path / "b.db";
    try {
      claim_station(other, "SN2");
      ADD_FAILURE() << alias << " was not seen as 127.0.0.1";
    } catch (const ResourceBusy& e) {
      EXPECT_NE(std::string(e.what()).find(fmt::format("turntable modbus tcp {}:1502 unit 1 is in use", alias)),
                std::string::npos)
          << e.what();
    }
  }
  // Another port or unit id on this host is another table.
  StationConfig next = config;
  next.compass.port = (dir.path / "compass-c").string();
  next.db_path = dir.path / "c.db";
  next.turntable.link.port = 1503;
  EXPECT_NO_THROW(claim_station(next, "SN3"));
}

TEST_F(LockDir, ARemoteHostIsOneTableUnderEveryNumericForm) {
  // 192.0.2.7 (TEST-NET-1) written four ways.
  for (const char* alias : {"192.0.2.7", "192.0.2.07", "3221225991", "::ffff:192.0.2.7"})
    EXPECT_EQ(canonical_host_addresses(alias), std::vector<std::string>{"192.0.2.7"}) << alias;
  EXPECT_EQ(canonical_host_addresses("2001:DB8:0::7"), std::vector<std::string>{"2001:db8::7"});
  StationConfig config;
  config.turntable.link.host = "2001:db8::7";
  config.turntable.link.port = 502;
  EXPECT_EQ(station_resources(config, "SN1")[0].id, "turntable modbus tcp [2001:db8::7]:502 unit 1");
}

TEST_F(LockDir, AStoreIsClaimedByItsFileAndByItsNameBeforeItExists) {
  StationConfig config;
  config.db_path = dir.path / "line.db";
  config.compass.port = (dir.path / "compass-a").string();
  const auto held = claim_station(config, "SN1");  // the store does not exist yet
  db::RunStore::open(config.db_path);               // the run creates it
  StationConfig later = config;
  later.turntable.link.port = 1600;
  later.compass.port = (dir.path / "compass-b").string();
  EXPECT_THROW(claim_station(later, "SN1"), ResourceBusy);  // same unit, same store, now by its inode too
  EXPECT_NO_THROW(claim_station(later, "SN2"));             // another unit in the same store
  // A second hard link shares the file's claim ...
  std::filesystem::create_hard_link(config.db_path, dir.path / "alias.db");
  StationConfig linked = later;
  linked.db_path = dir.path / "alias.db";
  const auto a = ids_of(station_resources(config, "SN1"));
  const auto b = ids_of(station_resources(linked, "SN1"));
  ASSERT_EQ(a.size(), 4u);
  ASSERT_EQ(b.size(), 4u);
  EXPECT_EQ(a[2], b[2]);  // unit SN1 in store file DEV:INO
  EXPECT_NE(a[3], b[3]);  // the names differ
}

TEST_F(LockDir, AStoreIsNotClaimedThroughASecondHardLink) {
  StationConfig config;
  config.db_path = dir.path / "line.db";
  config.compass.port = (dir.path / "compass-a").string();
  db::RunStore::open(config.db_path);
  const auto held = claim_station(config, "SN1");
  std::filesystem::create_hard_link(config.db_path, dir.path / "alias.db");
  StationConfig linked = config;
  linked.db_path = dir.path / "alias.db";
  linked.turntable.link.port = 1600;
  linked.compass.port = (dir.path / "compass-b").string();
  EXPECT_THROW(claim_station(linked, "SN1"), std::runtime_error);  // the same unit through the other name
  // Not even for another unit: SQLite would keep two WALs for the one file.
  try {
    claim_station(linked, "SN9");
    ADD_FAILURE() << "a hard-linked store was claimed";
  } catch (const ResourceBusy&) {
    ADD_FAILURE() << "refused as busy, not for its links";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("the run store has 2 hard links"), std::string::npos) << e.what();
  }
}

TEST_F(LockDir, ARunOnAHardLinkedStoreIsRefusedAndTheStoreUnchanged) {
  TestRig t;
  std::ostringstream log;
  ASSERT_EQ(run_quietly(t.config, "SIM-0001", log).exit_code, kExitPass) << log.str();
  std::filesystem::create_hard_link(t.config.db_path, t.dir.path / "alias.db");
  const std::string before = read_all(t.config.db_path);
  StationConfig linked = t.config;
  linked.db_path = t.dir.path / "alias.db";
  const auto commands = t.rig->modbus_server().counters().commands;
  EXPECT_THROW(run_quietly(linked, "SIM-0001", log), std::runtime_error);
  EXPECT_EQ(t.rig->modbus_server().counters().commands, commands);
  EXPECT_EQ(read_all(t.config.db_path), before);
}

TEST_F(LockDir, ARunOnATableClaimedUnderAnotherNameIsRefused) {
  TestRig t;
  StationConfig other = t.config;
  other.turntable.link.host = "localhost";
  other.compass.port = (t.dir.path / "another-port").string();
  other.db_path = t.dir.path / "other.db";
  const auto held = claim_station(other, "SIM-0777");
  std::ostringstream log;
  EXPECT_THROW(run_quietly(t.config, "SIM-0001", log), ResourceBusy);  // 127.0.0.1
  EXPECT_EQ(t.rig->modbus_server().counters().commands, 0u);
  EXPECT_FALSE(std::filesystem::exists(t.config.db_path));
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
  const auto unit = station_resources(t.config, "SIM-0001").back();
  const auto unit_claim = ResourceLock::acquire(unit.id, "station other, unit SIM-0001", unit.description);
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
