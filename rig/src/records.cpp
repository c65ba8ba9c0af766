// db records <-> calib types (records.hpp).
#include "records.hpp"

#include <cmath>
#include <cstddef>
#include <string>

#include "calibration_io.hpp"
#include "compass/calib/attitude.hpp"
#include "compass/calib/heading.hpp"

namespace compass::rig {

namespace {

nlohmann::json rows_json(const std::array<double, 9>& m) {
  return nlohmann::json::array({{m[0], m[1], m[2]}, {m[3], m[4], m[5]}, {m[6], m[7], m[8]}});
}

}  // namespace

std::array<double, 9> row_major(const Eigen::Matrix3d& m) {
  return {m(0, 0), m(0, 1), m(0, 2), m(1, 0), m(1, 1), m(1, 2), m(2, 0), m(2, 1), m(2, 2)};
}

std::array<double, 3> vec3(const Eigen::Vector3d& v) { return {v(0), v(1), v(2)}; }

std::optional<double> unit_heading_error_deg(const db::Position& p, double north_offset_deg) {
  if (std::abs(p.truth_pitch_deg) > calib::kMaxHeadingPitchDeg) return std::nullopt;
  double sum = 0.0;
  std::size_t n = 0;
  for (const db::Sample& s : p.samples) {
    if (!s.unit_heading_deg) continue;
    sum += calib::wrap_deg_180(*s.unit_heading_deg - (p.truth_heading_deg + north_offset_deg));
    ++n;
  }
  if (n == 0) return std::nullopt;
  return sum / static_cast<double>(n);
}

std::vector<calib::Sample> to_calib_samples(const std::vector<db::Position>& positions, double north_offset_deg,
                                            std::optional<db::Phase> phase) {
  std::vector<calib::Sample> out;
  for (const db::Position& p : positions) {
    if (phase && p.phase != *phase) continue;
    const calib::Attitude truth{calib::wrap_deg_360(p.truth_heading_deg + north_offset_deg), p.truth_pitch_deg,
                                p.truth_roll_deg};
    for (const db::Sample& s : p.samples) {
      calib::Sample c;
      c.mag_raw_uT = {s.mag_raw_uT[0], s.mag_raw_uT[1], s.mag_raw_uT[2]};
      c.accel_raw_mps2 = {s.accel_raw_mps2[0], s.accel_raw_mps2[1], s.accel_raw_mps2[2]};
      if (s.truth_deg) {  // taken on the move: its own truth, no position to group it with
        const auto& t = *s.truth_deg;
        c.truth = calib::Attitude{calib::wrap_deg_360(t[0] + north_offset_deg), t[1], t[2]};
        c.position_index = -1;
      } else {
        c.truth = truth;
        c.position_index = p.index;
      }
      out.push_back(c);
    }
  }
  return out;
}

calib::Calibration from_db(const db::Calibration& record) {
  calib::Calibration out;
  out.method = calib::parse_method(record.method).value_or(calib::Method::ellipsoid);
  for (int r = 0; r < 3; ++r) {
    for (int k = 0; k < 3; ++k) {
      out.mag.matrix(r, k) = record.mag_matrix[static_cast<std::size_t>(3 * r + k)];
      out.accel.matrix(r, k) = record.accel_matrix[static_cast<std::size_t>(3 * r + k)];
    }
    out.mag.offset_uT(r) = record.mag_offset_uT[static_cast<std::size_t>(r)];
    out.accel.offset_mps2(r) = record.accel_offset_mps2[static_cast<std::size_t>(r)];
  }
  return out;
}

db::Calibration to_db(const calib::Calibration& calibration, calib::FitStatus status, db::RunId run,
                      std::string_view unit_serial, db::Source source) {
  db::Calibration d;
  d.run_id = run;
  d.method = calib::to_string(calibration.method);
  d.fit_status = calib::to_string(status);
  d.mag_matrix = row_major(calibration.mag.matrix);
  d.mag_offset_uT = vec3(calibration.mag.offset_uT);
  d.accel_matrix = row_major(calibration.accel.matrix);
  d.accel_offset_mps2 = vec3(calibration.accel.offset_mps2);
  if (calibration.method == calib::Method::cia_linear) d.lambda = calibration.quality.lambda;
  nlohmann::json doc = calibration_to_json(calibration);
  doc["status"] = d.fit_status;
  doc["quality"]["accel_columns_observed"] = calibration.accel.columns_observed;
  d.quality_json = doc["quality"].dump();
  doc["unit"] = std::string(unit_serial);
  doc["run_id"] = run;
  // A unit's serial need not be UTF-8: invalid bytes are stored as U+FFFD, never a throw.
  d.calibration_json = doc.dump(2, ' ', false, nlohmann::json::error_handler_t::replace);
  d.source = source;
  return d;
}

nlohmann::json coefficients_json(const db::Calibration& record) {
  return {{"method", record.method},
          {"mag", {{"matrix", rows_json(record.mag_matrix)}, {"offset", record.mag_offset_uT}}},
          {"accel", {{"matrix", rows_json(record.accel_matrix)}, {"offset", record.accel_offset_mps2}}}};
}

}  // namespace compass::rig
