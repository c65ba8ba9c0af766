#include "compass/db/error.hpp"

namespace compass::db {

const char* to_string(DbErrorKind kind) noexcept {
  switch (kind) {
    case DbErrorKind::sqlite: return "sqlite";
    case DbErrorKind::not_a_database: return "not_a_database";
    case DbErrorKind::foreign_database: return "foreign_database";
    case DbErrorKind::schema_too_new: return "schema_too_new";
    case DbErrorKind::damaged: return "damaged";
    case DbErrorKind::read_only: return "read_only";
    case DbErrorKind::not_found: return "not_found";
    case DbErrorKind::duplicate_position: return "duplicate_position";
    case DbErrorKind::duplicate_record: return "duplicate_record";
    case DbErrorKind::invalid_state: return "invalid_state";
    case DbErrorKind::invalid_argument: return "invalid_argument";
  }
  return "unknown";
}

namespace {

/// Length of the valid UTF-8 sequence (no overlongs, surrogates or code points beyond
/// U+10FFFF) starting at text[i], 0 if there is none.
std::size_t utf8_sequence(std::string_view text, std::size_t i) {
  const auto byte = [&](std::size_t k) { return static_cast<unsigned char>(text[k]); };
  const unsigned char b = byte(i);
  std::size_t n = 0;
  unsigned char lo = 0x80, hi = 0xBF;  // allowed range of the second byte
  if (b >= 0xC2 && b <= 0xDF) {
    n = 2;
  } else if (b >= 0xE0 && b <= 0xEF) {
    n = 3;
    if (b == 0xE0) lo = 0xA0;
    if (b == 0xED) hi = 0x9F;
  } else if (b >= 0xF0 && b <= 0xF4) {
    n = 4;
    if (b == 0xF0) lo = 0x90;
    if (b == 0xF4) hi = 0x8F;
  } else {
    return 0;
  }
  if (i + n > text.size()) return 0;
  if (byte(i + 1) < lo || byte(i + 1) > hi) return 0;
  for (std::size_t k = 2; k < n; ++k)
    if (byte(i + k) < 0x80 || byte(i + k) > 0xBF) return 0;
  // C1 control characters (U+0080..U+009F) are not printable either.
  if (n == 2 && b == 0xC2 && byte(i + 1) < 0xA0) return 0;
  return n;
}

}  // namespace

std::string printable_one_line(std::string_view text) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out;
  out.reserve(text.size());
  for (std::size_t i = 0; i < text.size();) {
    const auto c = static_cast<unsigned char>(text[i]);
    if (c >= 0x20 && c < 0x7F) {
      out.push_back(static_cast<char>(c));
      ++i;
    } else if (c == '\n' || c == '\r' || c == '\t') {
      out += c == '\n' ? "\\n" : c == '\r' ? "\\r" : "\\t";
      ++i;
    } else if (const std::size_t n = c >= 0x80 ? utf8_sequence(text, i) : 0; n > 0) {
      out.append(text.substr(i, n));
      i += n;
    } else {
      out += "\\x";
      out.push_back(kHex[c >> 4]);
      out.push_back(kHex[c & 0xF]);
      ++i;
    }
  }
  return out;
}

DbError::DbError(DbErrorKind kind, const std::string& message, int sqlite_code)
    : std::runtime_error(printable_one_line(message)), kind_(kind), sqlite_code_(sqlite_code) {}

}  // namespace compass::db
