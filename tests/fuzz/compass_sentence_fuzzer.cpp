// Fuzz target: the compass unit's sentence protocol (drivers/compass_protocol.hpp) on any bytes
// a serial line can deliver.
//
// The input is a byte stream as read from the port. It is framed twice, in one piece and in
// pieces whose sizes come from the input itself: the lines must not depend on where the reads
// ended. Every line is decoded as a unit sentence and as a host command; what decodes must be
// what the protocol allows (finite numbers inside the plausibility limits, fields without
// separators) and must decode the same after being formatted again.
#include <cmath>
#include <cstdint>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include "compass/drivers/compass_protocol.hpp"
#include "fuzz_check.hpp"

namespace {

using namespace compass::drivers;
using compass::fuzz::check;

bool near(double a, double b, double decimals_tolerance) {
  return std::fabs(a - b) <= decimals_tolerance + 1e-12 * std::max(std::fabs(a), std::fabs(b));
}

/// The only characters a number field may hold once parse_number accepted it.
bool number_characters_only(std::string_view text) {
  for (char c : text) {
    if (!((c >= '0' && c <= '9') || c == '+' || c == '-' || c == '.' || c == 'e' || c == 'E' || c == ' ')) return false;
  }
  return true;
}

std::vector<std::string> frame_all(std::string_view bytes) {
  protocol::LineFramer framer;
  std::vector<std::string> lines;
  framer.feed(bytes, lines);
  return lines;
}

std::optional<protocol::UnitSentence> decode_one(const std::string& framed) {
  const auto lines = frame_all(framed);
  check(lines.size() == 1, "a formatted sentence frames as one line", framed);
  return protocol::decode_unit_sentence(lines[0]).sentence;
}

void check_sample(const CompassSample& s, const std::string& line) {
  const PlausibilityLimits limits;
  check(limits.accepts(s), "a decoded sample is inside the plausibility limits", line);
  for (int i = 0; i < 3; ++i) {
    check(std::isfinite(s.mag_raw_uT[i]) && std::isfinite(s.accel_raw_mps2[i]), "finite sample", line);
  }
  const auto again = decode_one(protocol::format_sample(s));
  check(again.has_value() && std::holds_alternative<CompassSample>(*again), "a formatted sample decodes", line);
  const auto& t = std::get<CompassSample>(*again);
  check(t.sequence == s.sequence && t.device_time_ms == s.device_time_ms, "sequence and time survive", line);
  for (int i = 0; i < 3; ++i) {
    check(near(t.mag_raw_uT[i], s.mag_raw_uT[i], 0.6e-4), "mag survives formatting", line);
    check(near(t.accel_raw_mps2[i], s.accel_raw_mps2[i], 0.6e-5), "accel survives formatting", line);
  }
  check(near(t.temperature_c, s.temperature_c, 0.006), "temperature survives formatting", line);
  check(t.unit_heading_deg.has_value() == s.unit_heading_deg.has_value(), "heading presence survives", line);
  if (s.unit_heading_deg) check(near(*t.unit_heading_deg, *s.unit_heading_deg, 0.006), "heading survives", line);
}

void check_numbers_round_trip(const std::array<double, protocol::kCalibrationNumbers>& numbers, const std::string& line) {
  for (double v : numbers) check(std::isfinite(v), "finite calibration number", line);
  const UnitCalibration c = protocol::calibration_from_numbers(numbers);
  const auto again = decode_one(protocol::format_calibration_report(numbers));
  check(again.has_value() && std::holds_alternative<protocol::CalibrationReport>(*again), "a report decodes", line);
  check(protocol::calibration_matches(protocol::calibration_as_sent(c),
                                      std::get<protocol::CalibrationReport>(*again).calibration),
        "calibration numbers survive formatting", line);
}

void check_unit_sentence(const std::string& line) {
  const auto decoded = protocol::decode_unit_sentence(line);
  if (!decoded.sentence) return;
  const protocol::UnitSentence& u = *decoded.sentence;
  if (const auto* s = std::get_if<CompassSample>(&u)) {
    check_sample(*s, line);
  } else if (const auto* id = std::get_if<UnitIdentity>(&u)) {
    for (const std::string* f : {&id->serial, &id->model, &id->firmware}) {
      check(f->find_first_of(",*$\r\n") == std::string::npos, "identity fields hold no separator", line);
    }
    const auto again = decode_one(protocol::format_identity(*id));
    check(again.has_value() && std::holds_alternative<UnitIdentity>(*again), "an identity decodes", line);
    check(std::get<UnitIdentity>(*again).serial == id->serial, "the serial survives", line);
  } else if (const auto* r = std::get_if<protocol::RateAck>(&u)) {
    check(std::isfinite(r->rate_hz), "finite rate", line);
  } else if (const auto* cal = std::get_if<protocol::CalibrationReport>(&u)) {
    check_numbers_round_trip(protocol::calibration_to_numbers(cal->calibration), line);
  }
}

void check_host_command(const std::string& line) {
  const auto decoded = protocol::decode_host_command(line);
  if (!decoded.command) {
    check(decoded.error.find_first_of("\r\n") == std::string::npos, "a $CMERR reason is one line", decoded.error);
    return;
  }
  if (const auto* rate = std::get_if<protocol::SetRateCommand>(&*decoded.command)) {
    check(std::isfinite(rate->rate_hz) && rate->rate_hz >= 0.0, "a rate is finite and not negative", line);
  } else if (const auto* cal = std::get_if<protocol::WriteCalibrationCommand>(&*decoded.command)) {
    check_numbers_round_trip(cal->numbers, line);
    const auto numbers = protocol::calibration_from_numbers(cal->numbers);
    const auto framed = frame_all(protocol::format_write_calibration(numbers));
    const auto again = protocol::decode_host_command(framed.at(0));
    check(again.command && std::holds_alternative<protocol::WriteCalibrationCommand>(*again.command),
          "a formatted $CMD,CAL decodes", line);
  }
}

void check_fields(std::string_view line) {
  std::size_t start = 0;
  for (;;) {
    const std::size_t comma = line.find_first_of(",*", start);
    const std::string_view field = line.substr(start, comma == std::string_view::npos ? line.size() - start : comma - start);
    if (const auto v = protocol::parse_number(field)) {
      check(std::isfinite(*v), "parse_number gives a finite value", field);
      check(number_characters_only(field), "parse_number accepts decimal numbers only", field);
    }
    if (protocol::parse_unsigned(field)) {
      check(field.find_first_not_of("0123456789 ") == std::string_view::npos, "parse_unsigned accepts digits only", field);
    }
    if (comma == std::string_view::npos) break;
    start = comma + 1;
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string_view bytes(reinterpret_cast<const char*>(data), size);

  protocol::LineFramer whole;
  std::vector<std::string> lines;
  whole.feed(bytes, lines);

  // The same stream in reads of 1..16 bytes, the sizes taken from the stream itself.
  protocol::LineFramer pieces;
  std::vector<std::string> lines_in_pieces;
  for (std::size_t at = 0, k = 0; at < size; ++k) {
    const std::size_t n = std::min<std::size_t>(size - at, 1 + (data[k % size] & 0x0F));
    pieces.feed(bytes.substr(at, n), lines_in_pieces);
    at += n;
  }
  check(lines == lines_in_pieces, "the lines do not depend on how the stream was read");
  check(whole.malformed() == pieces.malformed(), "the malformed count does not depend on how the stream was read");

  for (const std::string& line : lines) {
    check(!line.empty() && line.front() == '$', "a line starts with '$'", line);
    check(line.size() <= protocol::kMaxLineLength, "a line is at most kMaxLineLength long", line);
    for (char c : line) check(c >= 0x20 && c <= 0x7e, "a line is printable ASCII", line);
    check_fields(line);
    check_unit_sentence(line);
    check_host_command(line);
  }
  // The raw input as one candidate line too (what a caller might hand over unframed).
  (void)protocol::decode_unit_sentence(bytes);
  (void)protocol::decode_host_command(bytes);
  return 0;
}
