// `compass-rig verify --db FILE [--unit SERIAL]`: checks every stored certificate against the
// raw samples it rests on. For each certificate the SHA-256 of its run's samples is computed
// again (db/ owns the canonical serialization, docs/database.md) and compared with the hash
// recorded when the certificate was issued; SQLite's own integrity check runs first. The store
// is opened read-only and never modified.
#include <iostream>
#include <memory>
#include <string>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig::cli {

namespace {

struct VerifyOptions {
  std::string db_path;
  std::string unit_serial;
};

/// Exit code when at least one certificate no longer matches its samples (or the file is damaged).
constexpr int kExitMismatch = 3;

int verify_store(const VerifyOptions& options) {
  const db::RunStore store = db::RunStore::open_read_only(options.db_path);

  const std::string integrity = store.integrity_check();
  if (integrity != "ok") {
    std::cout << fmt::format("{}: integrity check failed: {}\n", options.db_path, integrity);
    return kExitMismatch;
  }

  std::size_t checked = 0;
  std::size_t mismatched = 0;
  for (const db::Run& run : store.runs(options.unit_serial)) {
    const auto certificates = store.certificates(run.id);
    if (certificates.empty()) continue;
    const std::string actual = store.samples_sha256(run.id);
    for (const db::Certificate& certificate : certificates) {
      ++checked;
      const bool ok = certificate.samples_sha256 == actual;
      if (!ok) ++mismatched;
      std::cout << fmt::format("{}  unit {}  run {}  certificate {} ({}, {})  sha256 {}\n", ok ? "OK      " : "MISMATCH",
                               terminal_safe(run.unit_serial), run.id, certificate.id, db::to_string(certificate.verdict),
                               db::to_string(certificate.source),
                               ok ? actual.substr(0, 16) + "..."
                                  : "recorded " + certificate.samples_sha256.substr(0, 16) + "... now " +
                                        actual.substr(0, 16) + "...");
    }
  }
  if (checked == 0 && !options.unit_serial.empty() && !store.unit(options.unit_serial)) {
    throw UsageError(fmt::format("{}: no unit '{}' in this store", options.db_path, options.unit_serial));
  }
  std::cout << fmt::format("{} certificate(s) checked, {} mismatch(es)\n", checked, mismatched);
  return mismatched == 0 ? 0 : kExitMismatch;
}

}  // namespace

void add_verify_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<VerifyOptions>();
  auto* sub = app.add_subcommand("verify", "Check every stored certificate against the SHA-256 of its raw samples");
  sub->add_option("--db", options->db_path, "run store (SQLite file)")->required();
  sub->add_option("--unit", options->unit_serial, "only this unit's certificates");
  sub->footer("Exit codes: 0 every certificate matches, 3 a mismatch or a damaged file, 1 bad input.");
  sub->callback([options, &exit_code] {
    exit_code = verify_store(*options);
    finish_stdout();
  });
}

}  // namespace compass::rig::cli
