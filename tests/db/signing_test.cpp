// Station keys and signatures (compass/db/signing.hpp), the canonical certificate payload
// (compass/db/certificate_payload.hpp) and the samples digests it names.
#include <algorithm>
#include <cmath>
#include <filesystem>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "compass/db/certificate_payload.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "test_support.hpp"

namespace compass::db {
namespace {

std::string from_hex(std::string_view hex) {
  std::string out;
  for (std::size_t i = 0; i + 1 < hex.size(); i += 2) out.push_back(static_cast<char>(std::stoi(std::string(hex.substr(i, 2)), nullptr, 16)));
  return out;
}

std::string to_hex(std::string_view bytes) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out;
  for (const char c : bytes) {
    out.push_back(kHex[static_cast<unsigned char>(c) >> 4]);
    out.push_back(kHex[static_cast<unsigned char>(c) & 0xf]);
  }
  return out;
}

// RFC 8032, section 7.1, TEST 1 (empty message) and TEST 2 (one byte).
struct Vector {
  const char* secret;
  const char* public_key;
  const char* message;
  const char* signature;
};
constexpr Vector kRfc8032[] = {
    {"9d61b19deffd5a60ba844af492ec2cc44449c5697b326919703bac031cae7f60",
     "d75a980182b10ab7d54bfed3c964073a0ee172f3daa62325af021a68f707511a", "",
     "e5564300c360ac729086e2cc806e828a84877f1eb8e5d974d873e065224901555fb8821590a33bacc61e39701cf9b46bd25bf5f0595bbe24655141438e7a100b"},
    {"4ccd089b28ff96da9db6c346ec114e0f5b8a319f35aba624da8cf6ed4fb8a6fb",
     "3d4017c3e843895a92b70aa74d1b7ebc9c982ccf2ec4968cc0cd55f12af4660c", "72",
     "92a009a9f0d4cab8720e820b5f642540a2b27b5416503f8fb3762223ebdb69da085ac1e43e15996e458f3613d0f11d8c387b2eaeb4302aeeb00d291612bb0c00"},
};

TEST(Ed25519, Rfc8032TestVectorsThroughTheWrapper) {
  for (const Vector& v : kRfc8032) {
    const SigningKey key = SigningKey::from_seed(from_hex(v.secret));
    EXPECT_EQ(to_hex(key.public_key().raw()), v.public_key);
    const std::string message = from_hex(v.message);
    const std::string signature = key.sign(message);
    EXPECT_EQ(to_hex(signature), v.signature);
    const PublicKey pub = PublicKey::from_raw(from_hex(v.public_key));
    EXPECT_TRUE(pub.verify(message, from_hex(v.signature)));
    EXPECT_EQ(pub.fingerprint(), RunStore::sha256_hex(from_hex(v.public_key)));
    EXPECT_EQ(key.fingerprint(), pub.fingerprint());
  }
}

TEST(Ed25519, AnyChangedByteOfMessageOrSignatureAndATruncatedSignatureFail) {
  const SigningKey key = SigningKey::from_seed(from_hex(kRfc8032[0].secret));
  const std::string message = "{\"format\":\"compass-rig certificate v1\",\"verdict\":\"fail\"}";
  const std::string signature = key.sign(message);
  ASSERT_EQ(signature.size(), 64u);
  const PublicKey& pub = key.public_key();
  EXPECT_TRUE(pub.verify(message, signature));
  for (std::size_t k = 0; k < message.size(); ++k) {
    std::string m = message;
    m[k] ^= 0x01;
    EXPECT_FALSE(pub.verify(m, signature)) << k;
  }
  for (std::size_t k = 0; k < signature.size(); ++k) {
    std::string s = signature;
    s[k] ^= 0x40;
    EXPECT_FALSE(pub.verify(message, s)) << k;
  }
  EXPECT_FALSE(pub.verify(message, signature.substr(0, 63)));
  EXPECT_FALSE(pub.verify(message, signature + '\0'));
  EXPECT_FALSE(pub.verify(message, ""));
  EXPECT_FALSE(SigningKey::generate().public_key().verify(message, signature)) << "another key";
}

TEST(Ed25519, PemRoundTripKeepsTheKeyAndItsFingerprint) {
  const SigningKey key = SigningKey::generate();
  const std::string private_pem = key.pem();
  const std::string public_pem = key.public_key().pem();
  EXPECT_EQ(private_pem.rfind("-----BEGIN PRIVATE KEY-----\n", 0), 0u) << private_pem;
  EXPECT_EQ(public_pem.rfind("-----BEGIN PUBLIC KEY-----\n", 0), 0u) << public_pem;
  const SigningKey again = SigningKey::from_pem(private_pem, "key.pem");
  const PublicKey pub = PublicKey::from_pem(public_pem, "key.pub");
  EXPECT_EQ(again.fingerprint(), key.fingerprint());
  EXPECT_EQ(pub.fingerprint(), key.fingerprint());
  EXPECT_EQ(pub.fingerprint().size(), 64u);
  EXPECT_EQ(pub.fingerprint().find_first_not_of("0123456789abcdef"), std::string::npos);
  EXPECT_TRUE(pub.verify("payload", again.sign("payload")));
  EXPECT_NE(SigningKey::generate().fingerprint(), key.fingerprint());
}

constexpr const char* kP256PrivateKey =
    "-----BEGIN PRIVATE KEY-----\n"
    "MIGHAgEAMBMGByqGSM49AgEGCCqGSM49AwEHBG0wawIBAQQgvlKxGHOPb/vfuh8l\n"
    "wrZwKVqdWr/GC+oc6USkoGQFrx+hRANCAASDNSIHcZhnb9CT7cuFqye3isA78Sq0\n"
    "qtmEdOFScahwcrt+/UfZbLwIvzqwsu8JmfdEc6NKLUv+DfPPSwczXm5h\n"
    "-----END PRIVATE KEY-----\n";
constexpr const char* kEncryptedEd25519Key =
    "-----BEGIN ENCRYPTED PRIVATE KEY-----\n"
    "MIGbMFcGCSqGSIb3DQEFDTBKMCkGCSqGSIb3DQEFDDAcBAincj6zQ9e7eAICCAAw\n"
    "DAYIKoZIhvcNAgkFADAdBglghkgBZQMEASoEENrBNubDeHSIh1ZtjoEAITAEQPVs\n"
    "UjOnH4kadLBNW8k1MA/fCt8mxoM9ZAguJ4tRoM7mpaU9XvC+sSrQ1xs61VRmp92n\n"
    "1R3CxoI/rdAmZSRkoLs=\n"
    "-----END ENCRYPTED PRIVATE KEY-----\n";

void expect_key_error(const std::function<void()>& f, const std::string& needle) {
  try {
    f();
    ADD_FAILURE() << "no KeyError; expected one containing '" << needle << "'";
  } catch (const KeyError& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find(needle), std::string::npos) << what;
    EXPECT_EQ(what.find('\n'), std::string::npos) << what;
  }
}

TEST(Ed25519, KeysThatAreNotUsableEd25519KeysAreRefusedInOneLine) {
  expect_key_error([] { SigningKey::from_pem(kP256PrivateKey, "p256.key"); }, "p256.key: a EC private key, not an Ed25519 one");
  expect_key_error([] { SigningKey::from_pem(kEncryptedEd25519Key, "enc.key"); }, "enc.key: not an unencrypted PEM private key");
  expect_key_error([] { SigningKey::from_pem("hello\n", "notes.txt"); }, "notes.txt: not an unencrypted PEM private key");
  const std::string public_pem = SigningKey::generate().public_key().pem();
  expect_key_error([&] { SigningKey::from_pem(public_pem, "st.pub"); }, "st.pub: not an unencrypted PEM private key");
  const std::string private_pem = SigningKey::generate().pem();
  expect_key_error([&] { PublicKey::from_pem(private_pem, "st.key"); }, "st.key: not a PEM public key");
  expect_key_error([] { SigningKey::from_seed(std::string(31, 'x')); }, "32 bytes, not 31");
  expect_key_error([] { PublicKey::from_raw(std::string(33, 'x')); }, "32 bytes, not 33");

  test::TempDir dir;
  expect_key_error([&] { SigningKey::load(dir / "missing.key"); }, (dir / "missing.key").string() + ": cannot read the key file");
  expect_key_error([&] { PublicKey::load(dir.path()); }, "is a directory");
  test::write_bytes(dir / "big.key", std::string(100 * 1024, 'A'));
  expect_key_error([&] { SigningKey::load(dir / "big.key"); }, "too large for a key file");
  test::write_bytes(dir / "ok.key", private_pem);
  EXPECT_EQ(SigningKey::load(dir / "ok.key").pem(), private_pem);
}

TEST(Base64, Rfc4648VectorsAndStrictDecoding) {
  const std::vector<std::pair<std::string, std::string>> vectors = {
      {"", ""}, {"f", "Zg=="}, {"fo", "Zm8="}, {"foo", "Zm9v"}, {"foob", "Zm9vYg=="}, {"fooba", "Zm9vYmE="}, {"foobar", "Zm9vYmFy"}};
  for (const auto& [plain, encoded] : vectors) {
    EXPECT_EQ(base64_encode(plain), encoded);
    EXPECT_EQ(base64_decode(encoded), plain);
  }
  const std::string all = [] {
    std::string s;
    for (int c = 0; c < 256; ++c) s.push_back(static_cast<char>(c));
    return s;
  }();
  EXPECT_EQ(base64_decode(base64_encode(all)), all);
  for (const char* bad : {"Zg=", "Z===", "Zh==", "Zm9=", "Zm9v\n", "Zm 9v", "=Zm9", "Zg==Zg==", "Zm9v!A=="})
    EXPECT_FALSE(base64_decode(bad).has_value()) << bad;
}

/// Fixed records: the example of docs/certificates.md.
struct ExampleRecords {
  Run run;
  Calibration calibration;
  Certificate certificate;
  PayloadRecords records;
  ExampleRecords() {
    run.id = 7;
    run.unit_serial = "SN1234";
    run.station_id = "line1-st1";
    run.started_utc_ms = 1765000000000;
    run.software_version = "0.1.0";
    run.git_revision = "1a2b3c4d5e6f";
    run.config_sha256 = std::string(64, 'c');
    run.north_offset_deg = 12.5;
    calibration.id = 7;
    calibration.method = "cia";
    calibration.mag_matrix = {1.0125, -0.002, 0.0015, 0.0, 0.9875, -0.004, 0.001, 0.003, 1.01};
    calibration.mag_offset_uT = {12.25, -3.5, 0.75};
    calibration.accel_matrix = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    calibration.accel_offset_mps2 = {0.01, -0.02, -0.0};
    certificate.verdict = Verdict::pass;
    certificate.limit_deg = 0.5;
    certificate.peak_error_deg = 0.1875;
    certificate.rms_error_deg = 0.09375;
    certificate.mean_error_deg = -0.015625;
    certificate.created_utc_ms = 1765000123456;
    certificate.source = Source::run;
    records.unit_serial = "SN1234";
    records.unit_model = "CMPS-3";
    records.unit_firmware = "2.0.1";
    records.run = &run;
    records.calibration = &calibration;
    records.certificate = &certificate;
    records.samples = {std::string(64, 'a'), std::string(64, '1'), std::string(64, '2')};
  }
};

TEST(CertificatePayload, TheDocumentedExampleIsExactlyWhatIsSigned) {
  const ExampleRecords e;
  const std::string a64(64, 'a'), c64(64, 'c'), one64(64, '1'), two64(64, '2');
  const std::string expected =
      "{\"calibration\":{\"accel\":{\"matrix\":[[1,0,0],[0,1,0],[0,0,1]],\"offset\":[0.01,-0.02,0]},\"id\":7,"
      "\"mag\":{\"matrix\":[[1.0125,-0.002,0.0015],[0,0.98750000000000004,-0.0040000000000000001],"
      "[0.001,0.0030000000000000001,1.01]],\"offset\":[12.25,-3.5,0.75]},\"method\":\"cia\"},"
      "\"certificate\":{\"issued_utc_ms\":1765000123456,\"limit_deg\":0.5,\"mean_error_deg\":-0.015625,"
      "\"peak_error_deg\":0.1875,\"rms_error_deg\":0.09375,\"source\":\"run\",\"verdict\":\"pass\"},"
      "\"format\":\"compass-rig certificate v1\","
      "\"run\":{\"config_sha256\":\"" + c64 + "\",\"git_revision\":\"1a2b3c4d5e6f\",\"id\":7,\"north_offset_deg\":12.5,"
      "\"software_version\":\"0.1.0\",\"started_utc_ms\":1765000000000,\"station\":\"line1-st1\"},"
      "\"samples\":{\"calibration_sha256\":\"" + one64 + "\",\"sha256\":\"" + a64 + "\",\"verification_sha256\":\"" + two64 + "\"},"
      "\"unit\":{\"firmware\":\"2.0.1\",\"model\":\"CMPS-3\",\"serial\":\"SN1234\"}}";
  EXPECT_EQ(certificate_payload(e.records), expected);
}

TEST(CertificatePayload, AGuardBandAndTheGradeAppearOnlyInACertificateJudgedWithOne) {
  ExampleRecords e;
  const std::string without = certificate_payload(e.records);
  EXPECT_EQ(without.find("guard_band"), std::string::npos);
  e.certificate.guard_band_deg = 0.25;
  e.certificate.marginal = false;
  const std::string passed = certificate_payload(e.records);
  EXPECT_NE(passed.find("\"certificate\":{\"grade\":\"pass\",\"guard_band_deg\":0.25,\"issued_utc_ms\":1765000123456,"),
            std::string::npos)
      << passed;
  e.certificate.marginal = true;  // peak 0.1875 > 0.5 - 0.375
  e.certificate.guard_band_deg = 0.375;
  const std::string marginal = certificate_payload(e.records);
  EXPECT_NE(marginal.find("\"grade\":\"marginal\",\"guard_band_deg\":0.375,"), std::string::npos) << marginal;
  EXPECT_NE(marginal.find("\"verdict\":\"pass\""), std::string::npos);  // a marginal unit passes
  e.certificate.verdict = Verdict::fail;
  EXPECT_NE(certificate_payload(e.records).find("\"grade\":\"fail\""), std::string::npos);
}

TEST(CertificatePayload, LimitsBeyondThePeakAppearOnlyInACertificateJudgedOnThemAndEarlierOnesRebuildByteForByte) {
  ExampleRecords e;
  const std::string documented = certificate_payload(e.records);
  // The detail document of an earlier certificate: everything but limits. Its payload is the
  // documented one, byte for byte, so its stored signature still verifies.
  e.certificate.detail_json =
      R"j({"reason":"peak heading error 0.188 deg within limit 0.500 deg","positions":18,"samples":54,)j"
      R"j("excluded_samples":0,"sample_peak_abs_deg":0.4,"sample_rms_deg":0.1,"north_offset_deg":12.5,)j"
      R"j("unit_heading":{"positions":18,"samples":54,"missing":0,"peak_abs_deg":0.2,"rms_deg":0.1}})j";
  EXPECT_EQ(certificate_payload(e.records), documented);
  EXPECT_TRUE(limit_outcomes(e.certificate).empty());

  e.certificate.detail_json =
      R"j({"reason":"x","limits":[{"key":"max_rms_error_deg","name":"RMS heading error (per-position means)",)j"
      R"j("unit":"deg","limit":0.25,"value":0.09375,"pass":true},{"key":"max_dip_spread_deg","name":"dip angle spread (sd)",)j"
      R"j("unit":"deg","limit":1.0,"value":null,"pass":false}]})j";
  const auto outcomes = limit_outcomes(e.certificate);
  ASSERT_EQ(outcomes.size(), 2u);
  EXPECT_EQ(outcomes[0].key, "max_rms_error_deg");
  EXPECT_EQ(outcomes[0].unit, "deg");
  EXPECT_EQ(outcomes[0].value, 0.09375);
  EXPECT_TRUE(outcomes[0].pass);
  EXPECT_FALSE(outcomes[1].value.has_value());
  EXPECT_FALSE(outcomes[1].pass);
  const std::string judged = certificate_payload(e.records);
  EXPECT_NE(judged.find("\"limit_deg\":0.5,\"limits\":[{\"key\":\"max_rms_error_deg\",\"limit\":0.25,\"pass\":true,"
                        "\"value\":0.09375},{\"key\":\"max_dip_spread_deg\",\"limit\":1,\"pass\":false}],"
                        "\"mean_error_deg\":"),
            std::string::npos)
      << judged;
  // A changed outcome changes the bytes (so a signature over the other no longer holds).
  const std::string flipped = std::string(e.certificate.detail_json).replace(e.certificate.detail_json.find("true"), 4, "false");
  e.certificate.detail_json = flipped;
  EXPECT_NE(certificate_payload(e.records), judged);
}

/// Whether every object of `j` (parsed in document order) has its keys in ascending byte order.
bool keys_sorted(const nlohmann::ordered_json& j) {
  if (j.is_object()) {
    std::string previous;
    bool first = true;
    for (const auto& [key, value] : j.items()) {
      if (!first && !(previous < key)) return false;
      previous = key;
      first = false;
      if (!keys_sorted(value)) return false;
    }
  }
  if (j.is_array())
    for (const auto& v : j)
      if (!keys_sorted(v)) return false;
  return true;
}

TEST(CertificatePayload, NumbersReadBackExactlyAndKeysAreSortedAtEveryLevel) {
  ExampleRecords e;
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(-1e3, 1e3);
  for (int trial = 0; trial < 200; ++trial) {
    for (double& v : e.calibration.mag_matrix) v = u(rng) * std::pow(10.0, static_cast<int>(rng() % 30) - 20);
    e.certificate.peak_error_deg = std::abs(u(rng)) * 1e-9;
    const std::string text = certificate_payload(e.records);
    EXPECT_EQ(text.find_first_of("\n\t\r"), std::string::npos);
    EXPECT_EQ(std::count(text.begin(), text.end(), ' '), 2) << "spaces only inside \"compass-rig certificate v1\"";
    const auto j = nlohmann::json::parse(text);
    for (int k = 0; k < 9; ++k)
      EXPECT_EQ(j["calibration"]["mag"]["matrix"][k / 3][k % 3].get<double>(), e.calibration.mag_matrix[static_cast<std::size_t>(k)]);
    EXPECT_EQ(j["certificate"]["peak_error_deg"].get<double>(), e.certificate.peak_error_deg);
    EXPECT_TRUE(keys_sorted(nlohmann::ordered_json::parse(text))) << text;
  }
  EXPECT_EQ(canonical_json_number(-0.0), "0");
  EXPECT_EQ(canonical_json_number(1e-7), "9.9999999999999995e-08");
  EXPECT_EQ(canonical_json_number(1e21), "1e+21");
  EXPECT_EQ(canonical_json_number(100.0), "100");
}

TEST(CertificatePayload, StringsAreEscapedCanonicallyAndInvalidUtf8BecomesReplacementCharacters) {
  EXPECT_EQ(canonical_json_string("a\"b\\c"), "\"a\\\"b\\\\c\"");
  EXPECT_EQ(canonical_json_string("\b\f\n\r\t\x01\x1f\x7f"), "\"\\b\\f\\n\\r\\t\\u0001\\u001f\x7f\"");
  EXPECT_EQ(canonical_json_string("gr\xc3\xbc\xc3\x9f / \xe2\x82\xac"), "\"gr\xc3\xbc\xc3\x9f / \xe2\x82\xac\"");
  EXPECT_EQ(canonical_json_string("SN\xff\xc0\x80-1"), "\"SN\xef\xbf\xbd\xef\xbf\xbd\xef\xbf\xbd-1\"");
  EXPECT_EQ(canonical_json_string("\xed\xa0\x80"), "\"\xef\xbf\xbd\xef\xbf\xbd\xef\xbf\xbd\"");  // a surrogate
  ExampleRecords e;
  e.records.unit_model = "CMPS\x1b[2J\xfe";
  const auto j = nlohmann::json::parse(certificate_payload(e.records));
  EXPECT_EQ(j["unit"]["model"], "CMPS\x1b[2J\xef\xbf\xbd");
}

TEST(CertificatePayload, EveryStatedFieldChangesTheBytes) {
  const ExampleRecords base;
  const std::string original = certificate_payload(base.records);
  const std::vector<std::function<void(ExampleRecords&)>> changes = {
      [](ExampleRecords& e) { e.records.unit_serial = "SN1235"; },
      [](ExampleRecords& e) { e.records.unit_model = "CMPS-4"; },
      [](ExampleRecords& e) { e.records.unit_firmware = "2.0.2"; },
      [](ExampleRecords& e) { e.run.id = 8; },
      [](ExampleRecords& e) { e.run.station_id = "line1-st2"; },
      [](ExampleRecords& e) { e.run.started_utc_ms += 1; },
      [](ExampleRecords& e) { e.run.software_version = "0.1.1"; },
      [](ExampleRecords& e) { e.run.git_revision = "1a2b3c4d5e6f+dirty"; },
      [](ExampleRecords& e) { e.run.config_sha256[0] = 'd'; },
      [](ExampleRecords& e) { e.run.north_offset_deg = 12.500000000000002; },
      [](ExampleRecords& e) { e.calibration.id = 8; },
      [](ExampleRecords& e) { e.calibration.method = "ellipsoid"; },
      [](ExampleRecords& e) { e.calibration.mag_matrix[4] = std::nextafter(e.calibration.mag_matrix[4], 2.0); },
      [](ExampleRecords& e) { e.calibration.mag_offset_uT[2] = 0.7500001; },
      [](ExampleRecords& e) { e.calibration.accel_matrix[8] = 1.0001; },
      [](ExampleRecords& e) { e.calibration.accel_offset_mps2[0] = 0.02; },
      [](ExampleRecords& e) { e.certificate.verdict = Verdict::fail; },
      [](ExampleRecords& e) { e.certificate.source = Source::replay; },
      [](ExampleRecords& e) { e.certificate.limit_deg = 1.0; },
      [](ExampleRecords& e) { e.certificate.peak_error_deg = 0.19; },
      [](ExampleRecords& e) { e.certificate.rms_error_deg = 0.1; },
      [](ExampleRecords& e) { e.certificate.mean_error_deg = 0.015625; },
      [](ExampleRecords& e) { e.certificate.created_utc_ms += 1; },
      [](ExampleRecords& e) { e.records.samples.all[63] = 'b'; },
      [](ExampleRecords& e) { e.records.samples.calibration[0] = '3'; },
      [](ExampleRecords& e) { e.records.samples.verification[10] = '3'; },
  };
  for (std::size_t k = 0; k < changes.size(); ++k) {
    ExampleRecords e;
    changes[k](e);
    EXPECT_NE(certificate_payload(e.records), original) << "change " << k;
  }
}

TEST(SamplesDigests, OnePassGivesTheThreeDocumentedDigestsFromTheStoreAndFromMemory) {
  RunStore store = RunStore::open_memory();
  const RunId run = test::begin_test_run(store);
  for (int i = 0; i < 4; ++i) store.record_position(run, test::expected_position(Phase::calibration, i, 7));
  for (int i = 0; i < 3; ++i) store.record_position(run, test::expected_position(Phase::verification, i, 5));
  const SamplesDigests d = store.samples_digests(run);
  EXPECT_EQ(d.all, store.samples_sha256(run));
  EXPECT_EQ(d.calibration, store.samples_sha256(run, Phase::calibration));
  EXPECT_EQ(d.verification, store.samples_sha256(run, Phase::verification));
  EXPECT_NE(d.calibration, d.verification);
  const auto positions = store.positions(run);
  EXPECT_EQ(RunStore::samples_digests(positions), d);
  EXPECT_EQ(d.calibration, RunStore::sha256_hex(RunStore::canonical_samples_text(positions, Phase::calibration)));
  // A run without samples still has three distinct digests (of the domain lines alone).
  const RunId empty = test::begin_test_run(store, "U-0002");
  const SamplesDigests e = store.samples_digests(empty);
  EXPECT_EQ(e.all, RunStore::sha256_hex("compass-rig samples v1\n"));
  EXPECT_EQ(e.calibration, RunStore::sha256_hex("compass-rig calibration samples v1\n"));
  EXPECT_EQ(e.verification, RunStore::sha256_hex("compass-rig verification samples v1\n"));
  EXPECT_THROW(store.samples_digests(999), DbError);
}

}  // namespace
}  // namespace compass::db
