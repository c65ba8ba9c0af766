// Certification verdict on a verification sweep (certify.hpp).
#include "compass/calib/certify.hpp"

#include <cmath>
#include <cstdio>

namespace compass::calib {

Certificate certify(const Calibration& calibration, std::span<const Sample> verification_samples,
                    double north_offset_deg, double limit_deg) {
  Certificate certificate;
  certificate.limit_deg = limit_deg;
  certificate.errors =
      heading_error_stats(calibration.mag, calibration.accel, verification_samples, north_offset_deg);
  const HeadingErrorStats& e = certificate.errors;
  char line[200];
  if (!(limit_deg > 0.0) || !std::isfinite(limit_deg)) {
    std::snprintf(line, sizeof line, "invalid heading error limit %g deg", limit_deg);
  } else if (e.per_position.empty()) {
    std::snprintf(line, sizeof line, "no verification sample with truth and a defined heading (%zu excluded)",
                  e.excluded);
  } else {
    certificate.pass = e.peak_abs_deg <= limit_deg;
    std::snprintf(line, sizeof line, "peak heading error %.3f deg %s limit %.3f deg (rms %.3f deg, %zu positions)",
                  e.peak_abs_deg, certificate.pass ? "within" : "exceeds", limit_deg, e.rms_deg,
                  e.per_position.size());
  }
  certificate.reason = line;
  return certificate;
}

}  // namespace compass::calib
