// `compass-rig calibrate`: samples CSV in, Calibration JSON out (docs/cli-calibrate.md).
//
// Reads the samples (angle columns only when the method uses encoder truth, or to let the
// automatic choice see whether truth is there), runs calib::calibrate() and writes the JSON
// atomically. Any bad input or failed fit is one line on stderr and a non-zero exit; no output
// file is left behind. `--generate-example FILE.csv` instead writes a simulated dataset from a
// random error model (for trying the command out) and prints the true coefficients on stderr.
#include <cstdint>
#include <iostream>
#include <optional>
#include <random>
#include <string>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "calibration_io.hpp"
#include "cli/commands.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::rig::cli {

namespace {

struct CalibrateOptions {
  std::string input;
  std::string output;
  std::string method = "automatic";
  double field_uT = 0.0;  ///< 0: not given
  double north_offset_deg = 0.0;
  bool keep_outliers = false;
  bool two_axis_table = false;
  std::string generate;
  std::uint64_t seed = 1;
  double sigma = 0.002;
  std::string schedule = "paper46";
  int samples_per_position = 10;
};

std::string matrix_line(const Eigen::Matrix3d& m) {
  return fmt::format("[[{:.9g}, {:.9g}, {:.9g}], [{:.9g}, {:.9g}, {:.9g}], [{:.9g}, {:.9g}, {:.9g}]]", m(0, 0), m(0, 1),
                     m(0, 2), m(1, 0), m(1, 1), m(1, 2), m(2, 0), m(2, 1), m(2, 2));
}

std::string vector_line(const Eigen::Vector3d& v) { return fmt::format("[{:.9g}, {:.9g}, {:.9g}]", v.x(), v.y(), v.z()); }

void generate_example(const CalibrateOptions& o) {
  if (!(o.sigma >= 0.0 && o.sigma < 0.1)) throw UsageError(fmt::format("--sigma must be in [0, 0.1), got {}", o.sigma));
  if (o.samples_per_position < 1 || o.samples_per_position > 1000) {
    throw UsageError("--samples-per-position must be in [1, 1000]");
  }
  const auto schedule = calib::schedule_preset(o.schedule);
  if (!schedule) throw UsageError(fmt::format("unknown schedule '{}'", o.schedule));
  std::mt19937_64 rng(o.seed);
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = o.sigma;
  bounds.accel_noise_sigma_mps2 = o.sigma > 0.0 ? 0.005 : 0.0;
  const calib::SensorErrorModel model = calib::random_error_model(rng, bounds);
  const calib::SiteField site;
  std::vector<calib::Sample> samples;
  for (std::size_t p = 0; p < schedule->size(); ++p) {
    for (int k = 0; k < o.samples_per_position; ++k) {
      const calib::RawReading r = calib::simulate_reading(model, site, (*schedule)[p], o.sigma > 0.0 ? &rng : nullptr);
      samples.push_back({r.mag_uT, r.accel_mps2, (*schedule)[p], static_cast<int>(p)});
    }
  }
  write_file_atomically(o.generate, format_samples_csv(samples));
  std::cerr << fmt::format("{}: {} samples ({} x {}), seed {}, sigma {}, field {} uT, dip {} deg\n", o.generate,
                           samples.size(), o.schedule, o.samples_per_position, o.seed, o.sigma, site.magnitude_uT,
                           site.dip_deg)
            << "true mag.matrix (Q = M^-1, field units): " << matrix_line(model.true_mag_calibration()) << '\n'
            << "true mag.offset (uT): " << vector_line(model.mag_offset_uT) << '\n'
            << "true accel.matrix (U = C^-1): " << matrix_line(model.true_accel_calibration()) << '\n'
            << "true accel.offset (m/s^2): " << vector_line(model.accel_bias_mps2) << '\n';
}

void run_calibrate(const CalibrateOptions& o) {
  if (!o.generate.empty()) {
    if (!o.input.empty() || !o.output.empty()) {
      throw UsageError("--generate-example writes a samples file; run calibrate on it separately");
    }
    generate_example(o);
    return;
  }
  if (o.input.empty()) throw UsageError("calibrate: --input FILE.csv is required");
  if (o.output.empty()) throw UsageError("calibrate: --output FILE.json is required");
  const std::optional<calib::Method> method = calib::parse_method(o.method);
  if (!method) {
    throw UsageError(fmt::format("unknown method '{}' (use ellipsoid, cia-linear, cia, cia-joint or reference)", o.method));
  }
  if (o.field_uT != 0.0 && !(o.field_uT > 0.0 && o.field_uT < 1e4)) {
    throw UsageError(fmt::format("--field-uT must be a positive field in uT, got {}", o.field_uT));
  }
  CsvReadOptions read;
  read.truth = *method == calib::Method::reference   ? TruthColumns::required
               : *method == calib::Method::automatic ? TruthColumns::if_present
                                                     : TruthColumns::ignore;
  const SamplesTable table = read_samples_csv(o.input, read);

  calib::CalibrationOptions options;
  if (o.field_uT > 0.0) options.field_magnitude_uT = o.field_uT;
  options.north_offset_deg = o.north_offset_deg;
  options.outliers.enabled = !o.keep_outliers;
  options.two_axis_table = o.two_axis_table;
  const calib::CalibrationOutcome outcome = calib::calibrate(table.samples, *method, options);
  if (outcome.status != calib::FitStatus::ok) {
    throw InputError(fmt::format("{}: calibration failed ({}): {}", o.input, calib::to_string(outcome.status),
                                 outcome.message));
  }
  nlohmann::json json = calibration_to_json(outcome.calibration);
  nlohmann::json rejected_lines = nlohmann::json::array();
  for (std::size_t i = 0; i < outcome.rejected.size(); ++i) {
    if (outcome.rejected[i]) rejected_lines.push_back(table.lines[i]);
  }
  const calib::Quality& q = outcome.calibration.quality;
  json["samples"] = {{"input", o.input},
                     {"total", q.samples_total},
                     {"used", q.samples_used},
                     {"rejected", q.samples_rejected},
                     {"rejected_lines", rejected_lines},
                     {"has_truth", table.has_truth}};
  if (*method == calib::Method::automatic) json["method_requested"] = "automatic";
  write_file_atomically(o.output, json.dump(2) + "\n");
  std::cout << fmt::format(
      "{}: method {}, {} of {} samples used ({} rejected), field {:.2f} uT (sd {:.3f}), dip {:.2f} deg (sd {:.3f}), "
      "mag residual {:.3f} %\n",
      o.output, calib::to_string(outcome.calibration.method), q.samples_used, q.samples_total, q.samples_rejected,
      q.field_magnitude_mean_uT, q.field_magnitude_std_uT, q.dip_mean_deg, q.dip_std_deg, 100.0 * q.mag_residual_rms);
}

}  // namespace

void add_calibrate_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<CalibrateOptions>();
  auto* sub = app.add_subcommand("calibrate", "Fit a calibration from a samples CSV and write it as JSON");
  sub->add_option("--input,-i", options->input,
                  "Samples CSV (header: heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az; angles only for reference)");
  sub->add_option("--output,-o", options->output, "Calibration JSON to write (atomically)");
  sub->add_option("--method,-m", options->method,
                  "ellipsoid | cia-linear | cia | cia-joint | reference (default: the best one for the data)");
  sub->add_option("--field-uT", options->field_uT,
                  "Known site field magnitude in uT (scales the calibrated field; default: volume-preserving)");
  sub->add_option("--north-offset-deg", options->north_offset_deg,
                  "Magnetic heading of the encoder's zero (reference method; default 0)");
  sub->add_flag("--keep-outliers", options->keep_outliers, "Do not reject outlier samples");
  sub->add_flag("--two-axis-table", options->two_axis_table,
                "The samples come from a table without a roll axis (every roll 0): cia-joint uses it when the "
                "data agree (never inferred from the angle columns)");
  auto* gen = sub->add_option("--generate-example", options->generate,
                              "Instead: write a simulated samples CSV (random error model) to FILE.csv and print "
                              "the true coefficients on stderr");
  sub->add_option("--seed", options->seed, "Random seed of --generate-example (default 1)")->needs(gen);
  sub->add_option("--sigma", options->sigma,
                  "Magnetometer noise of --generate-example, relative to the field (default 0.002)")
      ->needs(gen);
  sub->add_option("--schedule", options->schedule,
                  "Positions of --generate-example: paper46 | level36+tilt30 | level36 | three-axis")
      ->needs(gen);
  sub->add_option("--samples-per-position", options->samples_per_position,
                  "Samples per position of --generate-example (default 10)")
      ->needs(gen);
  sub->callback([options, &exit_code] {
    exit_code = 1;
    run_calibrate(*options);
    finish_stdout();
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
