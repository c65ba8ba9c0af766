// The register blocks of the turntable's status and the encoder's reading, and their decoding
// into TableStatus and EncoderReading (modbus.hpp). Registers in, typed values out; no I/O, so
// that whatever a device answers can be decoded (and fuzzed) on its own.
#include <algorithm>
#include <initializer_list>
#include <utility>

#include "compass/drivers/modbus.hpp"

namespace compass::drivers {

namespace {

RegisterBlock block_of(std::initializer_list<std::pair<std::uint16_t, int>> fields) noexcept {
  int lo = 65536;
  int hi = 0;
  for (const auto& [address, width] : fields) {
    lo = std::min(lo, static_cast<int>(address));
    hi = std::max(hi, static_cast<int>(address) + width);
  }
  return {static_cast<std::uint16_t>(lo), hi - lo};
}

}  // namespace

RegisterBlock status_block(const TurntableRegisterMap& r) noexcept {
  return block_of({{r.status, 1}, {r.fault_code, 1}, {r.command_counter, 1}, {r.heading, 2}, {r.pitch, 2}, {r.roll, 2}});
}

RegisterBlock reading_block(const EncoderRegisterMap& r) noexcept {
  return block_of({{r.heading, 2}, {r.pitch, 2}, {r.roll, 2}, {r.status, 1}});
}

TableStatus decode_table_status(std::span<const std::uint16_t> regs, const TurntableRegisterMap& r) noexcept {
  const RegisterBlock block = status_block(r);
  const auto at = [&](std::uint16_t address) { return regs.data() + (address - block.first); };
  const std::uint16_t bits = *at(r.status);
  TableStatus s;
  s.homed = (bits & table_status_bit::homed) != 0;
  s.moving = (bits & table_status_bit::moving) != 0;
  s.in_position = (bits & table_status_bit::in_position) != 0;
  s.fault = (bits & table_status_bit::fault) != 0;
  s.estop = (bits & table_status_bit::estop) != 0;
  s.heartbeat_lost = (bits & table_status_bit::heartbeat_lost) != 0;
  s.fault_code = static_cast<TableFault>(*at(r.fault_code));
  s.command_counter = *at(r.command_counter);
  s.motor.heading_deg = wrap_deg_360(raw_to_angle(decode_i32(at(r.heading), r.word_order), r.angle_units_per_deg));
  s.motor.pitch_deg = raw_to_angle(decode_i32(at(r.pitch), r.word_order), r.angle_units_per_deg);
  s.motor.roll_deg = raw_to_angle(decode_i32(at(r.roll), r.word_order), r.angle_units_per_deg);
  return s;
}

EncoderReading decode_encoder_reading(std::span<const std::uint16_t> regs, const EncoderConfig& config) noexcept {
  const EncoderRegisterMap& r = config.registers;
  const RegisterBlock block = reading_block(r);
  const auto at = [&](std::uint16_t address) { return regs.data() + (address - block.first); };
  const std::uint32_t cpr = config.counts_per_rev;
  const std::uint32_t h = decode_u32(at(r.heading), r.word_order);
  const std::uint32_t p = decode_u32(at(r.pitch), r.word_order);
  const std::uint32_t q = decode_u32(at(r.roll), r.word_order);
  const std::uint16_t bits = *at(r.status);
  EncoderReading e;
  e.angles.heading_deg = counts_to_deg(h, cpr, config.zero_offset_deg.heading_deg);
  e.angles.pitch_deg = wrap_deg_pm180(counts_to_deg(p, cpr, config.zero_offset_deg.pitch_deg));
  e.angles.roll_deg = wrap_deg_pm180(counts_to_deg(q, cpr, config.zero_offset_deg.roll_deg));
  e.valid = (bits & encoder_status_bit::valid) != 0 && h < cpr && p < cpr && q < cpr;
  e.overspeed = (bits & encoder_status_bit::overspeed) != 0;
  e.battery_low = (bits & encoder_status_bit::battery_low) != 0;
  return e;
}

}  // namespace compass::drivers
