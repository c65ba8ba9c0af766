// Outcome of a fit. A fit that cannot succeed says why instead of returning NaN.
#pragma once

namespace compass::calib {

enum class FitStatus {
  ok,
  too_few_samples,        ///< fewer samples than the model has unknowns (with margin)
  degenerate_coverage,    ///< samples do not span the directions the model needs (e.g. coplanar)
  not_positive_definite,  ///< the fitted quadric is not an ellipsoid
  did_not_converge,       ///< an iteration reached its limit without meeting its tolerance
  invalid_input,          ///< NaN/Inf or otherwise unusable numbers in the input
  implausible,            ///< the fit ran but its quality is far beyond the noise (calibration.md)
};

/// Short stable name, e.g. "not_positive_definite" (used in JSON and messages).
constexpr const char* to_string(FitStatus status) noexcept {
  switch (status) {
    case FitStatus::ok: return "ok";
    case FitStatus::too_few_samples: return "too_few_samples";
    case FitStatus::degenerate_coverage: return "degenerate_coverage";
    case FitStatus::not_positive_definite: return "not_positive_definite";
    case FitStatus::did_not_converge: return "did_not_converge";
    case FitStatus::invalid_input: return "invalid_input";
    case FitStatus::implausible: return "implausible";
  }
  return "unknown";
}

}  // namespace compass::calib
