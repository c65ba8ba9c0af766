// The canonical payload of a certificate: the exact bytes a station signs, built from the store's
// records (docs/certificates.md, "The payload").
//
// Flow: the station (and a signing replay) builds the payload from the rows it is about to
// store, signs it and stores the bytes verbatim with the certificate; `verify` builds it again
// from the stored rows and the samples hashed again, and compares byte for byte, so a changed
// row shows even when the payload column was left alone.
//
// Format: JSON in one canonical form (after RFC 8785): no whitespace, object members sorted by
// key (byte order), strings UTF-8 with only `"`, `\` and control characters escaped (\b \f \n \r
// \t, else \u00xx) and any byte that is not UTF-8 written as U+FFFD; integers (ids, UTC
// milliseconds) in plain decimal; every real number as C's printf("%.17g") writes it (17
// significant digits: reads back as the identical double), -0 written as 0. Reals are never
// NaN or infinite (the store refuses them).
//
// Thread safety: pure functions.
#pragma once

#include <string>
#include <string_view>

#include "compass/db/run_store.hpp"

namespace compass::db {

/// The "format" member of every payload: which statement this is, so that a signature over one
/// kind of document can never stand for another.
inline constexpr std::string_view kCertificatePayloadFormat = "compass-rig certificate v1";

/// What a certificate states, as the store holds it. `unit_model` and `unit_firmware` are what
/// the unit reported during the run (the units table keeps only the latest seen).
struct PayloadRecords {
  std::string unit_serial;
  std::string unit_model;
  std::string unit_firmware;
  const Run* run = nullptr;                  ///< id, station, start time, software, config hash, north offset
  const Calibration* calibration = nullptr;  ///< the coefficients the certificate rests on
  const Certificate* certificate = nullptr;  ///< verdict, limit, errors, source, issued time
  SamplesDigests samples;                    ///< SHA-256 of the run's raw samples: both phases and each
};

/// The canonical payload of `records` (all pointers set).
std::string certificate_payload(const PayloadRecords& records);

/// `text` as a canonical JSON string literal (quotes included), as the payload writes strings.
std::string canonical_json_string(std::string_view text);
/// `value` as the payload writes a real number (%.17g, -0 as 0).
std::string canonical_json_number(double value);

}  // namespace compass::db
