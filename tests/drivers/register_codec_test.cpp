// Register codec: word orders, signed angles, heading wrap, encoder counts to degrees.
#include "compass/drivers/register_codec.hpp"

#include <gtest/gtest.h>

#include <random>

namespace compass::drivers {
namespace {

TEST(RegisterCodec, HighWordFirstPutsMostSignificantRegisterFirst) {
  const auto regs = encode_u32(0x12345678u, WordOrder::high_word_first);
  EXPECT_EQ(regs[0], 0x1234);
  EXPECT_EQ(regs[1], 0x5678);
  EXPECT_EQ(decode_u32(regs.data(), WordOrder::high_word_first), 0x12345678u);
}

TEST(RegisterCodec, LowWordFirstSwapsTheRegisters) {
  const auto regs = encode_u32(0x12345678u, WordOrder::low_word_first);
  EXPECT_EQ(regs[0], 0x5678);
  EXPECT_EQ(regs[1], 0x1234);
  EXPECT_EQ(decode_u32(regs.data(), WordOrder::low_word_first), 0x12345678u);
  // read with the wrong order, the value is garbage: the order matters
  EXPECT_EQ(decode_u32(regs.data(), WordOrder::high_word_first), 0x56781234u);
}

TEST(RegisterCodec, NegativeAnglesRoundTripInBothOrders) {
  for (WordOrder order : {WordOrder::high_word_first, WordOrder::low_word_first}) {
    const auto regs = encode_i32(angle_to_raw(-30.0), order);
    EXPECT_EQ(decode_i32(regs.data(), order), -30000);
    EXPECT_DOUBLE_EQ(raw_to_angle(decode_i32(regs.data(), order)), -30.0);
  }
  // -30000 = 0xFFFF8AD0
  const auto regs = encode_i32(-30000, WordOrder::high_word_first);
  EXPECT_EQ(regs[0], 0xFFFF);
  EXPECT_EQ(regs[1], 0x8AD0);
}

TEST(RegisterCodec, RandomValuesRoundTrip) {
  std::mt19937 rng(42);
  std::uniform_int_distribution<std::int32_t> dist(INT32_MIN, INT32_MAX);
  for (int i = 0; i < 1000; ++i) {
    const std::int32_t v = dist(rng);
    for (WordOrder order : {WordOrder::high_word_first, WordOrder::low_word_first}) {
      ASSERT_EQ(decode_i32(encode_i32(v, order).data(), order), v);
    }
  }
}

TEST(RegisterCodec, AngleScaleRoundsToNearestUnit) {
  EXPECT_EQ(angle_to_raw(12.3456), 12346);
  EXPECT_EQ(angle_to_raw(-12.3454), -12345);
  EXPECT_EQ(angle_to_raw(1.5, 100.0), 150);  // centidegrees
  EXPECT_DOUBLE_EQ(raw_to_angle(150, 100.0), 1.5);
}

TEST(RegisterCodec, HeadingSetpointWrapsIntoOneTurn) {
  EXPECT_EQ(heading_to_raw(0.0), 0);
  EXPECT_EQ(heading_to_raw(360.0), 0);
  EXPECT_EQ(heading_to_raw(370.5), 10500);
  EXPECT_EQ(heading_to_raw(-90.0), 270000);
  EXPECT_EQ(heading_to_raw(-720.001), 359999);
  EXPECT_EQ(heading_to_raw(359.9996), 0);  // rounds up to a full turn: 0, never 360000
  EXPECT_EQ(heading_to_raw(359.9994), 359999);
  for (double h = -1000.0; h < 1000.0; h += 0.37) {
    const std::int32_t raw = heading_to_raw(h);
    ASSERT_GE(raw, 0);
    ASSERT_LT(raw, 360000);
  }
}

TEST(RegisterCodec, WrapsAnglesIntoTheirRanges) {
  EXPECT_DOUBLE_EQ(wrap_deg_360(-10.0), 350.0);
  EXPECT_DOUBLE_EQ(wrap_deg_360(720.0), 0.0);
  EXPECT_LT(wrap_deg_360(-1e-15), 360.0);
  EXPECT_DOUBLE_EQ(wrap_deg_pm180(180.0), 180.0);
  EXPECT_DOUBLE_EQ(wrap_deg_pm180(-180.0), 180.0);
  EXPECT_DOUBLE_EQ(wrap_deg_pm180(190.0), -170.0);
  EXPECT_DOUBLE_EQ(wrap_deg_pm180(330.0), -30.0);
}

TEST(RegisterCodec, EncoderCountsToDegrees) {
  const std::uint32_t cpr = kDefaultCountsPerRev;
  EXPECT_DOUBLE_EQ(counts_to_deg(0, cpr, 0.0), 0.0);
  EXPECT_DOUBLE_EQ(counts_to_deg(cpr / 4, cpr, 0.0), 90.0);
  EXPECT_DOUBLE_EQ(counts_to_deg(cpr / 2, cpr, 0.0), 180.0);
  // other resolutions
  EXPECT_DOUBLE_EQ(counts_to_deg(1000, 4000, 0.0), 90.0);
  EXPECT_DOUBLE_EQ(counts_to_deg(1, 360, 0.0), 1.0);
}

TEST(RegisterCodec, ZeroOffsetIsSubtractedAndWrapped) {
  const std::uint32_t cpr = 3600;
  EXPECT_DOUBLE_EQ(counts_to_deg(100, cpr, 10.0), 0.0);   // 10 deg counts, offset 10
  EXPECT_DOUBLE_EQ(counts_to_deg(0, cpr, 10.0), 350.0);   // below the offset wraps
  EXPECT_DOUBLE_EQ(counts_to_deg(50, cpr, -5.0), 10.0);
}

TEST(RegisterCodec, PitchBelowZeroReadsAsAnUpperCountAndMapsBackNegative) {
  const std::uint32_t cpr = kDefaultCountsPerRev;
  const std::uint32_t counts = deg_to_counts(-30.0, cpr, 0.0);
  EXPECT_GT(counts, cpr / 2);  // 330 deg
  EXPECT_NEAR(counts_to_deg(counts, cpr, 0.0), 330.0, 1e-4);
  EXPECT_NEAR(wrap_deg_pm180(counts_to_deg(counts, cpr, 0.0)), -30.0, 1e-4);
}

TEST(RegisterCodec, CountsRoundTripWithinOneCount) {
  const std::uint32_t cpr = kDefaultCountsPerRev;
  const double count_deg = 360.0 / cpr;
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> angle(-179.9, 359.9);
  std::uniform_real_distribution<double> offset(-20.0, 20.0);
  for (int i = 0; i < 2000; ++i) {
    const double a = angle(rng);
    const double z = offset(rng);
    const double back = counts_to_deg(deg_to_counts(a, cpr, z), cpr, z);
    ASSERT_LT(std::abs(wrap_deg_pm180(back - a)), count_deg) << a << " offset " << z;
  }
  EXPECT_EQ(deg_to_counts(360.0 - count_deg / 4, cpr, 0.0), 0u);  // rounds to a full turn -> 0
}

TEST(RegisterCodec, RateRegisterInTenthsOfDegreePerSecond) {
  EXPECT_EQ(rate_to_raw(12.34), 123);
  EXPECT_EQ(rate_to_raw(0.0), 0);
  EXPECT_EQ(rate_to_raw(-5.0), 0);
  EXPECT_EQ(rate_to_raw(1e9), 65535);
  EXPECT_DOUBLE_EQ(raw_to_rate(123), 12.3);
}

}  // namespace
}  // namespace compass::drivers
