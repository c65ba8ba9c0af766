// The encoder's attitude between its readings: interpolation against a known motion, the
// heading through 0/360 either way round, times outside the readings, order and capacity.
#include "compass/rig/station/encoder_track.hpp"

#include <cmath>
#include <random>

#include <gtest/gtest.h>

#include "compass/calib/attitude.hpp"

namespace compass::rig {
namespace {

using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;
using drivers::AxisAngles;

const Clock::time_point kT0 = Clock::time_point{} + 1000s;

Clock::time_point at_s(double s) {
  return kT0 + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s));
}

double heading_gap_deg(double a, double b) { return std::abs(calib::wrap_deg_180(a - b)); }

TEST(EncoderTrack, InterpolatesLinearlyBetweenTwoReadings) {
  const TimedAngles a{at_s(0.0), {10.0, -30.0, 1.0}};
  const TimedAngles b{at_s(0.1), {12.0, -20.0, 3.0}};
  const AxisAngles m = interpolate_angles(a, b, at_s(0.025));
  EXPECT_NEAR(m.heading_deg, 10.5, 1e-9);
  EXPECT_NEAR(m.pitch_deg, -27.5, 1e-9);
  EXPECT_NEAR(m.roll_deg, 1.5, 1e-9);
  const AxisAngles same = interpolate_angles(a, a, at_s(0.0));
  EXPECT_DOUBLE_EQ(same.heading_deg, 10.0);
}

TEST(EncoderTrack, HeadingGoesThroughZeroTheShorterWayEitherDirection) {
  // clockwise through 360 -> 0
  const TimedAngles a{at_s(0.0), {359.0, 0.0, 0.0}};
  const TimedAngles b{at_s(0.02), {1.0, 0.0, 0.0}};
  EXPECT_NEAR(heading_gap_deg(interpolate_angles(a, b, at_s(0.01)).heading_deg, 0.0), 0.0, 1e-9);
  EXPECT_NEAR(interpolate_angles(a, b, at_s(0.005)).heading_deg, 359.5, 1e-9);
  EXPECT_NEAR(interpolate_angles(a, b, at_s(0.015)).heading_deg, 0.5, 1e-9);
  // counter-clockwise through 0 -> 360
  const TimedAngles c{at_s(0.0), {1.0, 0.0, 0.0}};
  const TimedAngles d{at_s(0.02), {359.0, 0.0, 0.0}};
  EXPECT_NEAR(interpolate_angles(c, d, at_s(0.005)).heading_deg, 0.5, 1e-9);
  EXPECT_NEAR(interpolate_angles(c, d, at_s(0.015)).heading_deg, 359.5, 1e-9);
  // never the long way round, and always in [0, 360)
  for (double f = 0.0; f <= 1.0; f += 0.05) {
    const double h = interpolate_angles(a, b, at_s(0.02 * f)).heading_deg;
    EXPECT_GE(h, 0.0);
    EXPECT_LT(h, 360.0);
    EXPECT_LE(heading_gap_deg(h, 0.0), 1.0 + 1e-9);
  }
}

// A table turning at a constant rate through several whole turns, in both directions, read at
// an irregular encoder rate: every time between the readings interpolates to the true attitude.
TEST(EncoderTrack, RecoversAConstantRateMotionThroughWholeTurns) {
  for (const double rate_deg_s : {20.0, -20.0, 7.5}) {
    SCOPED_TRACE(rate_deg_s);
    std::mt19937_64 rng(42);
    std::uniform_real_distribution<double> gap_s(0.005, 0.04);
    const auto truth = [&](double t) {
      return AxisAngles{calib::wrap_deg_360(350.0 + rate_deg_s * t), 30.0 - 2.0 * t, 0.0};
    };
    EncoderTrack track;
    double t = 0.0;
    while (t < 40.0) {  // 800 deg at 20 deg/s
      ASSERT_TRUE(track.add(TimedAngles{at_s(t), truth(t)}));
      t += gap_s(rng);
    }
    std::uniform_real_distribution<double> query_s(0.0, 39.9);
    for (int k = 0; k < 2000; ++k) {
      const double q = query_s(rng);
      const auto got = track.at(at_s(q));
      ASSERT_TRUE(got.has_value());
      EXPECT_NEAR(heading_gap_deg(got->heading_deg, truth(q).heading_deg), 0.0, 1e-6) << q;
      EXPECT_NEAR(got->pitch_deg, truth(q).pitch_deg, 1e-6);
      EXPECT_GE(got->heading_deg, 0.0);
      EXPECT_LT(got->heading_deg, 360.0);
    }
  }
}

// The truth of a sample is the attitude at its time of validity: with a latency, the attitude
// of that long before it arrived, which differs from the attitude at arrival by rate x latency.
TEST(EncoderTrack, TimeOfValidityIsTheReceiveTimeMinusTheLatency) {
  EXPECT_EQ(time_of_validity(at_s(1.0), 30ms), at_s(0.97));
  EXPECT_EQ(time_of_validity(at_s(1.0), std::chrono::duration<double>(0.0)), at_s(1.0));
  EncoderTrack track;
  for (int i = 0; i <= 100; ++i) track.add(TimedAngles{at_s(0.01 * i), {calib::wrap_deg_360(355.0 + 0.2 * i), 0, 0}});
  const Clock::time_point received = at_s(0.5);  // 20 deg/s: 365 -> 5 deg at receive
  const auto valid = track.at(time_of_validity(received, 30ms));
  ASSERT_TRUE(valid.has_value());
  EXPECT_NEAR(valid->heading_deg, 4.4, 1e-6);  // 0.6 deg (20 deg/s x 30 ms) earlier
}

TEST(EncoderTrack, NoTruthOutsideTheReadings) {
  EncoderTrack track;
  EXPECT_FALSE(track.at(at_s(0.0)).has_value());
  track.add(TimedAngles{at_s(1.0), {10.0, 0.0, 0.0}});
  ASSERT_TRUE(track.at(at_s(1.0)).has_value());
  EXPECT_DOUBLE_EQ(track.at(at_s(1.0))->heading_deg, 10.0);
  track.add(TimedAngles{at_s(2.0), {20.0, 0.0, 0.0}});
  EXPECT_FALSE(track.at(at_s(0.999)).has_value());  // never extrapolated, either side
  EXPECT_FALSE(track.at(at_s(2.001)).has_value());
  EXPECT_NEAR(track.at(at_s(2.0))->heading_deg, 20.0, 1e-12);
}

TEST(EncoderTrack, RefusesAnOlderReadingAndKeepsItsCapacity) {
  EncoderTrack track(3);
  EXPECT_TRUE(track.add(TimedAngles{at_s(1.0), {1.0, 0.0, 0.0}}));
  EXPECT_FALSE(track.add(TimedAngles{at_s(0.5), {9.0, 0.0, 0.0}}));
  EXPECT_EQ(track.size(), 1u);
  EXPECT_TRUE(track.add(TimedAngles{at_s(1.0), {1.0, 0.0, 0.0}}));  // the same time is not older
  for (int i = 2; i <= 5; ++i) EXPECT_TRUE(track.add(TimedAngles{at_s(i), {double(i), 0.0, 0.0}}));
  EXPECT_EQ(track.size(), 3u);
  EXPECT_EQ(track.readings().front().host_time, at_s(3.0));
  EXPECT_FALSE(track.at(at_s(2.5)).has_value());

  track.forget_before(at_s(4.5));  // keeps the reading at 4 s, which 4.5 s still needs
  EXPECT_EQ(track.size(), 2u);
  ASSERT_TRUE(track.at(at_s(4.5)).has_value());
  EXPECT_NEAR(track.at(at_s(4.5))->heading_deg, 4.5, 1e-9);
}

}  // namespace
}  // namespace compass::rig
