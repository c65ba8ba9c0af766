// What the commands that read a store do with a store that is not there and with stored text
// that a unit or a tamperer made hostile: a missing store is refused, never created; a serial
// that is not UTF-8 is exported and replayed (replaced, never a JSON exception); control
// characters never reach the terminal raw.
#include <algorithm>
#include <filesystem>
#include <string>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "cli/commands.hpp"
#include "db/recorded_unit.hpp"

namespace compass::rig {
namespace {

namespace fs = std::filesystem;
using db::cli;

int line_count(const std::string& text) { return static_cast<int>(std::count(text.begin(), text.end(), '\n')); }

TEST(MissingStore, EveryReaderAndReplayRefuseItAndCreateNothing) {
  db::test::TempDir dir;
  const fs::path typo = dir / "typo.db";
  const std::vector<std::vector<std::string>> commands{
      {"replay", "--db", typo.string()},
      {"replay", "--db", typo.string(), "--unit", "SIM-42"},
      {"export", "--db", typo.string(), "--unit", "SIM-42", "--format", "csv"},
      {"report", "--db", typo.string(), "--output", (dir / "r.html").string()},
      {"verify", "--db", typo.string()},
  };
  for (const auto& args : commands) {
    const auto r = cli(args);
    EXPECT_EQ(r.exit_code, 1) << args[0] << ": " << r.out << r.err;
    EXPECT_NE(r.err.find(typo.string() + ": no such run store"), std::string::npos) << args[0] << ": " << r.err;
    EXPECT_EQ(line_count(r.err), 1) << r.err;
    EXPECT_FALSE(fs::exists(typo)) << args[0] << " created the store";
    EXPECT_FALSE(fs::exists(dir / "r.html"));
  }
  // An empty file (touch) is not a store either; replay leaves it as it is.
  db::test::write_bytes(typo, "");
  const auto r = cli({"replay", "--db", typo.string()});
  EXPECT_EQ(r.exit_code, 1) << r.err;
  EXPECT_EQ(fs::file_size(typo), 0u);
}

/// A store whose unit serial was rewritten behind its back to `serial_sql` (an SQL expression).
class TamperedSerial : public ::testing::Test {
 protected:
  void tamper(const std::string& serial_sql) {
    db_ = dir_ / "line.db";
    {
      auto store = db::RunStore::open(db_);
      db::record_unit(store, "SIM-42", 11);
    }
    db::test::raw_exec(db_, "UPDATE units SET serial = " + serial_sql + " WHERE serial = 'SIM-42'");
  }
  db::test::TempDir dir_;
  fs::path db_;
};

TEST_F(TamperedSerial, ANonUtf8SerialIsExportedAsJsonAndReplayed) {
  tamper("CAST(X'53494DFF2D3432' AS TEXT)");  // "SIM\xff-42"
  const std::string serial = "SIM\xff-42";
  const auto j = cli({"export", "--db", db_.string(), "--unit", serial, "--format", "json"});
  ASSERT_EQ(j.exit_code, 0) << j.err;
  const auto doc = nlohmann::json::parse(j.out);  // valid UTF-8 JSON
  EXPECT_EQ(doc["unit"]["serial"], "SIM\xEF\xBF\xBD-42");  // U+FFFD for the bad byte
  EXPECT_EQ(doc["calibration"]["method"], "ellipsoid");

  const auto r = cli({"replay", "--db", db_.string()});
  EXPECT_EQ(r.exit_code, 0) << r.out << r.err;
  EXPECT_NE(r.out.find("replayed 1 run(s)"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("SIM\\xff-42 run 1:"), std::string::npos) << r.out;  // escaped on the terminal
  EXPECT_EQ(r.out.find('\xff'), std::string::npos) << r.out;
  const auto store = db::RunStore::open(db_, db::RunStore::Mode::read_only);
  EXPECT_EQ(store.certificates(1).size(), 2u);  // the original and the replay's
}

TEST_F(TamperedSerial, ControlCharactersInASerialNeverReachTheTerminalRaw) {
  tamper("'SIM' || char(27) || '[2J' || char(13) || char(10) || 'OK-42'");
  const auto v = cli({"verify", "--db", db_.string()});
  EXPECT_EQ(v.exit_code, 0) << v.err;
  EXPECT_EQ(v.out.find('\x1b'), std::string::npos) << v.out;
  EXPECT_EQ(v.out.find('\r'), std::string::npos) << v.out;
  EXPECT_NE(v.out.find("unit SIM\\x1b[2J\\x0d\\x0aOK-42  run 1"), std::string::npos) << v.out;
  EXPECT_EQ(line_count(v.out), 2) << v.out;  // one certificate line and the count

  const auto r = cli({"replay", "--db", db_.string()});
  EXPECT_EQ(r.out.find('\x1b'), std::string::npos) << r.out;
  EXPECT_EQ(line_count(r.out), 2) << r.out;  // the run's difference line and the summary

  // An error that quotes the serial is one line too.
  const auto e = cli({"export", "--db", db_.string(), "--unit", "SIM\x1b[2J\r\nOK-42", "--run", "99", "--format", "csv"});
  EXPECT_EQ(e.exit_code, 1);
  EXPECT_EQ(line_count(e.err), 1) << e.err;
  EXPECT_EQ(e.err.find('\x1b'), std::string::npos) << e.err;
}

TEST(TerminalSafe, KeepsPrintableUtf8AndEscapesEverythingElse) {
  using cli::terminal_safe;
  EXPECT_EQ(terminal_safe("SN-0042 \xc2\xb0 \xe2\x9c\x93"), "SN-0042 \xc2\xb0 \xe2\x9c\x93");  // degree sign, check mark
  EXPECT_EQ(terminal_safe("a\tb\nc\x7f"), "a\\x09b\\x0ac\\x7f");
  EXPECT_EQ(terminal_safe("back\\slash"), "back\\\\slash");
  EXPECT_EQ(terminal_safe("\xc2\x9b" "31m"), "\\xc2\\x9b31m");   // U+009B, CSI
  EXPECT_EQ(terminal_safe("\xc0\xaf"), "\\xc0\\xaf");            // overlong '/'
  EXPECT_EQ(terminal_safe("\xed\xa0\x80"), "\\xed\\xa0\\x80");   // a surrogate
  EXPECT_EQ(terminal_safe("\xe2\x9c"), "\\xe2\\x9c");            // truncated
  EXPECT_EQ(terminal_safe("\xf0\x9f\x98\x80"), "\xf0\x9f\x98\x80");
}

}  // namespace
}  // namespace compass::rig
