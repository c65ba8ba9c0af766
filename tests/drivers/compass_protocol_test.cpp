// The sentence codec and the line framer: every malformed form is dropped with the right
// reason, valid sentences decode to exactly what was sent.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "compass/drivers/compass_protocol.hpp"

namespace p = compass::drivers::protocol;
using compass::drivers::CompassSample;
using compass::drivers::UnitCalibration;
using compass::drivers::UnitIdentity;

namespace {

/// "$BODY*HH" without terminator, as the framer hands lines to the decoder.
std::string line_of(const std::string& body) {
  std::string framed = p::frame(body);
  return framed.substr(0, framed.size() - 2);
}

p::DropReason drop_of(const std::string& line) {
  const auto d = p::decode_unit_sentence(line);
  EXPECT_FALSE(d.sentence.has_value()) << line;
  return d.drop;
}

const std::string kSampleBody = "CMPS,42,123456,12.5000,-3.2500,40.0000,0.10000,-0.20000,-9.80000,25.50,";

UnitCalibration example_calibration() {
  UnitCalibration c;
  c.mag_matrix = {1.0123456789, -0.0123, 0.00456, 0.0111, 0.98765, -0.0222, 0.0033, 0.0044, 1.0333};
  c.mag_offset_uT = {12.345678, -23.456789, 5.4321e-3};
  c.accel_matrix = {1.01, 0.002, -0.003, 0.0, 0.99, 0.004, 0.0, 0.0, 1.002};
  c.accel_offset_mps2 = {0.05, -0.07, 0.0};
  return c;
}

std::vector<std::string> feed_all(p::LineFramer& framer, const std::string& bytes) {
  std::vector<std::string> lines;
  framer.feed(bytes, lines);
  return lines;
}

}  // namespace

TEST(CompassChecksum, IsXorOfBytesBetweenDollarAndStar) {
  EXPECT_EQ(p::checksum(""), 0);
  EXPECT_EQ(p::checksum("A"), 0x41);
  EXPECT_EQ(p::checksum("CMD,ID"), 'C' ^ 'M' ^ 'D' ^ ',' ^ 'I' ^ 'D');
  // A well-known NMEA sentence and its published checksum.
  EXPECT_EQ(p::checksum("GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,"), 0x76);
}

TEST(CompassChecksum, FrameAppendsUpperCaseHexAndCrLf) {
  EXPECT_EQ(p::frame("CMD,ID"), "$CMD,ID*" + std::string{"0123456789ABCDEF"[p::checksum("CMD,ID") >> 4]} +
                                    std::string{"0123456789ABCDEF"[p::checksum("CMD,ID") & 0xF]} + "\r\n");
  EXPECT_EQ(p::frame("A"), "$A*41\r\n");
}

TEST(CompassChecksum, AcceptsLowerCaseHex) {
  // A body whose checksum has hex letters, so that case matters.
  const std::string body = "CMID,Z,M,F";
  const auto sum = p::checksum(body);
  char hex[3];
  std::snprintf(hex, sizeof hex, "%02x", sum);
  ASSERT_TRUE(std::string(hex).find_first_of("abcdef") != std::string::npos) << hex;
  const auto d = p::decode_unit_sentence("$" + body + "*" + hex);
  ASSERT_TRUE(d.sentence.has_value());
  EXPECT_EQ(std::get<UnitIdentity>(*d.sentence).serial, "Z");
}

TEST(CompassCrc32, MatchesZlibCheckValues) {
  EXPECT_EQ(p::crc32("123456789"), 0xCBF43926U);
  EXPECT_EQ(p::crc32(""), 0x00000000U);
  EXPECT_EQ(p::crc32("The quick brown fox jumps over the lazy dog"), 0x414FA339U);
}

TEST(CompassCrc32, CalibrationCrcIsOverTheNumbersTextAsSent) {
  const auto c = example_calibration();
  const std::string text = p::calibration_numbers_text(c);
  EXPECT_EQ(p::format_write_calibration(c), p::frame("CMD,CAL," + text));
  EXPECT_EQ(p::calibration_crc32(c), p::crc32(text));
  EXPECT_EQ(text.substr(0, 11), "1.01234568,");  // %.9g
  EXPECT_EQ(std::count(text.begin(), text.end(), ','), 23);
}

TEST(CompassCrc32, DocumentedExampleMatchesZlib) {
  // docs/serial-protocol.md: identity matrices, zero offsets (value from zlib.crc32).
  UnitCalibration identity;
  identity.mag_matrix = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  identity.accel_matrix = identity.mag_matrix;
  EXPECT_EQ(p::calibration_numbers_text(identity), "1,0,0,0,1,0,0,0,1,0,0,0,1,0,0,0,1,0,0,0,1,0,0,0");
  EXPECT_EQ(p::format_write_calibration(identity), "$CMD,CAL,1,0,0,0,1,0,0,0,1,0,0,0,1,0,0,0,1,0,0,0,1,0,0,0*28\r\n");
  EXPECT_EQ(p::calibration_crc32(identity), 0xE649F721U);
  EXPECT_EQ(p::format_calibration_ack(0xE649F721U), p::frame("CMACK,CAL,E649F721"));
}

TEST(CompassNumbers, FormatRoundTripsNineSignificantDigits) {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> mantissa(-10.0, 10.0);
  std::uniform_int_distribution<int> exponent(-12, 6);
  for (int i = 0; i < 2000; ++i) {
    const double v = mantissa(rng) * std::pow(10.0, exponent(rng));
    const auto back = p::parse_number(p::format_number(v));
    ASSERT_TRUE(back.has_value()) << p::format_number(v);
    EXPECT_LE(std::fabs(*back - v), 5e-9 * std::fabs(v)) << p::format_number(v);
    // float32 storage on the unit stays within the read-back tolerance
    const double stored = static_cast<float>(*back);
    EXPECT_LE(std::fabs(stored - *back), p::kReadbackRelTolerance * std::fabs(*back));
  }
}

TEST(CompassNumbers, RejectsNonNumericForms) {
  for (const char* bad : {"", " ", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e", "1.2.3", "0x10", "abc",
                          "1,0", "--1", "+-1", "1e999", "-", ".", "1 2"}) {
    EXPECT_FALSE(p::parse_number(bad).has_value()) << '"' << bad << '"';
  }
  EXPECT_EQ(p::parse_number("1.5"), 1.5);
  EXPECT_EQ(p::parse_number("-2.5e-3"), -2.5e-3);
  EXPECT_EQ(p::parse_number("+3"), 3.0);
  EXPECT_EQ(p::parse_number(" 4.25 "), 4.25);
  EXPECT_EQ(p::parse_number(".5"), 0.5);
  EXPECT_FALSE(p::parse_unsigned("-1").has_value());
  EXPECT_FALSE(p::parse_unsigned("1.0").has_value());
  EXPECT_FALSE(p::parse_unsigned("99999999999999999999999").has_value());
  EXPECT_EQ(p::parse_unsigned("18446744073709551615"), 18446744073709551615ULL);
}

TEST(CompassDecode, ValidSampleDecodesEveryField) {
  const auto d = p::decode_unit_sentence(line_of(kSampleBody + "123.45"));
  ASSERT_TRUE(d.sentence.has_value());
  const auto& s = std::get<CompassSample>(*d.sentence);
  EXPECT_EQ(s.sequence, 42U);
  EXPECT_EQ(s.device_time_ms, 123456U);
  EXPECT_DOUBLE_EQ(s.mag_raw_uT[0], 12.5);
  EXPECT_DOUBLE_EQ(s.mag_raw_uT[1], -3.25);
  EXPECT_DOUBLE_EQ(s.mag_raw_uT[2], 40.0);
  EXPECT_DOUBLE_EQ(s.accel_raw_mps2[0], 0.1);
  EXPECT_DOUBLE_EQ(s.accel_raw_mps2[1], -0.2);
  EXPECT_DOUBLE_EQ(s.accel_raw_mps2[2], -9.8);
  EXPECT_DOUBLE_EQ(s.temperature_c, 25.5);
  ASSERT_TRUE(s.unit_heading_deg.has_value());
  EXPECT_DOUBLE_EQ(*s.unit_heading_deg, 123.45);
}

TEST(CompassDecode, EmptyHeadingMeansNoCalibration) {
  const auto d = p::decode_unit_sentence(line_of(kSampleBody));
  ASSERT_TRUE(d.sentence.has_value());
  EXPECT_FALSE(std::get<CompassSample>(*d.sentence).unit_heading_deg.has_value());
}

TEST(CompassDecode, FormatSampleRoundTrips) {
  CompassSample s;
  s.sequence = 7;
  s.device_time_ms = 99;
  s.mag_raw_uT = {1.2345, -2.5, 3.0};
  s.accel_raw_mps2 = {0.01234, -0.5, -9.80665};
  s.temperature_c = -5.25;
  s.unit_heading_deg = 359.99;
  const std::string framed = p::format_sample(s);
  const auto d = p::decode_unit_sentence(framed.substr(0, framed.size() - 2));
  ASSERT_TRUE(d.sentence.has_value());
  const auto& r = std::get<CompassSample>(*d.sentence);
  EXPECT_EQ(r.sequence, 7U);
  EXPECT_NEAR(r.mag_raw_uT[0], 1.2345, 1e-9);
  EXPECT_NEAR(r.accel_raw_mps2[2], -9.80665, 1e-9);
  EXPECT_NEAR(*r.unit_heading_deg, 359.99, 1e-9);
}

TEST(CompassDecode, BadChecksumIsDropped) {
  // Every value of the two hex digits, in upper and in lower case: exactly the right one is
  // accepted, whichever digit is wrong. (The XOR of printable ASCII is below 0x80, so the high
  // digit of a right checksum is 0..7; bodies whose low digit is a letter, so that case matters.)
  std::vector<std::string> bodies;
  for (int seq = 0; bodies.size() < 3 && seq < 100; ++seq) {
    const std::string body = "CMPS," + std::to_string(seq) + ",123456,12.5,-3.25,40,0.1,-0.2,-9.8,25.5,";
    if ((p::checksum(body) & 0xF) >= 10) bodies.push_back(body);
  }
  ASSERT_EQ(bodies.size(), 3U);
  for (const auto& body : bodies) {
    const unsigned right = p::checksum(body);
    for (unsigned value = 0; value < 256; ++value) {
      for (const char* format : {"%02X", "%02x"}) {
        char hex[3];
        std::snprintf(hex, sizeof hex, format, value);
        const std::string line = "$" + body + "*" + hex;
        const auto d = p::decode_unit_sentence(line);
        if (value == right) {
          EXPECT_TRUE(d.sentence.has_value()) << line;
        } else {
          EXPECT_FALSE(d.sentence.has_value()) << line;
          EXPECT_EQ(d.drop, p::DropReason::bad_checksum) << line;
        }
      }
    }
  }
  // A corrupted payload byte with the original checksum.
  std::string corrupted = line_of(kSampleBody);
  corrupted[10] = corrupted[10] == '1' ? '2' : '1';
  EXPECT_EQ(drop_of(corrupted), p::DropReason::bad_checksum);
}

TEST(CompassDecode, MissingOrShortChecksumIsMalformed) {
  EXPECT_EQ(drop_of("$" + kSampleBody), p::DropReason::malformed);          // no '*'
  EXPECT_EQ(drop_of(line_of(kSampleBody) + "7"), p::DropReason::malformed);  // three hex digits
  std::string one_digit = line_of(kSampleBody);
  one_digit.pop_back();
  EXPECT_EQ(drop_of(one_digit), p::DropReason::malformed);
  std::string not_hex = line_of(kSampleBody);
  not_hex.back() = 'G';
  EXPECT_EQ(drop_of(not_hex), p::DropReason::malformed);
  EXPECT_EQ(drop_of(kSampleBody), p::DropReason::malformed);  // no '$'
  EXPECT_EQ(drop_of("$*00"), p::DropReason::malformed);       // empty body
}

TEST(CompassDecode, WrongFieldCountIsDropped) {
  EXPECT_EQ(drop_of(line_of("CMPS,1,2,3,4,5,6,7,8,9")), p::DropReason::bad_field_count);        // short
  EXPECT_EQ(drop_of(line_of(kSampleBody + "1.0,2.0")), p::DropReason::bad_field_count);        // long
  EXPECT_EQ(drop_of(line_of("CMID,S,M")), p::DropReason::bad_field_count);
  EXPECT_EQ(drop_of(line_of("CMACK,RATE")), p::DropReason::bad_field_count);
  EXPECT_EQ(drop_of(line_of("CMACK,CAL,0000ABCD,1")), p::DropReason::bad_field_count);
  EXPECT_EQ(drop_of(line_of("CMCAL,1,2,3")), p::DropReason::bad_field_count);
}

TEST(CompassDecode, NonNumericFieldsAreDropped) {
  const std::vector<std::string> bad_fields = {"abc", "nan", "inf", "-inf", "NaN", "1.0x", "", " ", "0x1p3"};
  for (int field = 1; field <= 9; ++field) {
    for (const auto& bad : bad_fields) {
      std::vector<std::string> f = {"CMPS", "1", "2", "1.0", "2.0", "3.0", "0.1", "0.2", "-9.8", "25.0", ""};
      f[field] = bad;
      std::string body;
      for (std::size_t i = 0; i < f.size(); ++i) body += (i ? "," : "") + f[i];
      EXPECT_EQ(drop_of(line_of(body)), p::DropReason::non_numeric) << body;
    }
  }
  EXPECT_EQ(drop_of(line_of(kSampleBody + "nan")), p::DropReason::non_numeric);  // heading
  EXPECT_EQ(drop_of(line_of(kSampleBody + "north")), p::DropReason::non_numeric);
  EXPECT_EQ(drop_of(line_of("CMPS,-1,2,1,2,3,4,5,6,7,")), p::DropReason::non_numeric);   // negative seq
  EXPECT_EQ(drop_of(line_of("CMPS,1.5,2,1,2,3,4,5,6,7,")), p::DropReason::non_numeric);  // fractional seq
  EXPECT_EQ(drop_of(line_of("CMACK,CAL,XYZ12345")), p::DropReason::non_numeric);
  EXPECT_EQ(drop_of(line_of("CMACK,CAL,1234567")), p::DropReason::non_numeric);  // 7 digits
  EXPECT_EQ(drop_of(line_of("CMACK,RATE,fast")), p::DropReason::non_numeric);
  std::string cal = "CMCAL";
  for (int i = 0; i < 24; ++i) cal += i == 13 ? ",inf" : ",1";
  EXPECT_EQ(drop_of(line_of(cal)), p::DropReason::non_numeric);
}

std::string sample_body(const std::string& mag, const std::string& accel, const std::string& temperature,
                        const std::string& heading = "") {
  return "CMPS,1,2," + mag + "," + accel + "," + temperature + "," + heading;
}

TEST(CompassDecode, PhysicallyAbsurdValuesAreImplausible) {
  // Checksum-valid, numeric, and no real unit reads them.
  for (const std::string& body : {
           sample_body("1e30,2,3", "0.1,0.2,-9.8", "25"), sample_body("1,-1e30,3", "0.1,0.2,-9.8", "25"),
           sample_body("1,2,10000.01", "0.1,0.2,-9.8", "25"), sample_body("1,2,3", "-1e30,0.2,-9.8", "25"),
           sample_body("1,2,3", "0.1,1000.5,-9.8", "25"), sample_body("1,2,3", "0.1,0.2,-1000.5", "25"),
           sample_body("1,2,3", "0.1,0.2,-9.8", "1e300"), sample_body("1,2,3", "0.1,0.2,-9.8", "-100.5"),
           sample_body("1,2,3", "0.1,0.2,-9.8", "200.5"), sample_body("1,2,3", "0.1,0.2,-9.8", "25", "360.5"),
           sample_body("1,2,3", "0.1,0.2,-9.8", "25", "-1e30")}) {
    EXPECT_EQ(drop_of(line_of(body)), p::DropReason::implausible) << body;
  }
  // NaN and infinity as text, and a number too large for a double, are not numbers at all.
  for (const std::string& body : {sample_body("nan,2,3", "0.1,0.2,-9.8", "25"),
                                  sample_body("1,2,3", "inf,0.2,-9.8", "25"),
                                  sample_body("1,2,3", "0.1,0.2,-9.8", "-Infinity"),
                                  sample_body("1e400,2,3", "0.1,0.2,-9.8", "25")}) {
    EXPECT_EQ(drop_of(line_of(body)), p::DropReason::non_numeric) << body;
  }
  // The limits themselves are inside, as is anything a real unit reads.
  for (const std::string& body : {sample_body("10000,-10000,3", "1000,-1000,-9.8", "-100"),
                                  sample_body("-2500.5,4900,-60", "156.9,-156.9,0", "200", "-360"),
                                  sample_body("1,2,3", "0.1,0.2,-9.8", "25", "359.99")}) {
    EXPECT_TRUE(p::decode_unit_sentence(line_of(body)).sentence.has_value()) << body;
  }
  // Configured limits apply instead of the defaults.
  compass::drivers::PlausibilityLimits tight;
  tight.max_abs_mag_uT = 100.0;
  tight.max_abs_accel_mps2 = 20.0;
  tight.min_temperature_c = -40.0;
  tight.max_temperature_c = 85.0;
  const std::string ordinary = sample_body("60,-20,40", "0.1,0.2,-9.8", "25");
  EXPECT_TRUE(p::decode_unit_sentence(line_of(ordinary), tight).sentence.has_value());
  for (const std::string& body : {sample_body("100.1,-20,40", "0.1,0.2,-9.8", "25"),
                                  sample_body("60,-20,40", "0.1,20.1,-9.8", "25"),
                                  sample_body("60,-20,40", "0.1,0.2,-9.8", "-40.1"),
                                  sample_body("60,-20,40", "0.1,0.2,-9.8", "85.1")}) {
    const auto d = p::decode_unit_sentence(line_of(body), tight);
    EXPECT_FALSE(d.sentence.has_value()) << body;
    EXPECT_EQ(d.drop, p::DropReason::implausible) << body;
    EXPECT_TRUE(p::decode_unit_sentence(line_of(body)).sentence.has_value()) << body;  // the defaults take it
  }
  // What the simulated unit sends for its absurd-value fault is a whole sentence (300 digits).
  CompassSample absurd;
  absurd.temperature_c = 1e300;
  const std::string framed = p::format_sample(absurd);
  EXPECT_GT(framed.size(), 300U);
  EXPECT_EQ(drop_of(framed.substr(0, framed.size() - 2)), p::DropReason::implausible);
  compass::drivers::DropCounters counters;
  p::count_drop(counters, p::DropReason::implausible);
  EXPECT_EQ(counters.implausible, 1U);
  EXPECT_EQ(counters.total(), 1U);
  EXPECT_STREQ(p::to_string(p::DropReason::implausible), "implausible");
}

TEST(CompassDecode, UnknownSentencesAreUnexpected) {
  EXPECT_EQ(drop_of(line_of("GPGGA,1,2")), p::DropReason::unexpected);
  EXPECT_EQ(drop_of(line_of("CMACK,FOO,1")), p::DropReason::unexpected);
  EXPECT_EQ(drop_of(line_of("CMD,ID")), p::DropReason::unexpected);  // our own command echoed
}

TEST(CompassDecode, RepliesDecode) {
  auto id = p::decode_unit_sentence(line_of("CMID,SN-77,CMP-3A,2.0.1"));
  ASSERT_TRUE(id.sentence);
  EXPECT_EQ(std::get<UnitIdentity>(*id.sentence).serial, "SN-77");
  EXPECT_EQ(std::get<UnitIdentity>(*id.sentence).model, "CMP-3A");
  EXPECT_EQ(std::get<UnitIdentity>(*id.sentence).firmware, "2.0.1");
  EXPECT_EQ(drop_of(line_of("CMID,,M,F")), p::DropReason::malformed);

  auto rate = p::decode_unit_sentence(line_of("CMACK,RATE,25"));
  ASSERT_TRUE(rate.sentence);
  EXPECT_DOUBLE_EQ(std::get<p::RateAck>(*rate.sentence).rate_hz, 25.0);

  auto ack = p::decode_unit_sentence(line_of("CMACK,CAL,deadBEEF"));
  ASSERT_TRUE(ack.sentence);
  EXPECT_EQ(std::get<p::CalibrationAck>(*ack.sentence).crc32, 0xDEADBEEFU);

  auto err = p::decode_unit_sentence(line_of("CMERR,bad command, try again"));
  ASSERT_TRUE(err.sentence);
  EXPECT_EQ(std::get<p::UnitError>(*err.sentence).reason, "bad command, try again");

  const auto c = example_calibration();
  const std::string report = p::format_calibration_report(p::calibration_to_numbers(c), 17);
  auto cal = p::decode_unit_sentence(report.substr(0, report.size() - 2));
  ASSERT_TRUE(cal.sentence);
  const auto& back = std::get<p::CalibrationReport>(*cal.sentence).calibration;
  EXPECT_EQ(p::calibration_to_numbers(back), p::calibration_to_numbers(c));
}

TEST(CompassCalibration, ReadbackComparisonToleratesFloatStorageOnly) {
  const auto sent = p::calibration_as_sent(example_calibration());
  auto as_float = p::calibration_to_numbers(sent);
  for (double& v : as_float) v = static_cast<float>(v);
  EXPECT_TRUE(p::calibration_matches(sent, p::calibration_from_numbers(as_float)));
  EXPECT_TRUE(p::calibration_matches(sent, sent));
  for (std::size_t i = 0; i < p::kCalibrationNumbers; ++i) {
    auto wrong = p::calibration_to_numbers(sent);
    wrong[i] = wrong[i] * (1.0 + 1e-5) + 1e-6;
    EXPECT_FALSE(p::calibration_matches(sent, p::calibration_from_numbers(wrong))) << i;
  }
}

TEST(CompassHostCommands, UnitSideDecodesWhatTheHostFormats) {
  auto id = p::decode_host_command(p::format_identify().substr(0, p::format_identify().size() - 2));
  ASSERT_TRUE(id.command);
  EXPECT_TRUE(std::holds_alternative<p::IdentifyCommand>(*id.command));

  const std::string rate_text = p::format_set_rate(20);
  EXPECT_EQ(rate_text, p::frame("CMD,RATE,20"));
  auto rate = p::decode_host_command(rate_text.substr(0, rate_text.size() - 2));
  ASSERT_TRUE(rate.command);
  EXPECT_DOUBLE_EQ(std::get<p::SetRateCommand>(*rate.command).rate_hz, 20.0);

  const auto c = example_calibration();
  const std::string cal_text = p::format_write_calibration(c);
  auto cal = p::decode_host_command(cal_text.substr(0, cal_text.size() - 2));
  ASSERT_TRUE(cal.command);
  const auto& w = std::get<p::WriteCalibrationCommand>(*cal.command);
  EXPECT_EQ(w.numbers_text, p::calibration_numbers_text(c));
  EXPECT_EQ(p::crc32(w.numbers_text), p::calibration_crc32(c));

  EXPECT_EQ(p::format_read_calibration(), p::frame("CMD,CAL?"));
  auto bad = p::decode_host_command(line_of("CMD,FLY"));
  EXPECT_FALSE(bad.command);
  EXPECT_FALSE(bad.error.empty());
}

TEST(LineFramer, SplitsSentencesAcrossArbitraryReads) {
  std::string stream;
  for (int i = 0; i < 20; ++i) stream += p::frame("CMACK,RATE," + std::to_string(i));
  for (std::size_t chunk = 1; chunk <= 13; ++chunk) {
    p::LineFramer framer;
    std::vector<std::string> lines;
    for (std::size_t at = 0; at < stream.size(); at += chunk) framer.feed(std::string_view(stream).substr(at, chunk), lines);
    ASSERT_EQ(lines.size(), 20U) << chunk;
    for (int i = 0; i < 20; ++i) {
      const auto d = p::decode_unit_sentence(lines[i]);
      ASSERT_TRUE(d.sentence) << lines[i];
      EXPECT_DOUBLE_EQ(std::get<p::RateAck>(*d.sentence).rate_hz, i);
    }
    EXPECT_EQ(framer.malformed(), 0U);
  }
}

TEST(LineFramer, ToleratesLfOnlyAndCrOnlyTerminators) {
  p::LineFramer framer;
  const auto lines = feed_all(framer, "$A*41\n$A*41\r$A*41\r\n\r\n\n");
  ASSERT_EQ(lines.size(), 3U);
  for (const auto& l : lines) EXPECT_EQ(l, "$A*41");
  EXPECT_EQ(framer.malformed(), 0U);
}

TEST(LineFramer, ResynchronisesOnDollarAfterGarbageAndTruncation) {
  p::LineFramer framer;
  // garbage, a truncated sentence, then a good one; binary bytes in between
  std::string bytes = "xx\x01\xff junk";
  bytes += "$CMPS,1,2,3";
  bytes += p::frame("A");
  bytes += std::string("\x00\x80\x7f", 3);
  bytes += p::frame("A");
  const auto lines = feed_all(framer, bytes);
  ASSERT_EQ(lines.size(), 2U);
  EXPECT_EQ(lines[0], "$A*41");
  EXPECT_EQ(lines[1], "$A*41");
  EXPECT_EQ(framer.malformed(), 3U);  // garbage run, truncated line, binary run
}

TEST(LineFramer, DropsBinaryInsideALine) {
  p::LineFramer framer;
  const auto lines = feed_all(framer, std::string("$CMPS,1,\x02,3*00\r\n", 16) + p::frame("A"));
  ASSERT_EQ(lines.size(), 1U);
  EXPECT_EQ(lines[0], "$A*41");
  EXPECT_EQ(framer.malformed(), 1U);
}

TEST(LineFramer, DropsOverlongLinesAndRecovers) {
  p::LineFramer framer(64);
  std::string bytes = "$" + std::string(200, 'A') + "*00\r\n" + p::frame("A");
  auto lines = feed_all(framer, bytes);
  ASSERT_EQ(lines.size(), 1U);
  EXPECT_EQ(lines[0], "$A*41");
  EXPECT_EQ(framer.malformed(), 1U);
  // the default limit still takes the longest legitimate sentence
  p::LineFramer normal;
  auto numbers = p::calibration_to_numbers({});
  for (double& v : numbers) v = -1.23456789012345678e-300;
  const std::string longest = p::format_calibration_report(numbers, 17);
  lines = feed_all(normal, longest);
  ASSERT_EQ(lines.size(), 1U);
  EXPECT_TRUE(p::decode_unit_sentence(lines[0]).sentence.has_value());
}

TEST(LineFramer, RandomGarbageNeverYieldsAnInvalidSentence) {
  // Property: whatever bytes arrive, every line the framer and decoder accept is one of the
  // sentences that were actually sent.
  std::mt19937_64 rng(11);
  const std::string good = p::frame(kSampleBody + "10.00");
  const std::string good_line = good.substr(0, good.size() - 2);
  for (int trial = 0; trial < 200; ++trial) {
    std::string bytes;
    int sent = 0;
    for (int k = 0; k < 30; ++k) {
      const int what = std::uniform_int_distribution<int>(0, 3)(rng);
      if (what == 0) {
        bytes += good;
        ++sent;
      } else if (what == 1) {
        const int n = std::uniform_int_distribution<int>(1, 40)(rng);
        for (int i = 0; i < n; ++i) bytes += static_cast<char>(std::uniform_int_distribution<int>(0, 255)(rng));
      } else if (what == 2) {
        bytes += good.substr(0, std::uniform_int_distribution<std::size_t>(1, good.size() - 3)(rng));
      } else {
        std::string flipped = good;
        flipped[std::uniform_int_distribution<std::size_t>(1, good.size() - 5)(rng)] ^= 0x04;
        bytes += flipped;
      }
    }
    p::LineFramer framer;
    std::vector<std::string> lines;
    for (std::size_t at = 0; at < bytes.size(); at += 7) framer.feed(std::string_view(bytes).substr(at, 7), lines);
    int accepted = 0;
    for (const auto& l : lines) {
      const auto d = p::decode_unit_sentence(l);
      if (!d.sentence) continue;
      ++accepted;
      ASSERT_TRUE(std::holds_alternative<CompassSample>(*d.sentence));
      const auto& s = std::get<CompassSample>(*d.sentence);
      EXPECT_EQ(s.sequence, 42U);
      EXPECT_DOUBLE_EQ(s.mag_raw_uT[0], 12.5);
      EXPECT_DOUBLE_EQ(*s.unit_heading_deg, 10.0);
    }
    EXPECT_LE(accepted, sent);
  }
}
