// One stored certificate judged against its rows, its samples and the trusted keys
// (certificate_check.hpp).
#include "certificate_check.hpp"

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "compass/db/certificate_payload.hpp"

namespace compass::rig {

namespace {

std::string short_hash(const std::string& hex) { return hex.substr(0, 16) + "..."; }

/// Leaf paths where two documents differ ("certificate.verdict", "calibration.mag.matrix[1][1]").
void differences(const nlohmann::json& a, const nlohmann::json& b, const std::string& path, std::vector<std::string>& out) {
  if (a.is_object() && b.is_object()) {
    for (const auto& [key, value] : a.items()) {
      const std::string p = path.empty() ? key : path + "." + key;
      if (!b.contains(key)) {
        out.push_back(p);
      } else {
        differences(value, b.at(key), p, out);
      }
    }
    for (const auto& [key, value] : b.items())
      if (!a.contains(key)) out.push_back(path.empty() ? key : path + "." + key);
    return;
  }
  if (a.is_array() && b.is_array() && a.size() == b.size()) {
    for (std::size_t k = 0; k < a.size(); ++k) differences(a[k], b[k], fmt::format("{}[{}]", path, k), out);
    return;
  }
  if (a != b) out.push_back(path.empty() ? "(the document)" : path);
}

std::string string_at(const nlohmann::json& j, const char* object, const char* key) {
  if (!j.is_object() || !j.contains(object) || !j[object].is_object() || !j[object].contains(key)) return {};
  const auto& v = j[object][key];
  return v.is_string() ? v.get<std::string>() : std::string();
}

/// Which recorded samples hash no longer matches, if any.
std::optional<std::string> samples_changed(const db::Certificate& c, const nlohmann::json& payload,
                                           const db::SamplesDigests& now) {
  if (c.samples_sha256 != now.all)
    return fmt::format("samples sha256 recorded {}, now {}", short_hash(c.samples_sha256), short_hash(now.all));
  if (payload.is_discarded()) return std::nullopt;
  const struct {
    const char* key;
    const std::string& value;
    const char* what;
  } named[] = {{"sha256", now.all, "samples"},
               {"calibration_sha256", now.calibration, "calibration samples"},
               {"verification_sha256", now.verification, "verification samples"}};
  for (const auto& n : named) {
    const std::string signed_hash = string_at(payload, "samples", n.key);
    if (!signed_hash.empty() && signed_hash != n.value)
      return fmt::format("the signed payload names {} sha256 {}, now {}", n.what, short_hash(signed_hash),
                         short_hash(n.value));
  }
  return std::nullopt;
}

}  // namespace

const char* to_string(CertificateStatus status) noexcept {
  switch (status) {
    case CertificateStatus::ok: return "OK";
    case CertificateStatus::unsigned_: return "UNSIGNED";
    case CertificateStatus::untrusted_key: return "UNTRUSTED KEY";
    case CertificateStatus::signature_invalid: return "SIGNATURE INVALID";
    case CertificateStatus::samples_changed: return "SAMPLES CHANGED";
    case CertificateStatus::duplicate: return "DUPLICATE";
  }
  return "?";
}

const db::PublicKey* TrustedKeys::find(const std::string& fingerprint) const {
  for (const db::PublicKey& k : keys)
    if (k.fingerprint() == fingerprint) return &k;
  return nullptr;
}

CertificateCheck check_certificate(const db::RunStore& store, const db::Run& run, const db::Certificate& c,
                                   std::optional<db::CertificateId> own, const db::SamplesDigests& now,
                                   const TrustedKeys& trusted) {
  using S = CertificateStatus;
  if (c.source == db::Source::run && own && c.id != *own)
    return {S::duplicate, fmt::format("run {} already has its own certificate {}", run.id, *own)};

  const nlohmann::json payload =
      c.payload && c.signature ? nlohmann::json::parse(*c.payload, nullptr, false) : nlohmann::json(nlohmann::json::value_t::discarded);
  if (const auto changed = samples_changed(c, payload, now)) return {S::samples_changed, *changed};

  if (!c.signature) return {S::unsigned_, {}};

  const std::string fingerprint = c.key_fingerprint.value_or("");
  const db::PublicKey* key = nullptr;
  if (trusted.given()) {
    key = trusted.find(fingerprint);
    if (key == nullptr)
      return {S::untrusted_key, fmt::format("signed by key {}, which is not among the {} trusted key(s)",
                                            fingerprint.substr(0, 16), trusted.keys.size())};
  }

  if (c.signature->size() != db::kEd25519SignatureBytes)
    return {S::signature_invalid, fmt::format("the signature is {} bytes, not {}", c.signature->size(), db::kEd25519SignatureBytes)};
  if (!c.payload) return {S::signature_invalid, "no payload is stored with the signature"};
  if (payload.is_discarded()) return {S::signature_invalid, "the stored payload is not JSON"};

  // What the rows say now, in the payload's own form. The unit's model and firmware are taken
  // from the payload: the units table keeps only the latest seen, a run records none of its own.
  const auto calibration = store.calibration(c.calibration_id);
  if (!calibration || calibration->run_id != run.id)
    return {S::signature_invalid, fmt::format("calibration {} it rests on is not a calibration of run {}", c.calibration_id, run.id)};
  if (run.config_sha256 != db::RunStore::sha256_hex(run.config_text))
    return {S::signature_invalid, "the run's configuration text no longer hashes to its config_sha256"};
  db::PayloadRecords records;
  records.unit_serial = run.unit_serial;
  records.unit_model = string_at(payload, "unit", "model");
  records.unit_firmware = string_at(payload, "unit", "firmware");
  records.run = &run;
  records.calibration = &*calibration;
  records.certificate = &c;
  records.samples = now;
  const std::string expected = db::certificate_payload(records);
  if (expected != *c.payload) {
    std::vector<std::string> paths;
    differences(nlohmann::json::parse(expected), payload, "", paths);
    if (paths.empty()) return {S::signature_invalid, "the stored payload is not in canonical form"};
    std::string list;
    for (std::size_t k = 0; k < paths.size() && k < 4; ++k) list += (k ? ", " : "") + paths[k];
    if (paths.size() > 4) list += fmt::format(" and {} more", paths.size() - 4);
    return {S::signature_invalid, "the stored rows differ from the signed payload: " + list};
  }
  if (key != nullptr && !key->verify(*c.payload, *c.signature))
    return {S::signature_invalid, fmt::format("the signature does not verify with key {}", fingerprint.substr(0, 16))};
  return {S::ok, {}};
}

}  // namespace compass::rig
