// Encoding and decoding of the compass sentences (compass_protocol.hpp).
#include "compass/drivers/compass_protocol.hpp"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdio>

namespace compass::drivers::protocol {

namespace {

constexpr char kHexDigits[] = "0123456789ABCDEF";

int hex_value(char c) noexcept {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

std::string_view trim_spaces(std::string_view text) noexcept {
  while (!text.empty() && text.front() == ' ') text.remove_prefix(1);
  while (!text.empty() && text.back() == ' ') text.remove_suffix(1);
  return text;
}

std::vector<std::string_view> split_fields(std::string_view body) {
  std::vector<std::string_view> fields;
  std::size_t start = 0;
  for (;;) {
    const std::size_t comma = body.find(',', start);
    if (comma == std::string_view::npos) {
      fields.push_back(body.substr(start));
      return fields;
    }
    fields.push_back(body.substr(start, comma - start));
    start = comma + 1;
  }
}

/// The body of a checksum-valid line, or the reason the line is not one.
struct Unframed {
  std::string_view body;
  std::optional<DropReason> drop;
};

Unframed unframe(std::string_view line) noexcept {
  if (line.size() < 4 || line.front() != '$') return {{}, DropReason::malformed};
  const std::size_t star = line.find('*');
  if (star == std::string_view::npos || line.size() != star + 3) return {{}, DropReason::malformed};
  const int hi = hex_value(line[star + 1]);
  const int lo = hex_value(line[star + 2]);
  if (hi < 0 || lo < 0) return {{}, DropReason::malformed};
  const std::string_view body = line.substr(1, star - 1);
  if (body.empty()) return {{}, DropReason::malformed};
  if (checksum(body) != static_cast<std::uint8_t>(hi * 16 + lo)) return {body, DropReason::bad_checksum};
  return {body, std::nullopt};
}

bool parse_hex32(std::string_view text, std::uint32_t& value) noexcept {
  text = trim_spaces(text);
  if (text.size() != 8) return false;
  std::uint32_t v = 0;
  for (char c : text) {
    const int d = hex_value(c);
    if (d < 0) return false;
    v = (v << 4) | static_cast<std::uint32_t>(d);
  }
  value = v;
  return true;
}

std::string join_numbers(const double* numbers, std::size_t count, int digits) {
  std::string text;
  for (std::size_t i = 0; i < count; ++i) {
    if (i) text += ',';
    char buffer[40];
    std::snprintf(buffer, sizeof buffer, "%.*g", digits, numbers[i]);
    text += buffer;
  }
  return text;
}

/// Parses fields[first, first + count) as finite numbers.
template <std::size_t N>
bool parse_numbers(const std::vector<std::string_view>& fields, std::size_t first, std::array<double, N>& out) {
  for (std::size_t i = 0; i < N; ++i) {
    const auto value = parse_number(fields[first + i]);
    if (!value) return false;
    out[i] = *value;
  }
  return true;
}

DecodedUnitSentence dropped(DropReason reason) { return {std::nullopt, reason}; }
DecodedUnitSentence decoded(UnitSentence sentence) { return {std::move(sentence), DropReason::malformed}; }

}  // namespace

const char* to_string(DropReason reason) noexcept {
  switch (reason) {
    case DropReason::bad_checksum: return "bad_checksum";
    case DropReason::bad_field_count: return "bad_field_count";
    case DropReason::non_numeric: return "non_numeric";
    case DropReason::malformed: return "malformed";
    case DropReason::unexpected: return "unexpected";
    case DropReason::implausible: return "implausible";
  }
  return "unknown";
}

void count_drop(DropCounters& counters, DropReason reason) noexcept {
  switch (reason) {
    case DropReason::bad_checksum: ++counters.bad_checksum; break;
    case DropReason::bad_field_count: ++counters.bad_field_count; break;
    case DropReason::non_numeric: ++counters.non_numeric; break;
    case DropReason::malformed: ++counters.malformed; break;
    case DropReason::unexpected: ++counters.unexpected; break;
    case DropReason::implausible: ++counters.implausible; break;
  }
}

std::uint8_t checksum(std::string_view body) noexcept {
  std::uint8_t sum = 0;
  for (char c : body) sum ^= static_cast<std::uint8_t>(c);
  return sum;
}

std::string frame(std::string_view body) {
  const std::uint8_t sum = checksum(body);
  std::string out;
  out.reserve(body.size() + 6);
  out += '$';
  out += body;
  out += '*';
  out += kHexDigits[sum >> 4];
  out += kHexDigits[sum & 0x0F];
  out += "\r\n";
  return out;
}

std::uint32_t crc32(std::string_view bytes) noexcept {
  static const auto table = [] {
    std::array<std::uint32_t, 256> t{};
    for (std::uint32_t i = 0; i < 256; ++i) {
      std::uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1U) ? (0xEDB88320U ^ (c >> 1)) : (c >> 1);
      t[i] = c;
    }
    return t;
  }();
  std::uint32_t crc = 0xFFFFFFFFU;
  for (char ch : bytes) crc = table[(crc ^ static_cast<std::uint8_t>(ch)) & 0xFFU] ^ (crc >> 8);
  return crc ^ 0xFFFFFFFFU;
}

std::string format_number(double value) { return join_numbers(&value, 1, kNumberDigits); }

std::optional<double> parse_number(std::string_view text) noexcept {
  text = trim_spaces(text);
  if (!text.empty() && text.front() == '+') {
    text.remove_prefix(1);
    if (!text.empty() && text.front() == '-') return std::nullopt;
  }
  if (text.empty()) return std::nullopt;
  // from_chars would also take "nan", "inf" and "infinity": only digits, sign, '.' and an
  // exponent are numbers on this wire.
  const char first = text.front() == '-' && text.size() > 1 ? text[1] : text.front();
  if (!((first >= '0' && first <= '9') || first == '.')) return std::nullopt;
  double value = 0.0;
  const auto [end, ec] = std::from_chars(text.data(), text.data() + text.size(), value, std::chars_format::general);
  if (ec != std::errc{} || end != text.data() + text.size() || !std::isfinite(value)) return std::nullopt;
  return value;
}

std::optional<std::uint64_t> parse_unsigned(std::string_view text) noexcept {
  text = trim_spaces(text);
  if (text.empty() || text.front() < '0' || text.front() > '9') return std::nullopt;
  std::uint64_t value = 0;
  const auto [end, ec] = std::from_chars(text.data(), text.data() + text.size(), value, 10);
  if (ec != std::errc{} || end != text.data() + text.size()) return std::nullopt;
  return value;
}

std::array<double, kCalibrationNumbers> calibration_to_numbers(const UnitCalibration& c) noexcept {
  std::array<double, kCalibrationNumbers> n{};
  std::size_t k = 0;
  for (double v : c.mag_matrix) n[k++] = v;
  for (double v : c.mag_offset_uT) n[k++] = v;
  for (double v : c.accel_matrix) n[k++] = v;
  for (double v : c.accel_offset_mps2) n[k++] = v;
  return n;
}

UnitCalibration calibration_from_numbers(const std::array<double, kCalibrationNumbers>& n) noexcept {
  UnitCalibration c;
  std::size_t k = 0;
  for (double& v : c.mag_matrix) v = n[k++];
  for (double& v : c.mag_offset_uT) v = n[k++];
  for (double& v : c.accel_matrix) v = n[k++];
  for (double& v : c.accel_offset_mps2) v = n[k++];
  return c;
}

std::string calibration_numbers_text(const UnitCalibration& calibration) {
  const auto numbers = calibration_to_numbers(calibration);
  return join_numbers(numbers.data(), numbers.size(), kNumberDigits);
}

std::uint32_t calibration_crc32(const UnitCalibration& calibration) {
  return crc32(calibration_numbers_text(calibration));
}

UnitCalibration calibration_as_sent(const UnitCalibration& calibration) {
  auto numbers = calibration_to_numbers(calibration);
  for (double& v : numbers) v = parse_number(format_number(v)).value_or(v);
  return calibration_from_numbers(numbers);
}

bool calibration_matches(const UnitCalibration& sent, const UnitCalibration& read_back) noexcept {
  const auto a = calibration_to_numbers(sent);
  const auto b = calibration_to_numbers(read_back);
  for (std::size_t i = 0; i < a.size(); ++i) {
    const double tolerance = std::max(kReadbackRelTolerance * std::fabs(a[i]), kReadbackAbsTolerance);
    if (!(std::fabs(a[i] - b[i]) <= tolerance)) return false;
  }
  return true;
}

std::string format_identify() { return frame("CMD,ID"); }

std::string format_set_rate(double rate_hz) { return frame("CMD,RATE," + format_number(rate_hz)); }

std::string format_write_calibration(const UnitCalibration& calibration) {
  return frame("CMD,CAL," + calibration_numbers_text(calibration));
}

std::string format_read_calibration() { return frame("CMD,CAL?"); }

DecodedUnitSentence decode_unit_sentence(std::string_view line, const PlausibilityLimits& limits) {
  const Unframed u = unframe(line);
  if (u.drop) return dropped(*u.drop);
  const auto fields = split_fields(u.body);
  const std::string_view name = fields[0];

  if (name == "CMPS") {
    if (fields.size() != 11) return dropped(DropReason::bad_field_count);
    CompassSample s;
    const auto seq = parse_unsigned(fields[1]);
    const auto t_ms = parse_unsigned(fields[2]);
    std::array<double, 7> v{};
    if (!seq || !t_ms) return dropped(DropReason::non_numeric);
    for (std::size_t i = 0; i < v.size(); ++i) {
      const auto x = parse_number(fields[3 + i]);
      if (!x) return dropped(DropReason::non_numeric);
      v[i] = *x;
    }
    const std::string_view heading = trim_spaces(fields[10]);
    if (!heading.empty()) {
      const auto h = parse_number(heading);
      if (!h) return dropped(DropReason::non_numeric);
      s.unit_heading_deg = *h;
    }
    s.sequence = *seq;
    s.device_time_ms = *t_ms;
    s.mag_raw_uT = {v[0], v[1], v[2]};
    s.accel_raw_mps2 = {v[3], v[4], v[5]};
    s.temperature_c = v[6];
    if (!limits.accepts(s)) return dropped(DropReason::implausible);
    return decoded(s);
  }
  if (name == "CMID") {
    if (fields.size() != 4) return dropped(DropReason::bad_field_count);
    if (trim_spaces(fields[1]).empty()) return dropped(DropReason::malformed);
    return decoded(UnitIdentity{std::string(fields[1]), std::string(fields[2]), std::string(fields[3])});
  }
  if (name == "CMACK") {
    if (fields.size() < 2) return dropped(DropReason::bad_field_count);
    if (fields[1] == "RATE") {
      if (fields.size() != 3) return dropped(DropReason::bad_field_count);
      const auto hz = parse_number(fields[2]);
      if (!hz) return dropped(DropReason::non_numeric);
      return decoded(RateAck{*hz});
    }
    if (fields[1] == "CAL") {
      if (fields.size() != 3) return dropped(DropReason::bad_field_count);
      std::uint32_t crc = 0;
      if (!parse_hex32(fields[2], crc)) return dropped(DropReason::non_numeric);
      return decoded(CalibrationAck{crc});
    }
    return dropped(DropReason::unexpected);
  }
  if (name == "CMCAL") {
    if (fields.size() != 1 + kCalibrationNumbers) return dropped(DropReason::bad_field_count);
    std::array<double, kCalibrationNumbers> numbers{};
    if (!parse_numbers(fields, 1, numbers)) return dropped(DropReason::non_numeric);
    return decoded(CalibrationReport{calibration_from_numbers(numbers), std::string(u.body.substr(6))});
  }
  if (name == "CMERR") {
    const std::string_view reason = fields.size() > 1 ? u.body.substr(6) : std::string_view{};
    return decoded(UnitError{std::string(reason)});
  }
  return dropped(DropReason::unexpected);
}

std::string format_sample(const CompassSample& s) {
  // %f prints every integer digit: an absurd value (1e300, from the simulator's fault) is 300
  // characters, so the text is measured before it is written.
  const auto print = [](const char* format, auto... values) {
    const int n = std::snprintf(nullptr, 0, format, values...);
    std::string text(n > 0 ? static_cast<std::size_t>(n) : 0, '\0');
    if (n > 0) std::snprintf(text.data(), text.size() + 1, format, values...);
    return text;
  };
  std::string body = print("CMPS,%llu,%llu,%.4f,%.4f,%.4f,%.5f,%.5f,%.5f,%.2f,",
                           static_cast<unsigned long long>(s.sequence),
                           static_cast<unsigned long long>(s.device_time_ms), s.mag_raw_uT[0], s.mag_raw_uT[1],
                           s.mag_raw_uT[2], s.accel_raw_mps2[0], s.accel_raw_mps2[1], s.accel_raw_mps2[2],
                           s.temperature_c);
  if (s.unit_heading_deg) body += print("%.2f", *s.unit_heading_deg);
  return frame(body);
}

std::string format_identity(const UnitIdentity& id) {
  return frame("CMID," + id.serial + "," + id.model + "," + id.firmware);
}

std::string format_rate_ack(double rate_hz) { return frame("CMACK,RATE," + format_number(rate_hz)); }

std::string format_calibration_ack(std::uint32_t crc) {
  char buffer[16];
  std::snprintf(buffer, sizeof buffer, "%08X", static_cast<unsigned>(crc));
  return frame(std::string("CMACK,CAL,") + buffer);
}

std::string format_calibration_report(const std::array<double, kCalibrationNumbers>& numbers, int digits) {
  return frame("CMCAL," + join_numbers(numbers.data(), numbers.size(), digits));
}

std::string format_error(std::string_view reason) { return frame("CMERR," + std::string(reason)); }

DecodedHostCommand decode_host_command(std::string_view line) {
  DecodedHostCommand out;
  const Unframed u = unframe(line);
  if (u.drop) {
    out.drop = *u.drop;
    return out;
  }
  const auto fields = split_fields(u.body);
  if (fields[0] != "CMD") {
    out.drop = DropReason::unexpected;
    out.error = "unknown sentence " + std::string(fields[0]);
    return out;
  }
  if (fields.size() < 2) {
    out.drop = DropReason::bad_field_count;
    out.error = "missing command";
    return out;
  }
  const std::string_view verb = fields[1];
  if (verb == "ID" && fields.size() == 2) {
    out.command = IdentifyCommand{};
  } else if (verb == "CAL?" && fields.size() == 2) {
    out.command = ReadCalibrationCommand{};
  } else if (verb == "RATE") {
    const auto hz = fields.size() == 3 ? parse_number(fields[2]) : std::nullopt;
    if (fields.size() != 3) {
      out.drop = DropReason::bad_field_count;
      out.error = "RATE needs one value";
    } else if (!hz || *hz < 0.0) {
      out.drop = DropReason::non_numeric;
      out.error = "bad rate";
    } else {
      out.command = SetRateCommand{*hz};
    }
  } else if (verb == "CAL") {
    WriteCalibrationCommand cal;
    if (fields.size() != 2 + kCalibrationNumbers) {
      out.drop = DropReason::bad_field_count;
      out.error = "CAL needs 24 numbers";
    } else if (!parse_numbers(fields, 2, cal.numbers)) {
      out.drop = DropReason::non_numeric;
      out.error = "CAL number not numeric";
    } else {
      cal.numbers_text = std::string(u.body.substr(8));
      out.command = std::move(cal);
    }
  } else {
    out.drop = DropReason::unexpected;
    out.error = "unknown command " + std::string(verb);
  }
  return out;
}

LineFramer::LineFramer(std::size_t max_line_length) : max_line_length_(max_line_length) {}

void LineFramer::reset() noexcept {
  state_ = State::idle;
  line_.clear();
}

void LineFramer::drop_current() noexcept {
  ++malformed_;
  line_.clear();
}

void LineFramer::feed(std::string_view bytes, std::vector<std::string>& lines) {
  for (const char c : bytes) {
    const bool newline = c == '\n' || c == '\r';
    if (c == '$') {
      if (state_ != State::idle) drop_current();
      line_.assign(1, '$');
      state_ = State::line;
      continue;
    }
    switch (state_) {
      case State::idle:
        if (!newline) state_ = State::garbage;
        break;
      case State::garbage:
      case State::bad_line:
        if (newline) {
          drop_current();
          state_ = State::idle;
        }
        break;
      case State::line:
        if (newline) {
          lines.push_back(std::move(line_));
          line_.clear();
          state_ = State::idle;
        } else if (c < 0x20 || c > 0x7E || line_.size() >= max_line_length_) {
          line_.clear();
          state_ = State::bad_line;
        } else {
          line_ += c;
        }
        break;
    }
  }
}

}  // namespace compass::drivers::protocol

namespace compass::drivers {

bool PlausibilityLimits::accepts(const CompassSample& s) const noexcept {
  // written so that a NaN anywhere (in a value or a limit) is refused
  for (double m : s.mag_raw_uT) {
    if (!(std::fabs(m) <= max_abs_mag_uT)) return false;
  }
  for (double a : s.accel_raw_mps2) {
    if (!(std::fabs(a) <= max_abs_accel_mps2)) return false;
  }
  if (!(s.temperature_c >= min_temperature_c && s.temperature_c <= max_temperature_c)) return false;
  return !s.unit_heading_deg || std::fabs(*s.unit_heading_deg) <= kMaxAbsHeadingDeg;
}

}  // namespace compass::drivers
