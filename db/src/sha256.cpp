// SHA-256 (OpenSSL EVP) and the canonical binary serialization of a run's raw samples that a
// certificate's samples_sha256 covers (docs/database.md, "Canonical sample serialization").
#include <openssl/evp.h>

#include <bit>
#include <cmath>
#include <cstring>
#include <string>

#include "compass/db/run_store.hpp"

namespace compass::db {

namespace {

static_assert(std::endian::native == std::endian::little || std::endian::native == std::endian::big);

template <typename T>
void put_le(std::string& out, T value) {
  unsigned char bytes[sizeof(T)];
  std::memcpy(bytes, &value, sizeof(T));
  if constexpr (std::endian::native == std::endian::big) {
    for (std::size_t i = 0; i < sizeof(T) / 2; ++i) std::swap(bytes[i], bytes[sizeof(T) - 1 - i]);
  }
  out.append(reinterpret_cast<const char*>(bytes), sizeof(T));
}

void put_f64(std::string& out, double v) {
  // +0.0 and -0.0 are one value here: SQLite may store an integral REAL as an integer.
  put_le<double>(out, v == 0.0 ? 0.0 : v);
}

constexpr char kDomain[] = "compass-rig samples v1\n";

}  // namespace

std::string RunStore::canonical_samples_text(const std::vector<Position>& positions) {
  std::size_t n = 0;
  for (const auto& p : positions) n += p.samples.size();
  std::string out;
  out.reserve(sizeof(kDomain) + n * 122);
  out.append(kDomain, sizeof(kDomain) - 1);
  for (const auto& p : positions) {
    std::uint32_t ordinal = 0;
    for (const auto& s : p.samples) {
      put_le<std::uint8_t>(out, p.phase == Phase::calibration ? 0 : 1);
      put_le<std::int32_t>(out, p.index);
      put_le<std::uint32_t>(out, ordinal++);
      put_f64(out, p.truth_heading_deg);
      put_f64(out, p.truth_pitch_deg);
      put_f64(out, p.truth_roll_deg);
      put_le<std::int64_t>(out, s.sequence);
      put_le<std::int64_t>(out, s.device_time_ms);
      put_le<std::int64_t>(out, s.host_monotonic_ns);
      for (double v : s.mag_raw_uT) put_f64(out, v);
      for (double v : s.accel_raw_mps2) put_f64(out, v);
      put_f64(out, s.temperature_degC);
      put_le<std::uint8_t>(out, s.unit_heading_deg ? 1 : 0);
      put_f64(out, s.unit_heading_deg.value_or(0.0));
    }
  }
  return out;
}

std::string RunStore::sha256_hex(std::string_view bytes) {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int length = 0;
  if (EVP_Digest(bytes.data(), bytes.size(), digest, &length, EVP_sha256(), nullptr) != 1)
    throw DbError(DbErrorKind::invalid_argument, "SHA-256 computation failed (OpenSSL)");
  static constexpr char kHex[] = "0123456789abcdef";
  std::string hex;
  hex.reserve(2 * length);
  for (unsigned int i = 0; i < length; ++i) {
    hex.push_back(kHex[digest[i] >> 4]);
    hex.push_back(kHex[digest[i] & 0xf]);
  }
  return hex;
}

}  // namespace compass::db
