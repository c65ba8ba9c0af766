// The station's key and the signing of a certificate (certificate_signing.hpp).
#include "compass/rig/station/certificate_signing.hpp"

#include <stdexcept>

#include <fmt/format.h>

#include "compass/db/certificate_payload.hpp"

namespace compass::rig {

StationKey load_station_key(const StationConfig& config) {
  if (config.signing_key.empty()) return nullptr;
  try {
    return std::make_shared<const db::SigningKey>(db::SigningKey::load(config.signing_key));
  } catch (const db::KeyError& e) {
    throw std::runtime_error(fmt::format("{}: [station] signing_key: {}", config.source_name, e.what()));
  }
}

void sign_certificate(db::Certificate& c, const db::Run& run, const db::Calibration& calibration,
                      const std::string& unit_model, const std::string& unit_firmware,
                      const db::SamplesDigests& samples, const db::SigningKey* key) {
  if (c.calibration_id != calibration.id || c.run_id != run.id)
    throw std::logic_error("sign_certificate: the certificate does not rest on this run and calibration");
  if (c.created_utc_ms == 0) c.created_utc_ms = db::now_utc_ms();
  c.samples_sha256 = samples.all;
  if (key == nullptr) {
    c.payload.reset();
    c.signature.reset();
    c.key_fingerprint.reset();
    return;
  }
  db::PayloadRecords records;
  records.unit_serial = run.unit_serial;
  records.unit_model = unit_model;
  records.unit_firmware = unit_firmware;
  records.run = &run;
  records.calibration = &calibration;
  records.certificate = &c;
  records.samples = samples;
  c.payload = db::certificate_payload(records);
  c.signature = key->sign(*c.payload);
  c.key_fingerprint = key->fingerprint();
}

}  // namespace compass::rig
