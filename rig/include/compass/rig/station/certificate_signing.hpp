// Signing a certificate: the station's key, and the payload, signature and fingerprint a
// certificate is stored with (docs/certificates.md).
//
// Flow: run_station() loads `[station] signing_key` with load_station_key() before the store or
// any device is touched (a key that is configured but cannot be used refuses the run); the
// engine hands it to sign_certificate() for the run's certificate, and `replay --signing-key`
// for the replayed ones. Without a key a certificate is stored unsigned (no payload, signature
// or fingerprint), and is shown as unsigned wherever it appears.
//
// Thread safety: pure functions over immutable keys.
#pragma once

#include <memory>
#include <string>

#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// A loaded station key; null: none configured, certificates are unsigned.
using StationKey = std::shared_ptr<const db::SigningKey>;

/// Loads config.signing_key (null when none is configured). Throws std::runtime_error, one line
/// naming the configuration and the key file, when the file cannot be read or holds no
/// unencrypted Ed25519 private key.
StationKey load_station_key(const StationConfig& config);

/// Completes `certificate`, about to be stored for `run` on `calibration`: its issued time (now,
/// if 0) and, with `key`, its canonical payload (certificate_payload.hpp), the payload's
/// Ed25519 signature and the key's fingerprint. `samples` are the digests of the run's samples
/// (its samples_sha256 becomes samples.all); `unit_model` and `unit_firmware` are what the unit
/// reported.
void sign_certificate(db::Certificate& certificate, const db::Run& run, const db::Calibration& calibration,
                      const std::string& unit_model, const std::string& unit_firmware,
                      const db::SamplesDigests& samples, const db::SigningKey* key);

}  // namespace compass::rig
