// The canonical certificate payload (certificate_payload.hpp): a small JSON tree whose objects
// sort their members when written, so that the order in the code cannot change the bytes.
#include "compass/db/certificate_payload.hpp"

#include <algorithm>
#include <charconv>
#include <stdexcept>
#include <utility>
#include <vector>

namespace compass::db {

namespace {

/// A JSON value whose scalars are already canonical text.
struct Json {
  enum class Kind { scalar, array, object } kind = Kind::scalar;
  std::string text;                                 ///< scalar
  std::vector<Json> items;                          ///< array
  std::vector<std::pair<std::string, Json>> members;  ///< object

  static Json string(std::string_view s) { return scalar(canonical_json_string(s)); }
  static Json number(double v) { return scalar(canonical_json_number(v)); }
  static Json integer(std::int64_t v) { return scalar(std::to_string(v)); }
  static Json scalar(std::string t) {
    Json j;
    j.text = std::move(t);
    return j;
  }
  static Json array(std::vector<Json> items) {
    Json j;
    j.kind = Kind::array;
    j.items = std::move(items);
    return j;
  }
  static Json object(std::vector<std::pair<std::string, Json>> members) {
    Json j;
    j.kind = Kind::object;
    j.members = std::move(members);
    return j;
  }

  void write(std::string& out) const {
    switch (kind) {
      case Kind::scalar:
        out += text;
        return;
      case Kind::array:
        out += '[';
        for (std::size_t k = 0; k < items.size(); ++k) {
          if (k) out += ',';
          items[k].write(out);
        }
        out += ']';
        return;
      case Kind::object: {
        std::vector<const std::pair<std::string, Json>*> sorted;
        for (const auto& m : members) sorted.push_back(&m);
        std::sort(sorted.begin(), sorted.end(), [](auto* a, auto* b) { return a->first < b->first; });
        out += '{';
        for (std::size_t k = 0; k < sorted.size(); ++k) {
          if (k) out += ',';
          out += canonical_json_string(sorted[k]->first);
          out += ':';
          sorted[k]->second.write(out);
        }
        out += '}';
        return;
      }
    }
  }
};

Json numbers(const double* v, std::size_t n) {
  std::vector<Json> items;
  for (std::size_t k = 0; k < n; ++k) items.push_back(Json::number(v[k]));
  return Json::array(std::move(items));
}

/// Row-major 3x3 as three rows (as the Calibration JSON writes matrices).
Json matrix(const std::array<double, 9>& m) {
  return Json::array({numbers(&m[0], 3), numbers(&m[3], 3), numbers(&m[6], 3)});
}

/// Length of the well-formed UTF-8 sequence at text[i] (no overlongs, surrogates or code points
/// beyond U+10FFFF), 0 if there is none.
std::size_t utf8_length(std::string_view text, std::size_t i) {
  const auto b = [&](std::size_t k) { return static_cast<unsigned char>(text[k]); };
  const unsigned char c = b(i);
  std::size_t n = 0;
  unsigned char lo = 0x80, hi = 0xBF;
  if (c < 0x80) return 1;
  if (c >= 0xC2 && c <= 0xDF) {
    n = 2;
  } else if (c >= 0xE0 && c <= 0xEF) {
    n = 3;
    if (c == 0xE0) lo = 0xA0;
    if (c == 0xED) hi = 0x9F;
  } else if (c >= 0xF0 && c <= 0xF4) {
    n = 4;
    if (c == 0xF0) lo = 0x90;
    if (c == 0xF4) hi = 0x8F;
  } else {
    return 0;
  }
  if (i + n > text.size()) return 0;
  if (b(i + 1) < lo || b(i + 1) > hi) return 0;
  for (std::size_t k = 2; k < n; ++k)
    if ((b(i + k) & 0xC0) != 0x80) return 0;
  return n;
}

}  // namespace

std::string canonical_json_string(std::string_view text) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out;
  out.reserve(text.size() + 2);
  out += '"';
  for (std::size_t i = 0; i < text.size();) {
    const auto c = static_cast<unsigned char>(text[i]);
    const std::size_t n = utf8_length(text, i);
    if (n == 0) {
      out += "\xEF\xBF\xBD";  // U+FFFD for a byte that is not UTF-8
      ++i;
      continue;
    }
    if (n > 1) {
      out.append(text.substr(i, n));
      i += n;
      continue;
    }
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\b': out += "\\b"; break;
      case '\f': out += "\\f"; break;
      case '\n': out += "\\n"; break;
      case '\r': out += "\\r"; break;
      case '\t': out += "\\t"; break;
      default:
        if (c < 0x20) {
          out += "\\u00";
          out += kHex[c >> 4];
          out += kHex[c & 0xf];
        } else {
          out += static_cast<char>(c);
        }
    }
    ++i;
  }
  out += '"';
  return out;
}

std::string canonical_json_number(double value) {
  if (value == 0.0) return "0";  // -0 as 0
  char buf[64];
  // %.17g, locale-independent.
  const auto r = std::to_chars(buf, buf + sizeof buf, value, std::chars_format::general, 17);
  if (r.ec != std::errc()) throw std::logic_error("cannot format a number for a certificate payload");
  return std::string(buf, r.ptr);
}

std::string certificate_payload(const PayloadRecords& r) {
  if (r.run == nullptr || r.calibration == nullptr || r.certificate == nullptr)
    throw std::invalid_argument("certificate_payload: run, calibration and certificate are required");
  const Run& run = *r.run;
  const Calibration& cal = *r.calibration;
  const Certificate& cert = *r.certificate;
  std::vector<std::pair<std::string, Json>> certificate = {
      {"source", Json::string(to_string(cert.source))},
      {"issued_utc_ms", Json::integer(cert.created_utc_ms)},
      {"verdict", Json::string(to_string(cert.verdict))},
      {"limit_deg", Json::number(cert.limit_deg)},
      {"peak_error_deg", Json::number(cert.peak_error_deg)},
      {"rms_error_deg", Json::number(cert.rms_error_deg)},
      {"mean_error_deg", Json::number(cert.mean_error_deg)}};
  // Only a certificate judged with a guard band states it, so that every earlier payload is
  // rebuilt byte for byte from its row.
  if (cert.guard_band_deg) {
    certificate.emplace_back("guard_band_deg", Json::number(*cert.guard_band_deg));
    certificate.emplace_back("grade", Json::string(grade(cert)));
  }
  // Likewise the limits beyond the peak: only a certificate judged on some states them.
  if (const std::vector<LimitOutcome> limits = limit_outcomes(cert); !limits.empty()) {
    std::vector<Json> items;
    for (const LimitOutcome& l : limits) {
      std::vector<std::pair<std::string, Json>> item = {{"key", Json::string(l.key)}, {"limit", Json::number(l.limit)}};
      if (l.value) item.emplace_back("value", Json::number(*l.value));
      item.emplace_back("pass", Json::scalar(l.pass ? "true" : "false"));
      items.push_back(Json::object(std::move(item)));
    }
    certificate.emplace_back("limits", Json::array(std::move(items)));
  }
  const Json doc = Json::object({
      {"format", Json::string(kCertificatePayloadFormat)},
      {"unit",
       Json::object({{"serial", Json::string(r.unit_serial)},
                     {"model", Json::string(r.unit_model)},
                     {"firmware", Json::string(r.unit_firmware)}})},
      {"run",
       Json::object({{"id", Json::integer(run.id)},
                     {"station", Json::string(run.station_id)},
                     {"started_utc_ms", Json::integer(run.started_utc_ms)},
                     {"software_version", Json::string(run.software_version)},
                     {"git_revision", Json::string(run.git_revision)},
                     {"config_sha256", Json::string(run.config_sha256)},
                     {"north_offset_deg", Json::number(run.north_offset_deg)}})},
      {"calibration",
       Json::object({{"id", Json::integer(cal.id)},
                     {"method", Json::string(cal.method)},
                     {"mag", Json::object({{"matrix", matrix(cal.mag_matrix)},
                                           {"offset", numbers(cal.mag_offset_uT.data(), 3)}})},
                     {"accel", Json::object({{"matrix", matrix(cal.accel_matrix)},
                                             {"offset", numbers(cal.accel_offset_mps2.data(), 3)}})}})},
      {"certificate", Json::object(std::move(certificate))},
      {"samples",
       Json::object({{"sha256", Json::string(r.samples.all)},
                     {"calibration_sha256", Json::string(r.samples.calibration)},
                     {"verification_sha256", Json::string(r.samples.verification)}})},
  });
  std::string out;
  doc.write(out);
  return out;
}

}  // namespace compass::db
