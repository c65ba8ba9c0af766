// `compass-rig verify --db FILE [--trust KEY.pub ...] [--unit SERIAL]`: checks every stored
// certificate against the raw samples it rests on, the rows it states and, given trusted station
// keys, its Ed25519 signature (docs/certificates.md). SQLite's integrity check runs first; then
// each run's samples are hashed once (the three digests of docs/database.md) and each of its
// certificates is judged by check_certificate() (certificate_check.hpp), one line each, then a
// count. The store is opened read-only and never modified.
#include <iostream>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include <fmt/format.h>

#include "certificate_check.hpp"
#include "cli/commands.hpp"
#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"

namespace compass::rig::cli {

namespace {

struct VerifyOptions {
  std::string db_path;
  std::string unit_serial;
  std::vector<std::string> trust;
};

/// Exit code when a certificate is not OK (or the file is damaged).
constexpr int kExitMismatch = 3;

TrustedKeys load_trusted(const std::vector<std::string>& files) {
  TrustedKeys trusted;
  for (const std::string& f : files) {
    try {
      trusted.keys.push_back(db::PublicKey::load(f));
    } catch (const db::KeyError& e) {
      throw UsageError(fmt::format("--trust {}", e.what()));
    }
  }
  return trusted;
}

int verify_store(const VerifyOptions& options) {
  const TrustedKeys trusted = load_trusted(options.trust);
  const db::RunStore store = db::RunStore::open_read_only(options.db_path);

  const std::string integrity = store.integrity_check();
  if (integrity != "ok") {
    std::cout << fmt::format("{}: integrity check failed: {}\n", options.db_path, integrity);
    return kExitMismatch;
  }

  std::size_t checked = 0;
  std::size_t failed = 0;
  std::map<CertificateStatus, std::size_t> counts;
  for (const db::Run& run : store.runs(options.unit_serial)) {
    const auto certificates = store.certificates(run.id);
    if (certificates.empty()) continue;
    const db::SamplesDigests now = store.samples_digests(run.id);
    std::optional<db::CertificateId> own;
    if (const auto c = store.run_certificate(run.id)) own = c->id;
    for (const db::Certificate& certificate : certificates) {
      ++checked;
      const CertificateCheck check = check_certificate(store, run, certificate, own, now, trusted);
      ++counts[check.status];
      // Unsigned certificates fail only where signatures are asked for.
      if (check.status != CertificateStatus::ok && (check.status != CertificateStatus::unsigned_ || trusted.given()))
        ++failed;
      const std::string signer = certificate.signature
                                     ? "key " + certificate.key_fingerprint.value_or("?").substr(0, 16)
                                     : std::string("unsigned");
      std::cout << terminal_safe(fmt::format("{:<17}  unit {}  run {}  certificate {} ({}, {})  {}{}",
                                             to_string(check.status), run.unit_serial, run.id, certificate.id,
                                             db::to_string(certificate.verdict), db::to_string(certificate.source),
                                             signer, check.detail.empty() ? "" : ": " + check.detail))
                << '\n';
    }
  }
  if (checked == 0 && !options.unit_serial.empty() && !store.unit(options.unit_serial)) {
    throw UsageError(fmt::format("{}: no unit '{}' in this store", options.db_path, options.unit_serial));
  }
  std::string tally;
  for (const auto& [status, n] : counts) tally += fmt::format("{}{} {}", tally.empty() ? "" : ", ", n, to_string(status));
  std::cout << fmt::format("{} certificate(s) checked{}{}; {}\n", checked, tally.empty() ? "" : ": ", tally,
                           trusted.given() ? fmt::format("signatures checked against {} trusted key(s)", trusted.keys.size())
                                           : std::string("signatures not checked (no --trust): rows, payloads and "
                                                         "samples only"));
  return failed == 0 ? 0 : kExitMismatch;
}

}  // namespace

void add_verify_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<VerifyOptions>();
  auto* sub = app.add_subcommand(
      "verify", "Check every stored certificate: its samples' SHA-256, its rows against its payload, its signature");
  sub->add_option("--db", options->db_path, "run store (SQLite file)")->required();
  sub->add_option("--trust", options->trust, "trusted station public key(s) (PEM, compass-rig keygen's NAME.pub)");
  sub->add_option("--unit", options->unit_serial, "only this unit's certificates");
  sub->footer(
      "One line per certificate: OK, UNSIGNED, UNTRUSTED KEY, SIGNATURE INVALID, SAMPLES CHANGED or DUPLICATE.\n"
      "Exit codes: 0 every certificate OK (without --trust, UNSIGNED ones too), 3 otherwise or a damaged file, "
      "1 bad input.");
  sub->callback([options, &exit_code] {
    exit_code = verify_store(*options);
    finish_stdout();
  });
}

}  // namespace compass::rig::cli
