// Certification of a calibrated unit on a verification sweep (never the calibration data).
//
// pass when at least one position was evaluated and the peak per-position heading error is
// within the limit (heading.hpp says how errors are aggregated).
#pragma once

#include <span>
#include <string>

#include "compass/calib/calibration.hpp"
#include "compass/calib/heading.hpp"
#include "compass/calib/sample.hpp"

namespace compass::calib {

struct Certificate {
  bool pass = false;
  double limit_deg = 0.0;
  HeadingErrorStats errors;
  /// One line: why it passed or failed.
  std::string reason;
};

Certificate certify(const Calibration& calibration, std::span<const Sample> verification_samples,
                    double north_offset_deg, double limit_deg);

}  // namespace compass::calib
