// The calibration of one unit: samples in, magnetometer and accelerometer coefficients out.
//
// calibrate() is the dispatcher (docs/calibration.md): ellipsoid fit of the magnetometer
// (Li & Griffiths 2004) -> G; accelerometer calibration (accel.hpp); then the rotation step of
// the chosen method: none (ellipsoid, Q = s G), the constant intersection angle solved linearly
// with Tikhonov (cia-linear, the paper) or on SO(3) (cia) giving Q = s R G, or the full model
// fitted against encoder truth (reference), or both sensors refined jointly under both
// reference-free constraints (cia-joint, cia_joint.hpp). Gross outliers are screened out
// before the first fit (robust start); samples whose residuals are outliers are rejected and
// the fit is repeated (robust sigma from the MAD). A fit whose quality is far beyond the noise
// reports `implausible`, never ok. Quality metrics come with every result.
//
// Units: m_cal = mag.matrix * (m_raw - mag.offset_uT) in uT, a_cal = accel.matrix *
// (a_raw - accel.offset_mps2) in m/s^2, body frame FRD. Pure functions, thread-safe.
#pragma once

#include <array>
#include <cstddef>
#include <optional>
#include <span>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include <Eigen/Core>

#include "compass/calib/cia.hpp"
#include "compass/calib/cia_joint.hpp"
#include "compass/calib/fit_status.hpp"
#include "compass/calib/reference_fit.hpp"
#include "compass/calib/sample.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::calib {

enum class Method {
  ellipsoid,   ///< classical: Q = G, misalignment rotation left uncorrected
  cia_linear,  ///< the paper: CIA by Tikhonov least squares, projected to SO(3)
  cia,         ///< CIA solved on SO(3)
  cia_joint,   ///< both sensors and the dip jointly under both constraints, started from cia
  reference,   ///< full model fitted against encoder truth
  automatic,   ///< reference when every sample has truth and the fit is plausible, else cia-joint
};

/// "ellipsoid", "cia-linear", "cia", "cia-joint", "reference", "automatic".
constexpr const char* to_string(Method method) noexcept {
  switch (method) {
    case Method::ellipsoid: return "ellipsoid";
    case Method::cia_linear: return "cia-linear";
    case Method::cia: return "cia";
    case Method::cia_joint: return "cia-joint";
    case Method::reference: return "reference";
    case Method::automatic: return "automatic";
  }
  return "unknown";
}

/// Inverse of to_string (also "auto"); empty for an unknown name.
std::optional<Method> parse_method(std::string_view name);

/// The names a user may pass (without "automatic").
inline constexpr std::array<const char*, 5> kMethodNames{"ellipsoid", "cia-linear", "cia", "cia-joint", "reference"};

struct MagCalibration {
  Eigen::Matrix3d matrix = Eigen::Matrix3d::Identity();  ///< Q
  Eigen::Vector3d offset_uT = Eigen::Vector3d::Zero();   ///< b (raw frame)
};

struct AccelCalibration {
  Eigen::Matrix3d matrix = Eigen::Matrix3d::Identity();   ///< U, upper triangular
  Eigen::Vector3d offset_mps2 = Eigen::Vector3d::Zero();  ///< b_a (raw frame)
  /// Columns of the accelerometer model the data excited (x, y, z).
  std::array<bool, 3> columns_observed{true, true, true};
};

/// m_cal = matrix * (m_raw - offset_uT).
Eigen::Vector3d apply(const MagCalibration& calibration, const Eigen::Vector3d& mag_raw_uT);
/// a_cal = matrix * (a_raw - offset_mps2).
Eigen::Vector3d apply(const AccelCalibration& calibration, const Eigen::Vector3d& accel_raw_mps2);

/// Quality of a calibration, evaluated on the samples it was fitted to (the used ones).
/// Named fields are always present; `extra` holds further metrics as ordered (name, value)
/// pairs so new ones need no schema change.
struct Quality {
  std::size_t samples_total = 0;
  std::size_t samples_used = 0;
  std::size_t samples_rejected = 0;
  /// Magnetometer ellipsoid: RMS of |G (m - b)| - 1 (fraction of the field).
  double mag_residual_rms = 0.0;
  /// Calibrated field magnitude |m_cal| over the used samples (uT).
  double field_magnitude_mean_uT = 0.0;
  double field_magnitude_std_uT = 0.0;
  /// Dip angle asin(m_cal . d / |m_cal|), d = gravity direction -a_cal/|a_cal| (deg).
  double dip_mean_deg = 0.0;
  double dip_std_deg = 0.0;
  /// Calibrated specific force magnitude |a_cal| (m/s^2).
  double gravity_mean_mps2 = 0.0;
  double gravity_std_mps2 = 0.0;
  double accel_residual_rms = 0.0;
  /// Sphere coverage (accel.hpp, DirectionCoverage): of the calibrated magnetometer
  /// directions and of the raw gravity directions.
  double mag_coverage_isotropy = 0.0;
  double mag_coverage_bins = 0.0;
  double accel_coverage_isotropy = 0.0;
  double accel_coverage_bins = 0.0;
  /// "ellipsoid", "truth" or "planar".
  std::string accel_route;
  /// Condition numbers: of the mag ellipsoid matrix A, of the accel fit, of the rotation step
  /// (CIA design / Jacobian, or the reference fit's Jacobian; 0 for ellipsoid).
  double mag_condition_number = 0.0;
  double accel_condition_number = 0.0;
  double rotation_condition_number = 0.0;
  /// Angle of the rotation R applied on top of G (deg; 0 for ellipsoid).
  double rotation_angle_deg = 0.0;
  /// Tikhonov lambda (cia-linear), singular values of the rotation step.
  double lambda = 0.0;
  std::vector<double> singular_values;
  int iterations = 0;
  /// Reference fit: predicted 1-sigma heading error at level (deg), dip 1-sigma (deg), noise.
  double predicted_heading_sigma_deg = 0.0;
  double dip_sigma_deg = 0.0;
  double noise_sigma_uT = 0.0;
  std::vector<std::pair<std::string, double>> extra;
};

struct Calibration {
  Method method = Method::ellipsoid;  ///< the method actually used (never automatic)
  MagCalibration mag;
  AccelCalibration accel;
  Quality quality;
};

/// Outlier rejection (docs/calibration.md). Robust start: before the first fit, samples whose
/// raw magnetometer distance from a robust sphere centre, or raw accelerometer magnitude, is
/// more than gross_fraction (accel_gross_fraction) away from the median of those are left out,
/// so that a gross spike cannot bend the first fit; if anything was left out or the first fit
/// finds outliers, concentration steps refit on the best-scoring samples before the rounds.
/// Then, after a fit, a sample is rejected when one of its
/// residuals (calibrated field magnitude, gravity magnitude, dip angle; against truth for the
/// reference method) is more than k_sigma robust sigmas (1.4826 * MAD over the kept samples,
/// floored) from the median. The fit is repeated on the kept samples; each round judges every
/// sample again (a sample rejected only because an outlier distorted the first fit returns),
/// until the rejected set no longer changes or max_rounds refits were made. At most
/// max_rejected_fraction of the samples (the worst ones) are rejected.
struct OutlierOptions {
  bool enabled = true;
  double k_sigma = 6.0;
  /// Robust start: relative distance from the median radius (magnetometer, about a robust
  /// sphere centre) and from the median magnitude (accelerometer) beyond which a raw sample is
  /// gross.
  double gross_fraction = 0.5;
  double accel_gross_fraction = 0.25;
  double max_rejected_fraction = 0.2;
  int max_rounds = 5;
  /// Floors of the robust sigma, so that noise-free data reject nothing.
  double min_sigma_rel = 2e-4;   ///< magnitudes, fraction of the mean
  double min_sigma_deg = 0.01;   ///< dip angle
};

/// Plausibility of a finished fit (docs/calibration.md, "Plausibility"): beyond any of these
/// the fit reports FitStatus::implausible instead of ok (the automatic method then falls back
/// from reference to cia-joint). The noise figure is the magnetometer ellipsoid's RMS residual
/// (relative), floored at noise_floor_rel.
struct PlausibilityOptions {
  bool enabled = true;
  /// Calibrated field magnitude: standard deviation / mean.
  double max_field_sd_rel = 0.03;
  /// Calibrated gravity magnitude: standard deviation / mean.
  double max_gravity_sd_rel = 0.03;
  /// Spread of the dip angle between calibrated field and gravity (deg).
  double max_dip_sd_deg = 2.0;
  /// Reference method: RMS residual against the encoder's prediction over the noise
  /// (field x ellipsoid residual); about 1 when truth and data agree.
  double max_reference_residual_ratio = 3.0;
  /// Reference method: predicted 1-sigma level heading error (deg).
  double max_predicted_heading_sigma_deg = 1.0;
  double noise_floor_rel = 5e-4;
};

struct CalibrationOptions {
  double gravity_mps2 = kStandardGravity_mps2;
  /// Known site field magnitude (uT). Unset: the geometric mean radius of the raw ellipsoid
  /// (volume-preserving; the mean gain cannot be observed without a field reference).
  std::optional<double> field_magnitude_uT;
  /// Magnetic heading of the encoder's heading zero (reference method only; the Sample truth
  /// is normally already relative to magnetic north, so 0).
  double north_offset_deg = 0.0;
  /// Accelerometer ellipsoid route when the raw gravity directions reach both thresholds.
  double accel_min_isotropy = 0.3;
  double accel_min_bins = 0.6;
  /// The samples come from a table without a roll axis (every roll is 0 by construction: the
  /// rig's make, not an encoder reading). cia-joint then uses roll = 0 (cia_joint.hpp, roll
  /// known) when the data agree with it; the other methods ignore it. Never inferred from the
  /// samples' angles (docs/calibration.md, "Roll known").
  bool two_axis_table = false;
  OutlierOptions outliers;
  PlausibilityOptions plausibility;
  CiaLinearOptions cia_linear;
  CiaSo3Options cia_so3;
  CiaJointOptions cia_joint;
  ReferenceFitOptions reference;
};

struct CalibrationOutcome {
  FitStatus status = FitStatus::invalid_input;
  /// Empty when ok; otherwise one line saying what failed and why.
  std::string message;
  Calibration calibration;
  /// Per input sample: true if it was rejected as an outlier.
  std::vector<bool> rejected;
};

CalibrationOutcome calibrate(std::span<const Sample> samples, Method method = Method::automatic,
                             const CalibrationOptions& options = {});

}  // namespace compass::calib
