// Judging one stored certificate: what `compass-rig verify` prints for it (docs/certificates.md,
// "verify").
//
// Flow: verify reads each run's certificates and hashes the run's samples once, from a station
// store (RunStore::samples_digests) or from the line-wide store (pg::LineStore::samples_digests);
// check_certificate() then rebuilds the canonical payload from the stored rows (run, calibration,
// certificate) and the digests just computed, compares it byte for byte with the payload stored
// with the certificate and, given trusted keys, checks the signature. It never reads a store
// itself, so both kinds of store are judged by this one function with the same statuses. Several findings can apply at once; the first of this order is the status:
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
// Thread safety: pure.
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

/// The run's own certificate among all of a run's certificates, oldest first: the earliest
/// source-run row (as RunStore::run_certificate picks it).
std::optional<db::CertificateId> own_certificate(const std::vector<db::Certificate>& oldest_first);

/// Judges `certificate` of `run` (as recorded in its station store: ids are the store's):
/// `calibration` is the stored calibration with the certificate's calibration_id (null when there
/// is none), `own` the run's own certificate id (own_certificate), `now` the run's samples hashed
/// now.
CertificateCheck check_certificate(const db::Run& run, const db::Certificate& certificate,
                                   const db::Calibration* calibration, std::optional<db::CertificateId> own,
                                   const db::SamplesDigests& now, const TrustedKeys& trusted);

}  // namespace compass::rig
