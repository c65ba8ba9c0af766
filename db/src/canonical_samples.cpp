// SHA-256 (OpenSSL EVP) and the canonical binary serialization of a run's raw samples that a
// certificate's samples_sha256 covers (docs/database.md, "Canonical sample serialization"):
// of Position records in memory, and streamed from the store's rows (RunStore::samples_sha256).
#include <openssl/evp.h>

#include <bit>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "canonical_samples.hpp"
#include "compass/db/run_store.hpp"
#include "store_impl.hpp"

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

void CanonicalSamples::append_record(std::string& out, const Row& r) {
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
}

void CanonicalSamples::add(const Row& r) {
  std::string& out = text_ ? *text_ : buffer_;
  append_record(out, r);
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

CanonicalDigests::Scope::Scope(std::optional<Phase> phase) {
  buffer.reserve(kHashChunk + CanonicalSamples::kRecordBytes);
  buffer.append(canonical_domain(phase));
}

void CanonicalDigests::Scope::flush() {
  sha.update(buffer);
  buffer.clear();
}

CanonicalDigests::CanonicalDigests() : all_(std::nullopt), calibration_(Phase::calibration), verification_(Phase::verification) {
  record_.reserve(CanonicalSamples::kRecordBytes);
}

void CanonicalDigests::add(const CanonicalSamples::Row& row) {
  record_.clear();
  CanonicalSamples::append_record(record_, row);
  for (Scope* scope : {&all_, row.phase == Phase::calibration ? &calibration_ : &verification_}) {
    scope->buffer.append(record_);
    if (scope->buffer.size() >= kHashChunk) scope->flush();
  }
}

SamplesDigests CanonicalDigests::digests() {
  SamplesDigests d;
  for (auto [scope, out] : {std::pair{&all_, &d.all}, std::pair{&calibration_, &d.calibration},
                            std::pair{&verification_, &d.verification}}) {
    scope->flush();
    *out = scope->sha.hex_digest();
  }
  return d;
}

}  // namespace detail

namespace {

/// Calls f(row) for every sample of `positions` (only those of `phase`, if given), in order.
template <class F>
void for_each_row(const std::vector<Position>& positions, std::optional<Phase> phase, F&& f) {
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
      f(row);
      ++row.ordinal;
    }
  }
}

}  // namespace

std::string RunStore::canonical_samples_text(const std::vector<Position>& positions, std::optional<Phase> phase) {
  std::size_t n = 0;
  for (const auto& p : positions)
    if (!phase || p.phase == *phase) n += p.samples.size();
  std::string out;
  out.reserve(detail::canonical_domain(phase).size() + n * detail::CanonicalSamples::kRecordBytes);
  detail::CanonicalSamples canonical(phase, &out);
  for_each_row(positions, phase, [&](const detail::CanonicalSamples::Row& row) { canonical.add(row); });
  return out;
}

SamplesDigests RunStore::samples_digests(const std::vector<Position>& positions) {
  detail::CanonicalDigests digests;
  for_each_row(positions, std::nullopt, [&](const detail::CanonicalSamples::Row& row) { digests.add(row); });
  return digests.digests();
}

std::string RunStore::sha256_hex(std::string_view bytes) {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int length = 0;
  if (EVP_Digest(bytes.data(), bytes.size(), digest, &length, EVP_sha256(), nullptr) != 1)
    throw DbError(DbErrorKind::invalid_argument, "SHA-256 computation failed (OpenSSL)");
  return detail::hex(digest, length);
}

using detail::StatementUse;

namespace {

/// Steps the store's rows of a run's samples (one phase, or both) in (phase, index, ordinal)
/// order and calls f(row) for each: the same rows, in the same order, as positions(run, phase)
/// and canonical_samples_text(), and no Sample is built. As in positions(), the positions
/// first, then only the samples' own columns. `impl` is the store's (its type is deduced: it is
/// private to RunStore).
template <class Impl, class F>
void stream_rows(Impl& impl, RunId run, std::optional<Phase> phase, F&& f) {
  const char* const first = phase ? to_string(*phase) : "calibration";
  const char* const last = phase ? to_string(*phase) : "verification";
  struct Where {
    PositionId id;
    Phase phase;
    std::int32_t index;
    std::array<double, 3> truth;
  };
  std::vector<Where> where;
  {
    StatementUse s(impl.stmt(
        "SELECT id, phase, idx, truth_heading_deg, truth_pitch_deg, truth_roll_deg FROM positions "
        "WHERE run_id = ?1 AND phase BETWEEN ?2 AND ?3 ORDER BY phase, idx"));
    s->bind(1, run);
    s->bind(2, first);
    s->bind(3, last);
    while (s->step())
      where.push_back({s->column_int(0), s->column_bytes(1) == "calibration" ? Phase::calibration : Phase::verification,
                       static_cast<std::int32_t>(s->column_int(2)),
                       {s->column_double(3), s->column_double(4), s->column_double(5)}});
  }
  StatementUse s(impl.stmt(
      "SELECT s.position_id, s.sequence, s.device_time_ms, s.host_monotonic_ns, s.mag_x_uT, s.mag_y_uT, "
      "s.mag_z_uT, s.accel_x_mps2, s.accel_y_mps2, s.accel_z_mps2, s.temperature_degC, s.unit_heading_deg "
      "FROM positions p JOIN samples s ON s.position_id = p.id "
      "WHERE p.run_id = ?1 AND p.phase BETWEEN ?2 AND ?3 ORDER BY p.phase, p.idx, s.ordinal"));
  s->bind(1, run);
  s->bind(2, first);
  s->bind(3, last);
  detail::CanonicalSamples::Row row;
  std::size_t k = 0;
  bool started = false;
  while (s->step()) {
    const PositionId id = s->column_int(0);
    if (!started || where[k].id != id) {
      if (started) ++k;
      while (k < where.size() && where[k].id != id) ++k;
      if (k == where.size())
        throw DbError(DbErrorKind::damaged, impl.file() + ": samples of run " + std::to_string(run) + " out of position order");
      started = true;
      row.phase = where[k].phase;
      row.index = where[k].index;
      row.truth = where[k].truth;
      row.ordinal = 0;
    }
    row.sequence = s->column_int(1);
    row.device_time_ms = s->column_int(2);
    row.host_monotonic_ns = s->column_int(3);
    row.mag_raw_uT = {s->column_double(4), s->column_double(5), s->column_double(6)};
    row.accel_raw_mps2 = {s->column_double(7), s->column_double(8), s->column_double(9)};
    row.temperature_degC = s->column_double(10);
    row.unit_heading_deg = s->column_optional_double(11);
    f(row);
    ++row.ordinal;
  }
}

}  // namespace

std::string RunStore::samples_sha256(RunId run, std::optional<Phase> phase) const {
  return impl_->read([&]() -> std::string {
    if (!this->run(run))
      throw DbError(DbErrorKind::not_found, impl_->file() + ": run " + std::to_string(run) + " does not exist");
    detail::CanonicalSamples canonical(phase);
    stream_rows(*impl_, run, phase, [&](const detail::CanonicalSamples::Row& row) { canonical.add(row); });
    return canonical.sha256_hex();
  });
}

SamplesDigests RunStore::samples_digests(RunId run) const {
  return impl_->read([&]() -> SamplesDigests {
    if (!this->run(run))
      throw DbError(DbErrorKind::not_found, impl_->file() + ": run " + std::to_string(run) + " does not exist");
    detail::CanonicalDigests digests;
    stream_rows(*impl_, run, std::nullopt, [&](const detail::CanonicalSamples::Row& row) { digests.add(row); });
    return digests.digests();
  });
}

}  // namespace compass::db
