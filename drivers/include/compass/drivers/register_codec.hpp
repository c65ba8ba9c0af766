// Register codec: between the 16-bit registers of the Modbus register map and angles in
// degrees (docs/modbus.md).
//
// 32-bit values span two consecutive registers; WordOrder says which holds the high word
// (high-word-first is the default of the map). Angles are scaled integers: `units_per_deg`
// raw units per degree (1000 = millidegrees, the default). Encoder positions are single-turn
// counts in [0, counts_per_rev) with 0 at the axis zero; the driver subtracts a zero offset and
// maps heading to [0, 360) and pitch/roll to (-180, 180].
//
// Thread safety: pure functions.
#pragma once

#include <array>
#include <cstdint>

namespace compass::drivers {

enum class WordOrder {
  high_word_first,  ///< register n holds bits 31..16 (the map's default)
  low_word_first,   ///< register n holds bits 15..0
};

inline constexpr double kMillidegPerDeg = 1000.0;
inline constexpr std::uint32_t kDefaultCountsPerRev = 1u << 22;

/// Splits a 32-bit value into two registers in the given word order.
std::array<std::uint16_t, 2> encode_u32(std::uint32_t value, WordOrder order) noexcept;
/// Joins two registers (regs[0] at the lower address) into a 32-bit value.
std::uint32_t decode_u32(const std::uint16_t* regs, WordOrder order) noexcept;
std::array<std::uint16_t, 2> encode_i32(std::int32_t value, WordOrder order) noexcept;
std::int32_t decode_i32(const std::uint16_t* regs, WordOrder order) noexcept;

/// Wraps into [0, 360).
double wrap_deg_360(double angle_deg) noexcept;
/// Wraps into (-180, 180].
double wrap_deg_pm180(double angle_deg) noexcept;

/// A signed angle as scaled raw units, rounded to nearest. Precondition: the result fits int32.
std::int32_t angle_to_raw(double angle_deg, double units_per_deg = kMillidegPerDeg) noexcept;
double raw_to_angle(std::int32_t raw, double units_per_deg = kMillidegPerDeg) noexcept;
/// A heading setpoint wrapped into [0, 360 * units_per_deg) raw units (after rounding, so that
/// 359.9999 deg becomes 0, never 360000).
std::int32_t heading_to_raw(double heading_deg, double units_per_deg = kMillidegPerDeg) noexcept;

/// Single-turn encoder counts to an axis angle in [0, 360): counts * 360 / counts_per_rev minus
/// zero_offset_deg, wrapped.
double counts_to_deg(std::uint32_t counts, std::uint32_t counts_per_rev, double zero_offset_deg) noexcept;
/// Inverse of counts_to_deg (rounded to the nearest count, wrapped into [0, counts_per_rev)).
std::uint32_t deg_to_counts(double angle_deg, std::uint32_t counts_per_rev, double zero_offset_deg) noexcept;

/// Max rate register (0.1 deg/s by default) from deg/s; clamped into [0, 65535].
std::uint16_t rate_to_raw(double rate_deg_per_s, double units_per_deg_per_s = 10.0) noexcept;
double raw_to_rate(std::uint16_t raw, double units_per_deg_per_s = 10.0) noexcept;

}  // namespace compass::drivers
