// Judging one stored certificate: what `compass-rig verify` prints for it (docs/certificates.md,
// "verify").
//
// Flow: verify reads each run's certificates and hashes the run's samples once
// (RunStore::samples_digests); check_certificate() then rebuilds the canonical payload from the
// stored rows (run, calibration, certificate) and the digests just computed, compares it byte
// for byte with the payload stored with the certificate and, given trusted keys, checks the
// signature. Several findings can apply at once; the first of this order is the status:
//
//   DUPLICATE          a second certificate of its own (source run) for a run: not the run's
//   SAMPLES CHANGED    the samples hash differs from the one the row or its signed payload records
//   UNSIGNED           no signature
//   UNTRUSTED KEY      (with trusted keys) signed by a key that is not among them
//   SIGNATURE INVALID  the signature is malformed or does not verify, or the rows no longer say
//                      what the payload says (a changed verdict, coefficient, limit, ...)
//   OK                 none of these (without trusted keys: the rows, payload and samples agree,
//                      but who signed is not checked)
//
// Thread safety: pure, given a store that may be read from this thread.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"

namespace compass::rig {

enum class CertificateStatus { ok, unsigned_, untrusted_key, signature_invalid, samples_changed, duplicate };

/// "OK", "UNSIGNED", "UNTRUSTED KEY", "SIGNATURE INVALID", "SAMPLES CHANGED", "DUPLICATE".
const char* to_string(CertificateStatus status) noexcept;

struct CertificateCheck {
  CertificateStatus status = CertificateStatus::ok;
  std::string detail;  ///< one line saying why (empty for OK)
};

/// The public keys a certificate may be signed by (verify --trust); none given: signatures are
/// not checked.
struct TrustedKeys {
  std::vector<db::PublicKey> keys;
  bool given() const noexcept { return !keys.empty(); }
  const db::PublicKey* find(const std::string& fingerprint) const;
};

/// Judges `certificate` of `run`: `own` is the run's own certificate id (the earliest source-run
/// row, RunStore::run_certificate), `now` the run's samples hashed now.
CertificateCheck check_certificate(const db::RunStore& store, const db::Run& run, const db::Certificate& certificate,
                                   std::optional<db::CertificateId> own, const db::SamplesDigests& now,
                                   const TrustedKeys& trusted);

}  // namespace compass::rig
