// Round trip through the real driver: the simulated unit (a pty) is read at the paper's 46
// positions, calib::calibrate() fits the samples, and the fit must recover the unit's true
// error model; the calibration written back into the unit must then give headings within the
// certification limit at verification positions the fit never saw.
#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <random>
#include <vector>

#include "compass/calib/attitude.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/drivers/compass_unit.hpp"
#include "compass/drivers/sim/sim_compass.hpp"
#include "compass_test_support.hpp"

using namespace std::chrono_literals;
namespace drivers = compass::drivers;
namespace sim = compass::drivers::sim;
namespace calib = compass::calib;
using compass::test::run_op;

namespace {

constexpr int kSamplesPerPosition = 6;

drivers::UnitCalibration to_unit(const calib::Calibration& c) {
  drivers::UnitCalibration u;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) {
      u.mag_matrix[3 * i + j] = c.mag.matrix(i, j);
      u.accel_matrix[3 * i + j] = c.accel.matrix(i, j);
    }
    u.mag_offset_uT[i] = c.mag.offset_uT[i];
    u.accel_offset_mps2[i] = c.accel.offset_mps2[i];
  }
  return u;
}

struct Sweep {
  std::vector<calib::Sample> samples;
  std::vector<std::vector<drivers::CompassSample>> raw;  // per position
};

/// Moves the (simulated) table through `positions` and reads samples through the driver,
/// dropping the first sample after each move (it may predate the move).
Sweep sweep(boost::asio::io_context& io, drivers::CompassUnit& unit, compass::test::TrueAngles& truth,
            const std::vector<calib::Attitude>& positions, double north_offset_deg) {
  Sweep out;
  for (std::size_t p = 0; p < positions.size(); ++p) {
    const auto& a = positions[p];
    truth.set({a.heading_deg, a.pitch_deg, a.roll_deg});
    run_op(io, unit.async_discard_pending());
    out.raw.emplace_back();
    for (int k = 0; k <= kSamplesPerPosition; ++k) {
      const auto s = run_op(io, unit.async_next_sample(10000ms));
      EXPECT_FALSE(s.error) << s.error.message();
      if (s.error || k == 0) continue;
      out.raw.back().push_back(s.value);
      calib::Sample sample;
      sample.mag_raw_uT = Eigen::Vector3d(s.value.mag_raw_uT[0], s.value.mag_raw_uT[1], s.value.mag_raw_uT[2]);
      sample.accel_raw_mps2 =
          Eigen::Vector3d(s.value.accel_raw_mps2[0], s.value.accel_raw_mps2[1], s.value.accel_raw_mps2[2]);
      sample.truth = calib::Attitude{calib::wrap_deg_360(a.heading_deg + north_offset_deg), a.pitch_deg, a.roll_deg};
      sample.position_index = static_cast<int>(p);
      out.samples.push_back(sample);
    }
  }
  return out;
}

}  // namespace

TEST(CompassRoundTrip, Paper46ThroughTheDriverRecoversTheUnitsErrorModel) {
  for (std::uint64_t seed : {101u, 202u, 303u}) {
    SCOPED_TRACE("seed " + std::to_string(seed));
    std::mt19937_64 rng(seed);
    calib::ErrorModelBounds bounds;
    bounds.mag_noise_sigma_rel = 0.001;
    bounds.accel_noise_sigma_mps2 = 0.005;
    sim::SimCompassConfig config;
    config.errors = calib::random_error_model(rng, bounds);
    config.field = {49.0, 58.0};
    config.north_offset_deg = -4.0;
    config.seed = seed;
    config.rate_hz = 0.0;      // streaming starts once the driver listens (no partial line)
    config.time_scale = 40.0;  // 10 sim Hz -> 400 samples per wall second
    config.wait_for_reader = true;  // a busy host loses nothing: every sample is accounted for
    compass::test::TrueAngles truth;
    sim::SimCompass unit_sim(config, [&truth] { return truth.get(); });
    unit_sim.start();

    boost::asio::io_context io;
    drivers::CompassLinkConfig link;
    link.port = unit_sim.port_path();
    link.reply_timeout = 10000ms;  // a reply that must come is waited for, never sent twice
    auto unit = drivers::make_compass_unit(io.get_executor(), link);
    ASSERT_FALSE(run_op(io, unit->async_set_rate(10)));

    const auto data = sweep(io, *unit, truth, calib::paper46_schedule(), config.north_offset_deg);
    ASSERT_EQ(data.samples.size(), 46U * kSamplesPerPosition);
    // Nothing the unit sent is refused. A flush between positions may cut a line in two (one
    // fragment per position at most), and a host slowed down by a busy machine may fall behind
    // the stream between positions (overflow): neither is a sentence the driver got wrong.
    const auto drops = unit->drop_counters();
    EXPECT_EQ(drops.bad_checksum + drops.bad_field_count + drops.non_numeric + drops.unexpected + drops.implausible, 0U);
    EXPECT_LE(drops.malformed, 46U) << "malformed " << drops.malformed << ", overflow " << drops.overflow;

    const Eigen::Matrix3d q_true = config.errors.true_mag_calibration();
    const Eigen::Vector3d b_true = config.errors.mag_offset_uT;
    calib::CalibrationOptions options;
    options.field_magnitude_uT = config.field.magnitude_uT;

    // Classical ellipsoid: the offset and the ellipsoid shape Q^T Q (Q only up to a rotation).
    const auto ellipsoid = calib::calibrate(data.samples, calib::Method::ellipsoid, options);
    ASSERT_EQ(ellipsoid.status, calib::FitStatus::ok) << ellipsoid.message;
    const Eigen::Matrix3d q_e = ellipsoid.calibration.mag.matrix;
    const double offset_error_e = (ellipsoid.calibration.mag.offset_uT - b_true).norm();
    const double shape_error_e = (q_e.transpose() * q_e - q_true.transpose() * q_true).norm() /
                                 (q_true.transpose() * q_true).norm();
    EXPECT_LT(offset_error_e, 0.3) << "uT";
    EXPECT_LT(shape_error_e, 5e-3);

    // Fitted against encoder truth: the full Q, including the rotation.
    const auto reference = calib::calibrate(data.samples, calib::Method::reference, options);
    ASSERT_EQ(reference.status, calib::FitStatus::ok) << reference.message;
    const double offset_error_r = (reference.calibration.mag.offset_uT - b_true).norm();
    const double q_error_r = (reference.calibration.mag.matrix - q_true).norm() / q_true.norm();
    EXPECT_LT(offset_error_r, 0.3) << "uT";
    EXPECT_LT(q_error_r, 5e-3);
    std::printf("seed %llu: ellipsoid |db| %.4f uT, shape %.2e; reference |db| %.4f uT, |dQ|/|Q| %.2e\n",
                static_cast<unsigned long long>(seed), offset_error_e, shape_error_e, offset_error_r, q_error_r);

    // Write the calibration into the unit; its own headings must now meet the limit at
    // verification positions the fit never saw.
    ASSERT_FALSE(run_op(io, unit->async_write_calibration(to_unit(reference.calibration))));
    const auto verify = sweep(io, *unit, truth, calib::level36_tilt30_schedule(), config.north_offset_deg);
    double peak = 0.0;
    for (std::size_t p = 0; p < verify.raw.size(); ++p) {
      ASSERT_FALSE(verify.raw[p].empty());
      double sum = 0.0;
      for (const auto& s : verify.raw[p]) {
        ASSERT_TRUE(s.unit_heading_deg.has_value());
        const double true_heading = verify.samples[p * kSamplesPerPosition].truth->heading_deg;
        sum += calib::wrap_deg_180(*s.unit_heading_deg - true_heading);
      }
      peak = std::max(peak, std::fabs(sum / static_cast<double>(verify.raw[p].size())));
    }
    std::printf("seed %llu: unit heading peak error %.3f deg over %zu verification positions\n",
                static_cast<unsigned long long>(seed), peak, verify.raw.size());
    EXPECT_LT(peak, 0.5);
    unit_sim.stop();
  }
}
