// Register codec: scaled integers and word order of the Modbus register map.
#include "compass/drivers/register_codec.hpp"

#include <algorithm>
#include <cmath>

namespace compass::drivers {

std::array<std::uint16_t, 2> encode_u32(std::uint32_t value, WordOrder order) noexcept {
  const auto high = static_cast<std::uint16_t>(value >> 16);
  const auto low = static_cast<std::uint16_t>(value & 0xFFFFu);
  if (order == WordOrder::high_word_first) return {high, low};
  return {low, high};
}

std::uint32_t decode_u32(const std::uint16_t* regs, WordOrder order) noexcept {
  const std::uint32_t first = regs[0];
  const std::uint32_t second = regs[1];
  if (order == WordOrder::high_word_first) return (first << 16) | second;
  return (second << 16) | first;
}

std::array<std::uint16_t, 2> encode_i32(std::int32_t value, WordOrder order) noexcept {
  return encode_u32(static_cast<std::uint32_t>(value), order);
}

std::int32_t decode_i32(const std::uint16_t* regs, WordOrder order) noexcept {
  return static_cast<std::int32_t>(decode_u32(regs, order));
}

double wrap_deg_360(double angle_deg) noexcept {
  double r = std::fmod(angle_deg, 360.0);
  if (r < 0.0) r += 360.0;
  if (r >= 360.0) r -= 360.0;  // -1e-17 + 360 rounds to 360
  return r;
}

double wrap_deg_pm180(double angle_deg) noexcept {
  double r = wrap_deg_360(angle_deg);
  if (r > 180.0) r -= 360.0;
  return r;
}

std::int32_t angle_to_raw(double angle_deg, double units_per_deg) noexcept {
  return static_cast<std::int32_t>(std::llround(angle_deg * units_per_deg));
}

double raw_to_angle(std::int32_t raw, double units_per_deg) noexcept {
  return static_cast<double>(raw) / units_per_deg;
}

std::int32_t heading_to_raw(double heading_deg, double units_per_deg) noexcept {
  // A scale below half a unit per turn has no turn to wrap in (and a % 0 would trap).
  const long long full_turn = std::max(1LL, std::llround(360.0 * units_per_deg));
  long long raw = std::llround(wrap_deg_360(heading_deg) * units_per_deg) % full_turn;
  if (raw < 0) raw += full_turn;
  return static_cast<std::int32_t>(raw);
}

double counts_to_deg(std::uint32_t counts, std::uint32_t counts_per_rev, double zero_offset_deg) noexcept {
  const double deg = static_cast<double>(counts % counts_per_rev) * 360.0 / static_cast<double>(counts_per_rev);
  return wrap_deg_360(deg - zero_offset_deg);
}

std::uint32_t deg_to_counts(double angle_deg, std::uint32_t counts_per_rev, double zero_offset_deg) noexcept {
  const double turns = wrap_deg_360(angle_deg + zero_offset_deg) / 360.0;
  const auto counts = static_cast<std::uint64_t>(std::llround(turns * static_cast<double>(counts_per_rev)));
  return static_cast<std::uint32_t>(counts % counts_per_rev);
}

std::uint16_t rate_to_raw(double rate_deg_per_s, double units_per_deg_per_s) noexcept {
  if (!(rate_deg_per_s > 0.0)) return 0;
  const double raw = std::round(rate_deg_per_s * units_per_deg_per_s);
  return static_cast<std::uint16_t>(std::clamp(raw, 0.0, 65535.0));
}

double raw_to_rate(std::uint16_t raw, double units_per_deg_per_s) noexcept {
  return static_cast<double>(raw) / units_per_deg_per_s;
}

}  // namespace compass::drivers
