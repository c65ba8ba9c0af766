// SHA-256 (OpenSSL EVP) and the canonical binary serialization of a run's raw samples that a
// certificate's samples_sha256 covers (docs/database.md, "Canonical sample serialization").
#include <openssl/evp.h>

#include <bit>
#include <cmath>
#include <cstring>
#include <string>

#include "canonical_samples.hpp"
#include "compass/db/run_store.hpp"

namespace compass::db {

namespace detail {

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

std::string hex(const unsigned char* digest, unsigned int length) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out;
  out.reserve(2 * length);
  for (unsigned int i = 0; i < length; ++i) {
    out.push_back(kHex[digest[i] >> 4]);
    out.push_back(kHex[digest[i] & 0xf]);
  }
  return out;
}

constexpr std::size_t kHashChunk = 1 << 16;  // records are hashed in chunks of this size

}  // namespace

Sha256::Sha256() : ctx_(EVP_MD_CTX_new()) {
  if (ctx_ == nullptr || EVP_DigestInit_ex(static_cast<EVP_MD_CTX*>(ctx_), EVP_sha256(), nullptr) != 1)
    throw DbError(DbErrorKind::invalid_argument, "SHA-256 computation failed (OpenSSL)");
}

Sha256::~Sha256() { EVP_MD_CTX_free(static_cast<EVP_MD_CTX*>(ctx_)); }

void Sha256::update(std::string_view bytes) {
  if (EVP_DigestUpdate(static_cast<EVP_MD_CTX*>(ctx_), bytes.data(), bytes.size()) != 1)
    throw DbError(DbErrorKind::invalid_argument, "SHA-256 computation failed (OpenSSL)");
}

std::string Sha256::hex_digest() {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int length = 0;
  if (EVP_DigestFinal_ex(static_cast<EVP_MD_CTX*>(ctx_), digest, &length) != 1)
    throw DbError(DbErrorKind::invalid_argument, "SHA-256 computation failed (OpenSSL)");
  return hex(digest, length);
}

std::string_view canonical_domain(std::optional<Phase> phase) {
  if (!phase) return "compass-rig samples v1\n";
  return *phase == Phase::calibration ? "compass-rig calibration samples v1\n" : "compass-rig verification samples v1\n";
}

CanonicalSamples::CanonicalSamples(std::optional<Phase> phase, std::string* text) : text_(text) {
  if (text_ == nullptr) buffer_.reserve(kHashChunk + kRecordBytes);
  (text_ ? *text_ : buffer_).append(canonical_domain(phase));
}

void CanonicalSamples::add(const Row& r) {
  std::string& out = text_ ? *text_ : buffer_;
  put_le<std::uint8_t>(out, r.phase == Phase::calibration ? 0 : 1);
  put_le<std::int32_t>(out, r.index);
  put_le<std::uint32_t>(out, r.ordinal);
  for (double v : r.truth) put_f64(out, v);
  put_le<std::int64_t>(out, r.sequence);
  put_le<std::int64_t>(out, r.device_time_ms);
  put_le<std::int64_t>(out, r.host_monotonic_ns);
  for (double v : r.mag_raw_uT) put_f64(out, v);
  for (double v : r.accel_raw_mps2) put_f64(out, v);
  put_f64(out, r.temperature_degC);
  put_le<std::uint8_t>(out, r.unit_heading_deg ? 1 : 0);
  put_f64(out, r.unit_heading_deg.value_or(0.0));
  if (!text_ && buffer_.size() >= kHashChunk) flush();
}

void CanonicalSamples::flush() {
  sha_.update(buffer_);
  buffer_.clear();
}

std::string CanonicalSamples::sha256_hex() {
  flush();
  return sha_.hex_digest();
}

}  // namespace detail

std::string RunStore::canonical_samples_text(const std::vector<Position>& positions, std::optional<Phase> phase) {
  std::size_t n = 0;
  for (const auto& p : positions)
    if (!phase || p.phase == *phase) n += p.samples.size();
  std::string out;
  out.reserve(detail::canonical_domain(phase).size() + n * detail::CanonicalSamples::kRecordBytes);
  detail::CanonicalSamples canonical(phase, &out);
  detail::CanonicalSamples::Row row;
  for (const auto& p : positions) {
    if (phase && p.phase != *phase) continue;
    row.phase = p.phase;
    row.index = p.index;
    row.truth = {p.truth_heading_deg, p.truth_pitch_deg, p.truth_roll_deg};
    row.ordinal = 0;
    for (const auto& s : p.samples) {
      row.sequence = s.sequence;
      row.device_time_ms = s.device_time_ms;
      row.host_monotonic_ns = s.host_monotonic_ns;
      row.mag_raw_uT = s.mag_raw_uT;
      row.accel_raw_mps2 = s.accel_raw_mps2;
      row.temperature_degC = s.temperature_degC;
      row.unit_heading_deg = s.unit_heading_deg;
      canonical.add(row);
      ++row.ordinal;
    }
  }
  return out;
}

std::string RunStore::sha256_hex(std::string_view bytes) {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int length = 0;
  if (EVP_Digest(bytes.data(), bytes.size(), digest, &length, EVP_sha256(), nullptr) != 1)
    throw DbError(DbErrorKind::invalid_argument, "SHA-256 computation failed (OpenSSL)");
  return detail::hex(digest, length);
}

}  // namespace compass::db
