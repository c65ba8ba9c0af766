// The canonical binary serialization of raw samples that a certificate's samples_sha256 covers
// (docs/database.md, "Canonical sample serialization"), private to db/: one record per sample,
// written either into a string (RunStore::canonical_samples_text) or straight into a SHA-256
// as the store's rows are stepped (RunStore::samples_sha256), so both give the same bytes.
#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>

#include "compass/db/run_store.hpp"

namespace compass::db::detail {

/// Incremental SHA-256 (OpenSSL EVP).
class Sha256 {
 public:
  Sha256();
  ~Sha256();
  Sha256(const Sha256&) = delete;
  Sha256& operator=(const Sha256&) = delete;
  void update(std::string_view bytes);
  /// Lower-case hex digest; the object cannot be updated afterwards.
  std::string hex_digest();

 private:
  void* ctx_;  // EVP_MD_CTX*, kept out of the header
};

/// The domain line that starts a serialization: "compass-rig samples v1\n" for both phases,
/// "compass-rig calibration samples v1\n" or "compass-rig verification samples v1\n" for one.
std::string_view canonical_domain(std::optional<Phase> phase);

/// Builds the serialization of one scope (both phases, or one) record by record, into a string
/// or into a hash.
class CanonicalSamples {
 public:
  /// One sample with what the record takes from its position.
  struct Row {
    Phase phase = Phase::calibration;
    std::int32_t index = 0;
    std::uint32_t ordinal = 0;  ///< 0, 1, ... within the position, in received order
    std::array<double, 3> truth{};  ///< truth heading, pitch, roll (deg, as stored)
    std::int64_t sequence = 0, device_time_ms = 0, host_monotonic_ns = 0;
    std::array<double, 3> mag_raw_uT{}, accel_raw_mps2{};
    double temperature_degC = 0.0;
    std::optional<double> unit_heading_deg;
  };
  static constexpr std::size_t kRecordBytes = 122;
  /// Appends the 122-byte record of `row` to `out`.
  static void append_record(std::string& out, const Row& row);

  /// Hashes the records (the default); with `text`, appends them to *text instead.
  explicit CanonicalSamples(std::optional<Phase> phase, std::string* text = nullptr);
  void add(const Row& row);
  /// Digest of everything added (hashing mode only).
  std::string sha256_hex();

 private:
  void flush();
  std::string* text_;
  std::string buffer_;  ///< records not yet hashed
  Sha256 sha_;
};

/// The three digests of SamplesDigests from one sequence of rows (both phases, in order).
class CanonicalDigests {
 public:
  CanonicalDigests();
  void add(const CanonicalSamples::Row& row);
  SamplesDigests digests();

 private:
  struct Scope {
    explicit Scope(std::optional<Phase> phase);
    void flush();
    std::string buffer;
    Sha256 sha;
  };
  std::string record_;
  Scope all_, calibration_, verification_;
};

}  // namespace compass::db::detail
