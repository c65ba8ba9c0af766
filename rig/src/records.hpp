// Records of the run store as the calibration sees them, and back: the one place where db and
// calib types meet.
//
// Stored positions become calib::Samples (encoder truth heading + the run's north offset, so
// the truth is relative to magnetic north); a stored calibration becomes calib coefficients;
// a fitted calib::Calibration becomes the db::Calibration row the station and replay store,
// with the Calibration JSON of calibration_io (calibration_to_json) as its document. Units and
// frames are those of both sides: uT and m/s^2, raw body frame FRD, degrees; matrices of
// db::Calibration are row-major. Pure functions, thread-safe.
#pragma once

#include <array>
#include <optional>
#include <string_view>
#include <vector>

#include <Eigen/Core>
#include <nlohmann/json.hpp>

#include "compass/calib/calibration.hpp"
#include "compass/calib/fit_status.hpp"
#include "compass/calib/sample.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig {

/// m(0, 0), m(0, 1), ..., m(2, 2): the layout of db::Calibration's matrices.
std::array<double, 9> row_major(const Eigen::Matrix3d& m);
std::array<double, 3> vec3(const Eigen::Vector3d& v);

/// Samples of stored positions (only those of `phase`, if given), in stored order, each with
/// its position's encoder truth: heading wrapped to [0, 360) after adding north_offset_deg.
std::vector<calib::Sample> to_calib_samples(const std::vector<db::Position>& positions, double north_offset_deg,
                                            std::optional<db::Phase> phase = std::nullopt);

/// Mean error of the heading the unit computed itself (Sample::unit_heading_deg) at one
/// position, against encoder truth + north_offset_deg, wrapped to (-180, 180]; none when the
/// unit sent no heading there or the position is steeper than calib::kMaxHeadingPitchDeg.
std::optional<double> unit_heading_error_deg(const db::Position& position, double north_offset_deg);

/// The coefficients of a stored calibration (an unknown method name reads as ellipsoid);
/// quality and accel columns_observed keep their defaults.
calib::Calibration from_db(const db::Calibration& record);

/// The row that stores `calibration` for `run`: coefficients, lambda (cia-linear only),
/// quality_json = the Calibration JSON's quality plus "accel_columns_observed", and
/// calibration_json = calibration_to_json() with that quality, "unit" and "run_id".
db::Calibration to_db(const calib::Calibration& calibration, calib::FitStatus status, db::RunId run,
                      std::string_view unit_serial, db::Source source);

/// {"method", "mag": {"matrix", "offset"}, "accel": {"matrix", "offset"}} of a stored record
/// (Calibration JSON contract; matrices as rows).
nlohmann::json coefficients_json(const db::Calibration& record);

}  // namespace compass::rig
