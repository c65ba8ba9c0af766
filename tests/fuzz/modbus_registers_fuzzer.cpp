// Fuzz target: the Modbus register decoding of the turntable's status and the encoder's
// reading (drivers/modbus.hpp, drivers/register_codec.hpp), for any register map the
// configuration allows and any register values a device (or a garbled link) can answer.
//
// Input: a map (register addresses, word order, angle scale, counts per revolution, zero
// offsets) and then the register values. What comes out must be in range whatever the input
// (heading in [0, 360), pitch and roll in (-180, 180] for the encoder, finite motor angles), a
// valid reading must be the counts it came from, and the scaled 32-bit values must survive a
// round trip in both word orders.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include "compass/drivers/modbus.hpp"
#include "compass/drivers/register_codec.hpp"
#include "fuzz_check.hpp"

namespace {

using namespace compass::drivers;
using compass::fuzz::check;

/// Takes bytes off the front of the input; zeros once it is used up.
class Bytes {
 public:
  Bytes(const std::uint8_t* data, std::size_t size) : data_(data), size_(size) {}
  std::uint8_t u8() { return at_ < size_ ? data_[at_++] : 0; }
  std::uint16_t u16() { return static_cast<std::uint16_t>((u8() << 8) | u8()); }
  std::uint32_t u32() { return (static_cast<std::uint32_t>(u16()) << 16) | u16(); }
  double f64() {
    std::uint64_t bits = (static_cast<std::uint64_t>(u32()) << 32) | u32();
    double v = 0.0;
    std::memcpy(&v, &bits, sizeof v);
    return v;
  }
  /// A value in [lo, hi] from the next 4 bytes.
  double in_range(double lo, double hi) { return lo + (hi - lo) * (static_cast<double>(u32()) / 4294967295.0); }

 private:
  const std::uint8_t* data_;
  std::size_t size_;
  std::size_t at_ = 0;
};

WordOrder order_of(std::uint8_t b) { return (b & 1) ? WordOrder::low_word_first : WordOrder::high_word_first; }

std::string describe(double v) { return std::to_string(v); }

void check_codec(Bytes& in) {
  const std::uint32_t u = in.u32();
  for (WordOrder order : {WordOrder::high_word_first, WordOrder::low_word_first}) {
    const auto regs = encode_u32(u, order);
    check(decode_u32(regs.data(), order) == u, "u32 round trip");
    const auto s = static_cast<std::int32_t>(u);
    check(decode_i32(encode_i32(s, order).data(), order) == s, "i32 round trip");
  }
  const double x = in.f64();
  if (std::isfinite(x)) {
    const double w = wrap_deg_360(x);
    check(w >= 0.0 && w < 360.0, "wrap_deg_360 in [0, 360)", describe(x));
    const double p = wrap_deg_pm180(x);
    check(p > -180.0 && p <= 180.0, "wrap_deg_pm180 in (-180, 180]", describe(x));
  }
  // A setpoint as the driver sends it: any finite heading, pitch/roll within +-180 deg, with
  // any scale the configuration accepts.
  const double units = in.in_range(1e-3, 5.9e6);
  if (std::isfinite(x)) {
    const std::int32_t raw = heading_to_raw(x, units);
    check(raw >= 0 && raw < std::max(1LL, std::llround(360.0 * units)), "heading setpoint in [0, 360 deg)", describe(x));
  }
  const double pitch = in.in_range(-180.0, 180.0);
  const double back = raw_to_angle(angle_to_raw(pitch, units), units);
  check(std::fabs(back - pitch) <= 0.5 / units + 1e-9, "pitch setpoint round trip", describe(pitch));
  const double rate = in.f64();
  const std::uint16_t r = rate_to_raw(rate);
  if (!(rate > 0.0)) check(r == 0, "a rate that is not positive is 0");
}

void check_table_status(Bytes& in) {
  TurntableRegisterMap map;
  map.status = in.u8() & 0x3F;
  map.fault_code = in.u8() & 0x3F;
  map.command_counter = in.u8() & 0x3F;
  map.heading = in.u8() & 0x3F;
  map.pitch = in.u8() & 0x3F;
  map.roll = in.u8() & 0x3F;
  map.word_order = order_of(in.u8());
  map.angle_units_per_deg = in.in_range(1e-3, 5.9e6);
  const RegisterBlock block = status_block(map);
  check(block.count >= 2 && block.count <= 66, "the status block covers the map");
  std::vector<std::uint16_t> regs(static_cast<std::size_t>(block.count));
  for (auto& r : regs) r = in.u16();
  const TableStatus s = decode_table_status(regs, map);
  check(s.motor.heading_deg >= 0.0 && s.motor.heading_deg < 360.0, "motor heading in [0, 360)");
  check(std::isfinite(s.motor.pitch_deg) && std::isfinite(s.motor.roll_deg), "finite motor angles");
  const std::uint16_t bits = regs[map.status - block.first];
  check(s.fault == ((bits & table_status_bit::fault) != 0) && s.estop == ((bits & table_status_bit::estop) != 0),
        "fault and e-stop bits as read");
  check(static_cast<std::uint16_t>(s.fault_code) == regs[map.fault_code - block.first], "the fault code as read");
}

void check_encoder(Bytes& in) {
  EncoderConfig config;
  EncoderRegisterMap& map = config.registers;
  map.heading = in.u8() & 0x3F;
  map.pitch = in.u8() & 0x3F;
  map.roll = in.u8() & 0x3F;
  map.status = in.u8() & 0x3F;
  map.word_order = order_of(in.u8());
  config.counts_per_rev = std::max<std::uint32_t>(2, in.u32());
  config.zero_offset_deg = {in.in_range(-360.0, 360.0), in.in_range(-360.0, 360.0), in.in_range(-360.0, 360.0)};
  const RegisterBlock block = reading_block(map);
  check(block.count >= 2 && block.count <= 65, "the encoder block covers the map");
  std::vector<std::uint16_t> regs(static_cast<std::size_t>(block.count));
  for (auto& r : regs) r = in.u16();
  const EncoderReading e = decode_encoder_reading(regs, config);
  check(e.angles.heading_deg >= 0.0 && e.angles.heading_deg < 360.0, "encoder heading in [0, 360)");
  check(e.angles.pitch_deg > -180.0 && e.angles.pitch_deg <= 180.0, "encoder pitch in (-180, 180]");
  check(e.angles.roll_deg > -180.0 && e.angles.roll_deg <= 180.0, "encoder roll in (-180, 180]");
  const auto counts = [&](std::uint16_t address) { return decode_u32(regs.data() + (address - block.first), map.word_order); };
  const std::uint16_t bits = regs[map.status - block.first];
  if (!e.valid) return;
  check((bits & encoder_status_bit::valid) != 0, "valid only with the valid bit");
  const std::uint32_t cpr = config.counts_per_rev;
  const double offsets[3] = {config.zero_offset_deg.heading_deg, config.zero_offset_deg.pitch_deg,
                             config.zero_offset_deg.roll_deg};
  const double angles[3] = {e.angles.heading_deg, e.angles.pitch_deg, e.angles.roll_deg};
  const std::uint16_t addresses[3] = {map.heading, map.pitch, map.roll};
  for (int k = 0; k < 3; ++k) {
    const std::uint32_t c = counts(addresses[k]);
    check(c < cpr, "valid only with counts below counts_per_rev");
    // Back to counts: the same count, give or take the rounding of one count (circularly).
    const std::uint32_t back = deg_to_counts(angles[k], cpr, offsets[k]);
    check(back < cpr, "deg_to_counts below counts_per_rev");
    const std::uint32_t diff = back > c ? back - c : c - back;
    const std::uint32_t circular = std::min(diff, cpr - diff);
    // One count is 360 / cpr deg; doubles hold the angle to ~1e-13 deg, so a huge cpr may
    // lose a few counts in the angle: the bound is the double's resolution in counts.
    const double tolerance = 1.0 + static_cast<double>(cpr) * 1e-14;
    check(static_cast<double>(circular) <= tolerance, "counts -> degrees -> counts", std::to_string(c) + " -> " + std::to_string(back));
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  Bytes in(data, size);
  check_codec(in);
  check_table_status(in);
  check_encoder(in);
  return 0;
}
