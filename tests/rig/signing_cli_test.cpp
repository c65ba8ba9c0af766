// Signed certificates through the command line: `keygen`, `verify --trust` against every kind of
// tampering (each detected, exit 3), `replay --signing-key`, the JSON export checked with the
// openssl command line as docs/certificates.md tells a customer to, and the C header comment.
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <sqlite3.h>

#include "compass/db/certificate_payload.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "compass/rig/cli.hpp"
#include "compass/rig/station/certificate_signing.hpp"
#include "db/raw_sqlite.hpp"
#include "db/recorded_unit.hpp"
#include "db/test_support.hpp"

#ifndef COMPASS_RIG_EXE
#error "COMPASS_RIG_EXE must name the compass-rig executable"
#endif

namespace compass::rig {
namespace {

namespace fs = std::filesystem;
using db::test::raw_exec;
using db::test::read_bytes;

using Result = db::CliResult;  // compass-rig in this process, output captured: db::cli()
using db::cli;

/// `/bin/sh -c COMMAND` as a child process, stdout and stderr captured through files in `dir`.
Result sh(const std::string& command, const fs::path& dir) {
  const fs::path out = dir / ".sh-out", err = dir / ".sh-err";
  const std::string full = "(" + command + ") >" + out.string() + " 2>" + err.string();
  const int status = std::system(full.c_str());
  Result r{WIFEXITED(status) ? WEXITSTATUS(status) : -1, read_bytes(out), read_bytes(err)};
  fs::remove(out);
  fs::remove(err);
  return r;
}

bool have_openssl(const fs::path& dir) { return sh("command -v openssl", dir).exit_code == 0; }

int lines(const std::string& text) { return static_cast<int>(std::count(text.begin(), text.end(), '\n')); }

/// The line verify printed for certificate `id`.
std::string line_of(const std::string& out, db::CertificateId id) {
  std::istringstream in(out);
  for (std::string line; std::getline(in, line);)
    if (line.find(" certificate " + std::to_string(id) + " (") != std::string::npos) return line;
  return "(no line for certificate " + std::to_string(id) + ")";
}

std::string status_of(const std::string& line) {
  const auto end = line.find("  ");
  return line.substr(0, end);
}

/// A store with one completed run of unit U-0001 (two calibration and two verification
/// positions) and its certificate, signed with `key` (unsigned without one).
struct SignedStore {
  fs::path path;
  db::RunId run = 0;
  db::CertificateId certificate = 0;
};

SignedStore make_store(const fs::path& path, const db::SigningKey* key) {
  SignedStore s{path};
  db::RunStore store = db::RunStore::open(path);
  s.run = db::test::begin_test_run(store);
  for (int i = 0; i < 2; ++i) store.record_position(s.run, db::test::expected_position(db::Phase::calibration, i, 5));
  for (int i = 0; i < 2; ++i) store.record_position(s.run, db::test::expected_position(db::Phase::verification, i, 4));
  db::Calibration calibration;
  calibration.run_id = s.run;
  calibration.method = "cia";
  calibration.mag_matrix = {1.01, 0.002, -0.003, 0.001, 0.99, 0.004, -0.002, 0.003, 1.02};
  calibration.mag_offset_uT = {11.5, -3.25, 0.5};
  calibration.id = store.store_calibration(calibration);
  db::Certificate c;
  c.run_id = s.run;
  c.calibration_id = calibration.id;
  c.verdict = db::Verdict::fail;
  c.limit_deg = 0.5;
  c.peak_error_deg = 0.75;
  c.rms_error_deg = 0.4;
  c.mean_error_deg = -0.1;
  c.source = db::Source::run;
  const db::Run run = store.run(s.run).value();
  sign_certificate(c, run, calibration, "CMPS-3", "1.2.0", store.samples_digests(s.run), key);
  s.certificate = store.store_certificate(c);
  store.set_run_state(s.run, db::RunState::completed);
  return s;
}

/// A station key pair written as compass-rig keygen writes it.
struct KeyFiles {
  db::SigningKey key = db::SigningKey::generate();
  fs::path private_file, public_file;
  KeyFiles(const fs::path& dir, const std::string& name)
      : private_file(dir / (name + ".key")), public_file(dir / (name + ".pub")) {
    db::test::write_bytes(private_file, key.pem());
    db::test::write_bytes(public_file, key.public_key().pem());
  }
};

class SignedCertificates : public ::testing::Test {
 protected:
  void SetUp() override { store_ = make_store(dir_ / "line.db", &station_.key); }
  Result verify(std::vector<std::string> extra = {}) {
    std::vector<std::string> args = {"verify", "--db", store_.path.string()};
    args.insert(args.end(), extra.begin(), extra.end());
    return cli(args);
  }
  Result verify_trusting_the_station() { return verify({"--trust", station_.public_file.string()}); }

  db::test::TempDir dir_;
  KeyFiles station_{dir_.path(), "st1"};
  SignedStore store_;
};

TEST_F(SignedCertificates, ASignedCertificateVerifiesWithItsStationKey) {
  const std::string before = read_bytes(store_.path);
  const Result r = verify_trusting_the_station();
  EXPECT_EQ(r.exit_code, 0) << r.out << r.err;
  const std::string line = line_of(r.out, store_.certificate);
  EXPECT_EQ(status_of(line), "OK") << line;
  EXPECT_NE(line.find("key " + station_.key.fingerprint().substr(0, 16)), std::string::npos) << line;
  EXPECT_NE(r.out.find("1 certificate(s) checked: 1 OK; signatures checked against 1 trusted key(s)"), std::string::npos)
      << r.out;
  const Result without = verify();
  EXPECT_EQ(without.exit_code, 0) << without.out;
  EXPECT_NE(without.out.find("signatures not checked (no --trust)"), std::string::npos) << without.out;
  EXPECT_EQ(read_bytes(store_.path), before) << "verify must not modify the store";
}

TEST_F(SignedCertificates, AForgedSecondCertificateIsADuplicate) {
  // The file refuses a second run certificate from any writer ...
  {
    sqlite3* raw = nullptr;
    ASSERT_EQ(sqlite3_open(store_.path.c_str(), &raw), SQLITE_OK);
    const int rc = sqlite3_exec(raw,
                                "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, "
                                "rms_error_deg, mean_error_deg, samples_sha256, detail_json, source, created_utc_ms) "
                                "SELECT run_id, calibration_id, 'pass', limit_deg, 0.1, 0.05, 0.0, samples_sha256, "
                                "detail_json, 'run', created_utc_ms FROM certificates",
                                nullptr, nullptr, nullptr);
    sqlite3_close(raw);
    EXPECT_NE(rc, SQLITE_OK) << "the one-per-run trigger must refuse a second run certificate";
  }
  // ... so a forger drops the trigger and copies the signed row with a PASS verdict.
  raw_exec(store_.path,
           "DROP TRIGGER certificates_one_per_run;"
           "INSERT INTO certificates (run_id, calibration_id, verdict, limit_deg, peak_error_deg, rms_error_deg, "
           "mean_error_deg, samples_sha256, detail_json, source, created_utc_ms, payload, signature, key_fingerprint) "
           "SELECT run_id, calibration_id, 'pass', limit_deg, 0.1, 0.05, 0.0, samples_sha256, detail_json, 'run', "
           "created_utc_ms, payload, signature, key_fingerprint FROM certificates;");
  const Result r = verify_trusting_the_station();
  EXPECT_EQ(r.exit_code, 3) << r.out;
  EXPECT_EQ(status_of(line_of(r.out, store_.certificate)), "OK") << r.out;
  const std::string forged = line_of(r.out, store_.certificate + 1);
  EXPECT_EQ(status_of(forged), "DUPLICATE") << r.out;
  EXPECT_NE(forged.find("already has its own certificate " + std::to_string(store_.certificate)), std::string::npos);
  // Every reader keeps showing the run's own certificate.
  const Result exported = cli({"export", "--db", store_.path.string(), "--unit", "U-0001", "--format", "json"});
  ASSERT_EQ(exported.exit_code, 0) << exported.err;
  const auto j = nlohmann::json::parse(exported.out);
  EXPECT_EQ(j["certificate"]["id"], store_.certificate);
  EXPECT_EQ(j["certificate"]["verdict"], "fail");
}

TEST_F(SignedCertificates, AVerdictFlippedWithTheTriggersDroppedIsASignatureThatNoLongerCoversTheRow) {
  raw_exec(store_.path, "DROP TRIGGER certificates_no_update; UPDATE certificates SET verdict = 'pass';");
  for (const Result& r : {verify_trusting_the_station(), verify()}) {
    EXPECT_EQ(r.exit_code, 3) << r.out;
    const std::string line = line_of(r.out, store_.certificate);
    EXPECT_EQ(status_of(line), "SIGNATURE INVALID") << line;
    EXPECT_NE(line.find("the stored rows differ from the signed payload: certificate.verdict"), std::string::npos) << line;
  }
}

TEST_F(SignedCertificates, AChangedSampleIsDetectedEvenWithTheDocumentedHashRecomputed) {
  // The forger changes one reading and writes the hash of the documented serialization of the
  // changed samples into the certificate row.
  raw_exec(store_.path,
           "DROP TRIGGER samples_no_update; DROP TRIGGER certificates_no_update;"
           "UPDATE samples SET mag_x_uT = mag_x_uT + 0.5 WHERE ordinal = 1 AND "
           "position_id = (SELECT min(id) FROM positions WHERE phase = 'verification');");
  const db::SamplesDigests now = db::RunStore::open_read_only(store_.path).samples_digests(store_.run);
  raw_exec(store_.path, "UPDATE certificates SET samples_sha256 = '" + now.all + "';");
  Result r = verify_trusting_the_station();
  EXPECT_EQ(r.exit_code, 3) << r.out;
  std::string line = line_of(r.out, store_.certificate);
  EXPECT_EQ(status_of(line), "SAMPLES CHANGED") << line;
  EXPECT_NE(line.find("the signed payload names samples sha256"), std::string::npos) << line;

  // Rewriting the payload too (it is documented) leaves a signature that covers other bytes.
  const auto store = db::RunStore::open_read_only(store_.path);
  const db::Run run = store.run(store_.run).value();
  db::Certificate c = store.run_certificate(store_.run).value();
  const db::Calibration calibration = store.calibration(c.calibration_id).value();
  db::PayloadRecords records{"U-0001", "CMPS-3", "1.2.0", &run, &calibration, &c, now};
  const std::string rewritten = db::certificate_payload(records);
  ASSERT_NE(rewritten, c.payload.value());
  raw_exec(store_.path, "UPDATE certificates SET payload = '" + rewritten + "';");
  r = verify_trusting_the_station();
  EXPECT_EQ(r.exit_code, 3) << r.out;
  line = line_of(r.out, store_.certificate);
  EXPECT_EQ(status_of(line), "SIGNATURE INVALID") << line;
  EXPECT_NE(line.find("the signature does not verify"), std::string::npos) << line;
}

TEST_F(SignedCertificates, AChangedCoefficientIsDetected) {
  raw_exec(store_.path, "DROP TRIGGER calibrations_no_update; UPDATE calibrations SET mag_m11 = mag_m11 + 1e-9;");
  const Result r = verify_trusting_the_station();
  EXPECT_EQ(r.exit_code, 3) << r.out;
  const std::string line = line_of(r.out, store_.certificate);
  EXPECT_EQ(status_of(line), "SIGNATURE INVALID") << line;
  EXPECT_NE(line.find("calibration.mag.matrix[1][1]"), std::string::npos) << line;
}

TEST_F(SignedCertificates, ACertificateSignedByAnotherStationsKeyIsUntrusted) {
  const KeyFiles other(dir_.path(), "st2");
  const SignedStore elsewhere = make_store(dir_ / "st2.db", &other.key);
  const Result r = cli({"verify", "--db", elsewhere.path.string(), "--trust", station_.public_file.string()});
  EXPECT_EQ(r.exit_code, 3) << r.out;
  const std::string line = line_of(r.out, elsewhere.certificate);
  EXPECT_EQ(status_of(line), "UNTRUSTED KEY") << line;
  EXPECT_NE(line.find("signed by key " + other.key.fingerprint().substr(0, 16)), std::string::npos) << line;
  // Trusting both stations accepts it.
  const Result both = cli({"verify", "--db", elsewhere.path.string(), "--trust", station_.public_file.string(),
                           other.public_file.string()});
  EXPECT_EQ(both.exit_code, 0) << both.out;
  // A key that claims a trusted fingerprint does not make the signature valid.
  raw_exec(elsewhere.path, "DROP TRIGGER certificates_no_update; UPDATE certificates SET key_fingerprint = '" +
                               station_.key.fingerprint() + "';");
  const Result claimed = cli({"verify", "--db", elsewhere.path.string(), "--trust", station_.public_file.string()});
  EXPECT_EQ(claimed.exit_code, 3) << claimed.out;
  EXPECT_EQ(status_of(line_of(claimed.out, elsewhere.certificate)), "SIGNATURE INVALID") << claimed.out;
}

TEST_F(SignedCertificates, ATruncatedSignatureIsInvalid) {
  // The column's CHECK (64 bytes) has to be switched off for this, as a forger would.
  raw_exec(store_.path,
           "PRAGMA ignore_check_constraints = 1; DROP TRIGGER certificates_no_update;"
           "UPDATE certificates SET signature = substr(signature, 1, 63);");
  for (const Result& r : {verify_trusting_the_station(), verify()}) {
    EXPECT_EQ(r.exit_code, 3) << r.out;
    const std::string line = line_of(r.out, store_.certificate);
    EXPECT_EQ(status_of(line), "SIGNATURE INVALID") << line;
    EXPECT_NE(line.find("the signature is 63 bytes, not 64"), std::string::npos) << line;
  }
  // One flipped bit of a whole signature too.
  const SignedStore fresh = make_store(dir_ / "fresh.db", &station_.key);
  {
    const auto store = db::RunStore::open_read_only(fresh.path);
    std::string sig = store.run_certificate(fresh.run)->signature.value();
    sig[10] = static_cast<char>(sig[10] ^ 0x01);
    std::string hex;
    for (unsigned char ch : sig) hex += fmt::format("{:02x}", ch);
    raw_exec(fresh.path, "DROP TRIGGER certificates_no_update; UPDATE certificates SET signature = x'" + hex + "';");
  }
  const Result flipped = cli({"verify", "--db", fresh.path.string(), "--trust", station_.public_file.string()});
  EXPECT_EQ(flipped.exit_code, 3) << flipped.out;
  EXPECT_NE(line_of(flipped.out, fresh.certificate).find("SIGNATURE INVALID"), std::string::npos) << flipped.out;
}

TEST_F(SignedCertificates, UnsignedCertificatesFailOnlyWhereSignaturesAreAskedFor) {
  const SignedStore plain = make_store(dir_ / "unsigned.db", nullptr);
  const Result r = cli({"verify", "--db", plain.path.string()});
  EXPECT_EQ(r.exit_code, 0) << r.out;
  EXPECT_EQ(status_of(line_of(r.out, plain.certificate)), "UNSIGNED") << r.out;
  EXPECT_NE(line_of(r.out, plain.certificate).find("  unsigned"), std::string::npos) << r.out;
  const Result trusted = cli({"verify", "--db", plain.path.string(), "--trust", station_.public_file.string()});
  EXPECT_EQ(trusted.exit_code, 3) << trusted.out;
  EXPECT_EQ(status_of(line_of(trusted.out, plain.certificate)), "UNSIGNED") << trusted.out;
  // A signature stripped from a signed certificate leaves an unsigned one: it fails under --trust.
  raw_exec(store_.path, "DROP TRIGGER certificates_no_update; UPDATE certificates SET signature = NULL, key_fingerprint = NULL;");
  EXPECT_EQ(verify_trusting_the_station().exit_code, 3);
}

TEST_F(SignedCertificates, ReplaysAreSeparateRowsThatASigningReplaySigns) {
  // A unit recorded from calib's forward model (its samples can be fitted), original unsigned.
  const fs::path path = dir_ / "recorded.db";
  db::RunId run = 0;
  {
    db::RunStore store = db::RunStore::open(path);
    run = db::record_unit(store, "SIM-42", 99);
  }
  const db::CertificateId own = db::RunStore::open_read_only(path).run_certificate(run)->id;
  const Result unsigned_replay = cli({"replay", "--db", path.string()});
  ASSERT_EQ(unsigned_replay.exit_code, 0) << unsigned_replay.out << unsigned_replay.err;
  const Result signed_replay = cli({"replay", "--db", path.string(), "--signing-key", station_.private_file.string()});
  ASSERT_EQ(signed_replay.exit_code, 0) << signed_replay.out << signed_replay.err;
  const Result r = cli({"verify", "--db", path.string(), "--trust", station_.public_file.string()});
  EXPECT_EQ(r.exit_code, 3) << r.out;  // the original and the first replay are unsigned
  EXPECT_EQ(status_of(line_of(r.out, own)), "UNSIGNED") << r.out;
  EXPECT_EQ(status_of(line_of(r.out, own + 1)), "UNSIGNED") << r.out;
  const std::string signed_line = line_of(r.out, own + 2);
  EXPECT_EQ(status_of(signed_line), "OK") << r.out;
  EXPECT_NE(signed_line.find("(pass, replay)  key " + station_.key.fingerprint().substr(0, 16)), std::string::npos) << r.out;
  const auto payload = nlohmann::json::parse(db::RunStore::open_read_only(path).certificates(run).at(2).payload.value());
  EXPECT_EQ(payload["certificate"]["source"], "replay");
  EXPECT_EQ(payload["unit"]["model"], "CMPS-3");
  // The run's own certificate stays the one shown.
  const auto j = nlohmann::json::parse(cli({"export", "--db", path.string(), "--unit", "SIM-42", "--format", "json"}).out);
  EXPECT_EQ(j["certificate"]["id"], own);
  EXPECT_EQ(j["certificate"]["source"], "run");
  EXPECT_EQ(j["certificate"]["verdict"], "fail");
  // A key that cannot sign is refused before anything is replayed.
  const Result bad = cli({"replay", "--db", path.string(), "--signing-key", station_.public_file.string()});
  EXPECT_EQ(bad.exit_code, 1);
  EXPECT_NE(bad.err.find("--signing-key: " + station_.public_file.string() + ": not an unencrypted PEM private key"),
            std::string::npos)
      << bad.err;
  EXPECT_EQ(db::RunStore::open_read_only(path).certificates(run).size(), 3u);
}

TEST_F(SignedCertificates, TrustedKeysThatCannotBeReadAreBadInput) {
  db::test::write_bytes(dir_ / "notes.txt", "not a key\n");
  for (const fs::path& bad : {dir_ / "notes.txt", dir_ / "missing.pub", station_.private_file}) {
    const Result r = verify({"--trust", bad.string()});
    EXPECT_EQ(r.exit_code, 1) << bad;
    EXPECT_EQ(lines(r.err), 1) << r.err;
    EXPECT_NE(r.err.find("--trust " + bad.string()), std::string::npos) << r.err;
    EXPECT_EQ(r.out, "");
  }
}

TEST_F(SignedCertificates, TheExportedPayloadVerifiesWithTheOpensslCommandLine) {
  if (!have_openssl(dir_.path())) GTEST_SKIP() << "no openssl command line";
  const fs::path exported = dir_ / "cert.json";
  ASSERT_EQ(cli({"export", "--db", store_.path.string(), "--unit", "U-0001", "--format", "json", "--output",
                 exported.string()})
                .exit_code,
            0);
  const auto j = nlohmann::json::parse(read_bytes(exported));
  const auto& cert = j.at("certificate");
  EXPECT_EQ(cert.at("signing"), "ed25519");
  EXPECT_EQ(cert.at("key_fingerprint"), station_.key.fingerprint());
  const std::string payload = cert.at("payload").get<std::string>();
  EXPECT_EQ(payload, db::RunStore::open_read_only(store_.path).run_certificate(store_.run)->payload.value());
  // docs/certificates.md, "Checking a certificate without compass-rig": what jq -j and jq -r
  // extract, then openssl.
  db::test::write_bytes(dir_ / "cert.payload", payload);
  db::test::write_bytes(dir_ / "cert.sig.b64", cert.at("signature").get<std::string>() + "\n");
  const std::string d = dir_.path().string();
  const std::string check = "openssl pkeyutl -verify -pubin -inkey " + station_.public_file.string() + " -rawin -in " + d +
                            "/cert.payload -sigfile " + d + "/cert.sig";
  ASSERT_EQ(sh("openssl base64 -d -A -in " + d + "/cert.sig.b64 -out " + d + "/cert.sig", dir_.path()).exit_code, 0);
  const Result ok = sh(check, dir_.path());
  EXPECT_EQ(ok.exit_code, 0) << ok.out << ok.err;
  EXPECT_NE(ok.out.find("Signature Verified Successfully"), std::string::npos) << ok.out;
  // The fingerprint of the customer's copy of the public key, as documented.
  const Result fp = sh("openssl pkey -pubin -in " + station_.public_file.string() + " -outform DER | tail -c 32 | sha256sum",
                       dir_.path());
  EXPECT_EQ(fp.out.substr(0, 64), station_.key.fingerprint()) << fp.out << fp.err;
  // A payload with its verdict changed is refused.
  std::string forged = payload;
  const auto at = forged.find("\"verdict\":\"fail\"");
  ASSERT_NE(at, std::string::npos) << forged;
  forged.replace(at, 16, "\"verdict\":\"pass\"");
  db::test::write_bytes(dir_ / "cert.payload", forged);
  const Result refused = sh(check, dir_.path());
  EXPECT_NE(refused.exit_code, 0) << refused.out;
  EXPECT_NE(refused.out.find("Signature Verification Failure"), std::string::npos) << refused.out << refused.err;
}

TEST_F(SignedCertificates, TheCHeaderAndTheReportNameTheKeyOrSayUnsigned) {
  const Result header = cli({"export", "--db", store_.path.string(), "--unit", "U-0001", "--format", "c-header"});
  ASSERT_EQ(header.exit_code, 0) << header.err;
  EXPECT_NE(header.out.find(" * Certificate signed (Ed25519) by station key " + station_.key.fingerprint() + ";"),
            std::string::npos)
      << header.out;
  const fs::path html = dir_ / "r.html";
  ASSERT_EQ(cli({"report", "--db", store_.path.string(), "--unit", "U-0001", "--output", html.string()}).exit_code, 0);
  const std::string page = read_bytes(html);
  EXPECT_NE(page.find("<code>" + station_.key.fingerprint() + "</code>"), std::string::npos);
  EXPECT_NE(page.find(db::base64_encode(db::RunStore::open_read_only(store_.path).run_certificate(store_.run)->signature.value())),
            std::string::npos);

  const SignedStore plain = make_store(dir_ / "unsigned.db", nullptr);
  const Result h2 = cli({"export", "--db", plain.path.string(), "--unit", "U-0001", "--format", "c-header"});
  EXPECT_NE(h2.out.find(" * Certificate UNSIGNED"), std::string::npos) << h2.out;
  const auto j = nlohmann::json::parse(cli({"export", "--db", plain.path.string(), "--unit", "U-0001", "--format", "json"}).out);
  EXPECT_EQ(j["certificate"]["signing"], "unsigned");
  EXPECT_TRUE(j["certificate"]["payload"].is_null());
  EXPECT_TRUE(j["certificate"]["signature"].is_null());
  ASSERT_EQ(cli({"report", "--db", plain.path.string(), "--unit", "U-0001", "--output", html.string()}).exit_code, 0);
  EXPECT_NE(read_bytes(html).find("<span class=\"bad\">UNSIGNED</span>"), std::string::npos);
  ASSERT_EQ(cli({"report", "--db", plain.path.string(), "--output", html.string()}).exit_code, 0);
  EXPECT_NE(read_bytes(html).find("<tr><th>unsigned certificates</th><td><span class=\"bad\">1</span></td></tr>"),
            std::string::npos);
}

// ---- keygen, through the binary (file modes depend on the process's umask) ----

class Keygen : public ::testing::Test {
 protected:
  Result keygen(const std::string& out, const std::string& umask = "022") {
    return sh("umask " + umask + "; exec " + std::string(COMPASS_RIG_EXE) + " keygen --out " + out, dir_.path());
  }
  db::test::TempDir dir_;
};

TEST_F(Keygen, WritesAPrivateKeyOnlyItsOwnerCanReadAndThePublicKeyWithItsFingerprint) {
  const Result r = keygen((dir_ / "st1").string(), "000");
  ASSERT_EQ(r.exit_code, 0) << r.err;
  struct stat key_st {}, pub_st {};
  ASSERT_EQ(::stat((dir_ / "st1.key").c_str(), &key_st), 0);
  ASSERT_EQ(::stat((dir_ / "st1.pub").c_str(), &pub_st), 0);
  EXPECT_EQ(key_st.st_mode & 07777, 0600u) << "even with umask 000";
  EXPECT_EQ(pub_st.st_mode & 07777, 0644u);
  const db::SigningKey key = db::SigningKey::load(dir_ / "st1.key");
  const db::PublicKey pub = db::PublicKey::load(dir_ / "st1.pub");
  EXPECT_EQ(key.fingerprint(), pub.fingerprint());
  EXPECT_TRUE(pub.verify("x", key.sign("x")));
  EXPECT_EQ(read_bytes(dir_ / "st1.key").rfind("-----BEGIN PRIVATE KEY-----\n", 0), 0u);
  EXPECT_EQ(read_bytes(dir_ / "st1.pub").rfind("-----BEGIN PUBLIC KEY-----\n", 0), 0u);
  EXPECT_NE(r.out.find("fingerprint  " + pub.fingerprint() + "\n"), std::string::npos) << r.out;
  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(dir_.path())) names.push_back(e.path().filename().string());
  std::sort(names.begin(), names.end());
  EXPECT_EQ(names, (std::vector<std::string>{"st1.key", "st1.pub"})) << "no temporary file left";
  if (have_openssl(dir_.path())) {
    const Result fp = sh("openssl pkey -pubin -in " + (dir_ / "st1.pub").string() + " -outform DER | tail -c 32 | sha256sum",
                         dir_.path());
    EXPECT_EQ(fp.out.substr(0, 64), pub.fingerprint()) << fp.out << fp.err;
    const Result parsed = sh("openssl pkey -in " + (dir_ / "st1.key").string() + " -noout -text", dir_.path());
    EXPECT_NE(parsed.out.find("ED25519 Private-Key"), std::string::npos) << parsed.out << parsed.err;
  }
}

TEST_F(Keygen, NeverOverwritesAKeyAndLeavesNothingHalfWritten) {
  ASSERT_EQ(keygen((dir_ / "st1").string()).exit_code, 0);
  const std::string key = read_bytes(dir_ / "st1.key"), pub = read_bytes(dir_ / "st1.pub");
  const Result again = keygen((dir_ / "st1").string());
  EXPECT_EQ(again.exit_code, 1);
  EXPECT_EQ(lines(again.err), 1) << again.err;
  EXPECT_NE(again.err.find("st1.key exists: keygen never overwrites a key"), std::string::npos) << again.err;
  EXPECT_EQ(read_bytes(dir_ / "st1.key"), key);
  EXPECT_EQ(read_bytes(dir_ / "st1.pub"), pub);
  // Only the public half there: refused, and no private key appears beside it.
  db::test::write_bytes(dir_ / "st2.pub", pub);
  const Result half = keygen((dir_ / "st2").string());
  EXPECT_EQ(half.exit_code, 1);
  EXPECT_NE(half.err.find("st2.pub exists"), std::string::npos) << half.err;
  EXPECT_FALSE(fs::exists(dir_ / "st2.key"));
  // A dangling symbolic link is a name taken too.
  fs::create_symlink(dir_ / "nowhere", dir_ / "st3.key");
  EXPECT_EQ(keygen((dir_ / "st3").string()).exit_code, 1);
  EXPECT_FALSE(fs::exists(dir_ / "nowhere"));
  for (const std::string& bad : {(dir_ / "no" / "such" / "st4").string(), (dir_ / "st5.key").string(), dir_.path().string() + "/"}) {
    const Result r = keygen(bad);
    EXPECT_EQ(r.exit_code, 1) << bad;
    EXPECT_EQ(lines(r.err), 1) << r.err;
  }
  std::size_t files = 0;
  for ([[maybe_unused]] const auto& e : fs::directory_iterator(dir_.path())) ++files;
  EXPECT_EQ(files, 4u) << "st1.key, st1.pub, st2.pub, st3.key (the link)";
}

}  // namespace
}  // namespace compass::rig
