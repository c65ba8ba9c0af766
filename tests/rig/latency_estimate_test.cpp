// The sample latency estimated from sweep rings against a known truth: rings synthesised from
// the forward sensor model with a known latency (host times exact, no clock involved), over
// several random units, and the refusal when every ring turns the same way.
#include "compass/rig/station/latency_estimate.hpp"

#include <cmath>
#include <random>

#include <gtest/gtest.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/sensor_model.hpp"

namespace compass::rig {
namespace {

constexpr std::int64_t kNsPerS = 1'000'000'000;

struct Ring {
  double pitch_deg;
  int direction;
};

/// Rings at `rate_deg_s` read by the encoder at 50 Hz and sampled by the unit at 10 Hz; each
/// sample arrives `latency_ms` after the attitude it shows.
std::vector<db::Position> synthetic_rings(const std::vector<Ring>& rings, double latency_ms, std::uint64_t seed,
                                          double rate_deg_s = 20.0) {
  std::mt19937_64 rng(seed);
  calib::ErrorModelBounds bounds;
  bounds.mag_noise_sigma_rel = 0.002;
  bounds.accel_noise_sigma_mps2 = 0.005;
  const calib::SensorErrorModel model = calib::random_error_model(rng, bounds);
  const calib::SiteField site;
  std::normal_distribution<double> encoder_noise(0.0, 0.0005);
  std::vector<db::Position> out;
  double t0_s = 100.0;
  for (std::size_t r = 0; r < rings.size(); ++r) {
    const Ring& ring = rings[r];
    const double duration_s = 360.0 / rate_deg_s;
    const auto heading_at = [&](double t_s) {
      const double turned = std::clamp(t_s - t0_s, 0.0, duration_s) * rate_deg_s;
      return calib::wrap_deg_360(ring.direction * turned);
    };
    db::Position p;
    p.phase = db::Phase::calibration;
    p.index = static_cast<std::int32_t>(r);
    p.commanded_pitch_deg = ring.pitch_deg;
    for (double t = t0_s - 0.5; t <= t0_s + duration_s + 0.5; t += 0.02) {
      p.encoder_readings.push_back({static_cast<std::int64_t>(std::llround(t * kNsPerS)),
                                    calib::wrap_deg_360(heading_at(t) + encoder_noise(rng)), ring.pitch_deg, 0.0});
    }
    std::int64_t sequence = 0;
    for (double t = t0_s; t <= t0_s + duration_s; t += 0.1) {
      const calib::Attitude shown{heading_at(t - latency_ms / 1000.0), ring.pitch_deg, 0.0};
      const calib::RawReading raw = calib::simulate_reading(model, site, shown, &rng);
      db::Sample s;
      s.sequence = sequence++;
      s.host_monotonic_ns = static_cast<std::int64_t>(std::llround(t * kNsPerS));
      s.mag_raw_uT = {raw.mag_uT.x(), raw.mag_uT.y(), raw.mag_uT.z()};
      s.accel_raw_mps2 = {raw.accel_mps2.x(), raw.accel_mps2.y(), raw.accel_mps2.z()};
      p.samples.push_back(s);
    }
    out.push_back(std::move(p));
    t0_s += duration_s + 5.0;
  }
  return out;
}

const std::vector<Ring> kDefaultRings = {{-40.0, 1}, {0.0, -1}, {40.0, 1}};

// The tolerance the documentation states: within 1.5 ms of the truth (20 deg/s, 10 Hz, the
// default rings), from a start at 0 or at a wrong prior.
TEST(LatencyEstimate, RecoversA30MsLatencyOverSeveralUnits) {
  for (std::uint64_t seed = 1; seed <= 6; ++seed) {
    SCOPED_TRACE(seed);
    const auto rings = synthetic_rings(kDefaultRings, 30.0, seed);
    for (const double start_ms : {0.0, 60.0}) {
      const LatencyEstimate e = estimate_latency(rings, 0.0, start_ms);
      ASSERT_EQ(e.status, calib::FitStatus::ok) << e.message;
      EXPECT_NEAR(e.latency_ms, 30.0, 1.5) << "start " << start_ms;
      EXPECT_GT(e.standard_error_ms, 0.0);
      EXPECT_LT(e.standard_error_ms, 1.0);
      EXPECT_GE(e.rounds, 1);
    }
  }
}

TEST(LatencyEstimate, NoLatencyIsEstimatedAsNone) {
  const auto rings = synthetic_rings(kDefaultRings, 0.0, 11);
  const LatencyEstimate e = estimate_latency(rings, 0.0, 25.0);
  ASSERT_EQ(e.status, calib::FitStatus::ok) << e.message;
  EXPECT_NEAR(e.latency_ms, 0.0, 1.0);
}

TEST(LatencyEstimate, RingsTurnedOneWayOnlyCannotTellTheLatency) {
  const auto rings = synthetic_rings({{-40.0, 1}, {0.0, 1}, {40.0, 1}}, 30.0, 3);
  const LatencyEstimate e = estimate_latency(rings, 0.0, 0.0);
  EXPECT_EQ(e.status, calib::FitStatus::degenerate_coverage);
  EXPECT_NE(e.message.find("both directions"), std::string::npos);
}

// Re-timing moves each truth by rate x latency, and at the true latency the truth is the
// attitude the sample shows.
TEST(LatencyEstimate, RetimedTruthIsTheAttitudeOfTheTimeOfValidity) {
  const auto rings = synthetic_rings({{0.0, 1}, {0.0, -1}}, 30.0, 5);
  std::vector<double> rate;
  const auto at_zero = retimed_samples(rings, 0.0, 0.0, &rate);
  const auto at_30 = retimed_samples(rings, 0.0, 30.0);
  ASSERT_EQ(at_zero.size(), at_30.size());
  ASSERT_EQ(rate.size(), at_zero.size());
  std::size_t moving = 0;
  for (std::size_t i = 0; i < at_zero.size(); ++i) {
    if (std::abs(rate[i]) < 19.0) continue;  // the ring's ends
    ++moving;
    const double shift = calib::wrap_deg_180(at_zero[i].truth->heading_deg - at_30[i].truth->heading_deg);
    EXPECT_NEAR(shift, rate[i] * 0.030, 0.01) << i;
  }
  EXPECT_GT(moving, 300u);
  const auto retimed = retimed_rings(rings, 30.0);
  ASSERT_EQ(retimed.size(), 2u);
  ASSERT_FALSE(retimed[0].samples.empty());
  ASSERT_TRUE(retimed[0].samples[10].truth_deg.has_value());
  EXPECT_NEAR((*retimed[0].samples[10].truth_deg)[0], 20.0 * (1.0 - 0.030), 0.01);  // sample at 1 s, 30 ms back
}

}  // namespace
}  // namespace compass::rig
