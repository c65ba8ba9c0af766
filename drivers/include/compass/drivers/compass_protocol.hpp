// The compass sentence protocol (docs/serial-protocol.md) as pure functions.
//
// Bytes in: LineFramer cuts a byte stream into candidate sentences ("$BODY*HH", terminator
// removed), resynchronising on '$' and dropping overlong lines, binary bytes and stray
// garbage. Candidates in: decode_unit_sentence / decode_host_command check the checksum, the
// field count and every number, and give either a typed sentence or the reason it was
// dropped. Sentences out: the format_* functions build complete framed sentences
// ("$BODY*HH\r\n") for both directions. No I/O, no state beyond the framer's partial line;
// every function is thread-safe, a LineFramer instance is not.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include "compass/drivers/compass_unit.hpp"

namespace compass::drivers::protocol {

/// Longest line accepted, '$' to the end of the checksum (bytes). Longer lines are dropped.
inline constexpr std::size_t kMaxLineLength = 1024;
/// Significant digits of every number the host sends (printf "%.9g"): round-trips IEEE-754
/// single precision, which is what a unit stores, and is far below the calibration's accuracy.
inline constexpr int kNumberDigits = 9;
/// Read-back tolerance of calibration numbers, relative to the sent value: two float32 ULPs
/// (2 * 2^-23 ~ 2.4e-7), covering a unit that stores float32 and prints it back with >= 9 digits.
inline constexpr double kReadbackRelTolerance = 2.5e-7;
/// Absolute floor of that tolerance, for values that are zero or nearly so.
inline constexpr double kReadbackAbsTolerance = 1e-30;
inline constexpr std::size_t kCalibrationNumbers = 24;

/// Why a sentence was dropped; each maps onto one DropCounters field.
enum class DropReason {
  bad_checksum,
  bad_field_count,
  non_numeric,
  malformed,
  unexpected,
  implausible,  ///< a checksum-valid $CMPS with a value outside the PlausibilityLimits
};

const char* to_string(DropReason reason) noexcept;
void count_drop(DropCounters& counters, DropReason reason) noexcept;

// ---- primitives ----

/// XOR of the bytes of `body` (the bytes between '$' and '*').
std::uint8_t checksum(std::string_view body) noexcept;
/// "$" + body + "*HH\r\n", HH upper-case hex.
std::string frame(std::string_view body);
/// CRC-32/ISO-HDLC (IEEE 802.3, zlib's crc32): reflected polynomial 0xEDB88320, initial value
/// and final XOR 0xFFFFFFFF. crc32("123456789") == 0xCBF43926.
std::uint32_t crc32(std::string_view bytes) noexcept;
/// One number as the host sends it: printf("%.9g"), e.g. "1.00234567", "-3.5e-05".
std::string format_number(double value);
/// Parses a decimal number field: optional sign, digits, optional fraction and exponent;
/// surrounding spaces allowed. Rejects empty text, nan, inf, hex and trailing characters.
std::optional<double> parse_number(std::string_view text) noexcept;
/// Parses an unsigned decimal integer field (digits only, surrounding spaces allowed).
std::optional<std::uint64_t> parse_unsigned(std::string_view text) noexcept;

// ---- the 24 calibration numbers ----

/// Order on the wire: q00..q22 (row-major), bx, by, bz, u00..u22 (row-major), bax, bay, baz.
std::array<double, kCalibrationNumbers> calibration_to_numbers(const UnitCalibration& calibration) noexcept;
UnitCalibration calibration_from_numbers(const std::array<double, kCalibrationNumbers>& numbers) noexcept;
/// The numbers exactly as they appear in $CMD,CAL after "CAL,": format_number of each, joined
/// by ',' (no spaces). This text is what the CRC of $CMACK,CAL is computed over.
std::string calibration_numbers_text(const UnitCalibration& calibration);
/// CRC32 of calibration_numbers_text(calibration).
std::uint32_t calibration_crc32(const UnitCalibration& calibration);
/// True when `read_back` equals `sent` within the read-back tolerance, number by number.
/// `sent` should be the values as the unit parsed them (calibration_as_sent()).
bool calibration_matches(const UnitCalibration& sent, const UnitCalibration& read_back) noexcept;
/// The calibration after a round trip through format_number (what the unit receives).
UnitCalibration calibration_as_sent(const UnitCalibration& calibration);

// ---- host -> unit ----

std::string format_identify();                 ///< $CMD,ID
std::string format_set_rate(double rate_hz);   ///< $CMD,RATE,<hz>
std::string format_write_calibration(const UnitCalibration& calibration);  ///< $CMD,CAL,<24>
std::string format_read_calibration();         ///< $CMD,CAL?

// ---- unit -> host ----

struct RateAck {
  double rate_hz = 0.0;
};
struct CalibrationAck {
  std::uint32_t crc32 = 0;
};
struct CalibrationReport {
  UnitCalibration calibration;
  /// The text after "CMCAL," as received (for diagnostics).
  std::string numbers_text;
};
struct UnitError {
  std::string reason;
};
/// A sentence from the unit. CompassSample::host_time is left for the caller to set.
using UnitSentence = std::variant<CompassSample, UnitIdentity, RateAck, CalibrationAck, CalibrationReport, UnitError>;

struct DecodedUnitSentence {
  std::optional<UnitSentence> sentence;  ///< set when valid
  DropReason drop = DropReason::malformed;  ///< meaningful when !sentence
};

/// Decodes one candidate line ("$...*HH", no terminator) from the unit. A $CMPS whose values
/// are not all inside `limits` is dropped as implausible.
DecodedUnitSentence decode_unit_sentence(std::string_view line, const PlausibilityLimits& limits = {});

std::string format_sample(const CompassSample& sample);
std::string format_identity(const UnitIdentity& identity);
std::string format_rate_ack(double rate_hz);
std::string format_calibration_ack(std::uint32_t crc32);
/// $CMCAL with the numbers printed with `digits` significant digits.
std::string format_calibration_report(const std::array<double, kCalibrationNumbers>& numbers, int digits = kNumberDigits);
std::string format_error(std::string_view reason);

// ---- host commands, as a unit decodes them ----

struct IdentifyCommand {};
struct SetRateCommand {
  double rate_hz = 0.0;
};
struct WriteCalibrationCommand {
  std::array<double, kCalibrationNumbers> numbers{};
  std::string numbers_text;  ///< the bytes after "CAL," exactly as received (CRC input)
};
struct ReadCalibrationCommand {};
using HostCommand = std::variant<IdentifyCommand, SetRateCommand, WriteCalibrationCommand, ReadCalibrationCommand>;

struct DecodedHostCommand {
  std::optional<HostCommand> command;
  DropReason drop = DropReason::malformed;
  /// For a checksum-valid $CMD the unit does not understand: why (the $CMERR reason).
  std::string error;
};

DecodedHostCommand decode_host_command(std::string_view line);

// ---- framing ----

/// Cuts a byte stream into candidate sentence lines. A line starts at '$' and ends at '\n' or
/// '\r' (so "\r\n", "\n" and "\r" all terminate; empty lines are ignored). A '$' inside a line
/// starts a new line and the unfinished one is dropped as truncated. Bytes outside a line,
/// bytes other than printable ASCII inside one, and lines longer than max_line_length are
/// dropped; each dropped run counts once in malformed().
class LineFramer {
 public:
  explicit LineFramer(std::size_t max_line_length = kMaxLineLength);

  /// Appends every line completed by `bytes` to `lines` (without terminator).
  void feed(std::string_view bytes, std::vector<std::string>& lines);
  /// Forgets a partially received line without counting it.
  void reset() noexcept;
  std::uint64_t malformed() const noexcept { return malformed_; }

 private:
  enum class State { idle, garbage, line, bad_line };
  void drop_current() noexcept;

  std::size_t max_line_length_;
  State state_ = State::idle;
  std::string line_;
  std::uint64_t malformed_ = 0;
};

}  // namespace compass::drivers::protocol
