// Reading the simulator's TOML file with the strict reader of config/toml_reader.hpp.
#include "sim_config.hpp"

#include <random>
#include <string>

#include "compass/calib/sensor_model.hpp"
#include "config/toml_reader.hpp"

namespace compass::rig {

namespace {

using config::TomlDocument;
using config::TomlSection;
using drivers::sim::SimRigConfig;

constexpr double kBig = 1e9;

void read_axis(TomlSection s, drivers::sim::AxisDynamics& a) {
  a.max_rate_deg_per_s = s.get_double("max_rate_deg_per_s", a.max_rate_deg_per_s, 1e-3, 1000.0);
  a.accel_deg_per_s2 = s.get_double("accel_deg_per_s2", a.accel_deg_per_s2, 1e-3, 1e5);
  a.natural_frequency_hz = s.get_double("natural_frequency_hz", a.natural_frequency_hz, 0.1, 50.0);
  a.damping_ratio = s.get_double("damping_ratio", a.damping_ratio, 0.05, 10.0);
  a.following_error_limit_deg = s.get_double("following_error_limit_deg", a.following_error_limit_deg, 1e-3, 360.0);
  a.in_position_tolerance_deg = s.get_double("in_position_tolerance_deg", a.in_position_tolerance_deg, 1e-6, 10.0);
  a.motor_offset_deg = s.get_double("motor_offset_deg", a.motor_offset_deg, -360.0, 360.0);
  s.check_unknown();
}

drivers::AxisAngles read_angles(TomlSection& s, std::string_view key, const drivers::AxisAngles& def, double lo,
                                double hi) {
  const auto v = s.get_double_array(key, {def.heading_deg, def.pitch_deg, def.roll_deg}, lo, hi);
  if (v.size() != 3) s.fail(key, "expected [heading, pitch, roll] (3 numbers), got " + std::to_string(v.size()));
  return {v[0], v[1], v[2]};
}

drivers::WordOrder read_word_order(TomlSection& s, drivers::WordOrder def) {
  const bool low = s.get_choice("word_order", def == drivers::WordOrder::low_word_first ? "low_first" : "high_first",
                                {"high_first", "low_first"}) == "low_first";
  return low ? drivers::WordOrder::low_word_first : drivers::WordOrder::high_word_first;
}

void read(TomlDocument& doc, SimRigConfig& c) {
  {
    TomlSection s = doc.section("sim");
    c.world.time_scale = s.get_double("time_scale", c.world.time_scale, 1e-3, 1e4);
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("server");
    c.server.host = s.get_string("host", c.server.host);
    c.server.port = static_cast<std::uint16_t>(s.get_int("port", c.server.port, 0, 65535));
    c.server.turntable_unit_id = static_cast<int>(s.get_int("turntable_unit_id", c.server.turntable_unit_id, 0, 247));
    c.server.encoder_unit_id = static_cast<int>(s.get_int("encoder_unit_id", c.server.encoder_unit_id, 0, 247));
    if (c.server.turntable_unit_id == c.server.encoder_unit_id)
      s.fail("encoder_unit_id", "must differ from turntable_unit_id");
    const auto order = read_word_order(s, c.server.turntable_registers.word_order);
    c.server.turntable_registers.word_order = order;
    c.server.encoder_registers.word_order = order;
    c.server.max_connections = static_cast<int>(s.get_int("max_connections", c.server.max_connections, 1, 1024));
    c.server.idle_timeout_ms = static_cast<int>(s.get_int("idle_timeout_ms", c.server.idle_timeout_ms, 0, 86'400'000));
    auto& rtu = c.server.rtu;
    rtu.enabled = s.get_choice("transport", rtu.enabled ? "rtu" : "tcp", {"tcp", "rtu"}) == "rtu";  // TCP always runs
    rtu.link_path = s.get_string("rtu_link", rtu.link_path);
    rtu.baud = static_cast<int>(s.get_int("rtu_baud", rtu.baud, 50, 4'000'000));
    rtu.parity = s.get_choice("rtu_parity", std::string(1, rtu.parity), {"N", "E", "O"})[0];
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("table");
    auto& w = c.world;
    w.has_roll_axis = s.get_bool("has_roll_axis", w.has_roll_axis);
    w.start_homed = s.get_bool("start_homed", w.start_homed);
    w.start_angles = read_angles(s, "start_deg", w.start_angles, -360.0, 360.0);
    w.heartbeat_timeout_ms = static_cast<int>(s.get_int("heartbeat_timeout_ms", w.heartbeat_timeout_ms, 0, 3'600'000));
    w.command_latency_ms = static_cast<int>(s.get_int("command_latency_ms", w.command_latency_ms, 0, 60'000));
    w.in_position_dwell_ms = static_cast<int>(s.get_int("in_position_dwell_ms", w.in_position_dwell_ms, 0, 60'000));
    w.travel.pitch_min_deg = s.get_double("pitch_min_deg", w.travel.pitch_min_deg, -180.0, 180.0);
    w.travel.pitch_max_deg = s.get_double("pitch_max_deg", w.travel.pitch_max_deg, -180.0, 180.0);
    w.travel.roll_min_deg = s.get_double("roll_min_deg", w.travel.roll_min_deg, -180.0, 180.0);
    w.travel.roll_max_deg = s.get_double("roll_max_deg", w.travel.roll_max_deg, -180.0, 180.0);
    if (w.travel.pitch_min_deg > w.travel.pitch_max_deg) s.fail("pitch_max_deg", "must be >= pitch_min_deg");
    if (w.travel.roll_min_deg > w.travel.roll_max_deg) s.fail("roll_max_deg", "must be >= roll_min_deg");
    read_axis(s.subsection("heading"), w.heading);
    read_axis(s.subsection("pitch"), w.pitch);
    read_axis(s.subsection("roll"), w.roll);
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("encoder");
    auto& e = c.world.encoder;
    e.counts_per_rev = static_cast<std::uint32_t>(s.get_int("counts_per_rev", e.counts_per_rev, 2, 0xFFFFFFFFLL));
    e.noise_counts = s.get_double("noise_counts", e.noise_counts, 0.0, 1e6);
    e.zero_offset_deg = read_angles(s, "zero_offset_deg", e.zero_offset_deg, -360.0, 360.0);
    e.overspeed_deg_per_s = s.get_double("overspeed_deg_per_s", e.overspeed_deg_per_s, 0.0, 1e6);
    e.rate_hz = s.get_double("rate_hz", e.rate_hz, 0.0, 100'000.0);
    c.world.seed = static_cast<std::uint64_t>(s.get_int("seed", static_cast<std::int64_t>(c.world.seed), 0, INT64_MAX));
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("faults");
    auto& f = c.world.faults;
    f.stall = s.get_bool("stall", f.stall);
    f.estop = s.get_bool("estop", f.estop);
    f.encoder_invalid = s.get_bool("encoder_invalid", f.encoder_invalid);
    f.encoder_battery_low = s.get_bool("encoder_battery_low", f.encoder_battery_low);
    TomlSection m = s.subsection("modbus");
    auto& mf = c.server.faults;
    mf.no_reply_requests = static_cast<int>(m.get_int("no_reply_requests", mf.no_reply_requests, 0, 1'000'000'000));
    mf.no_reply_for = std::chrono::milliseconds(m.get_int("no_reply_for_ms", mf.no_reply_for.count(), 0, 86'400'000));
    mf.reply_delay = std::chrono::milliseconds(m.get_int("reply_delay_ms", mf.reply_delay.count(), 0, 60'000));
    mf.exception_code = static_cast<std::uint8_t>(m.get_int("exception_code", mf.exception_code, 0, 255));
    mf.exception_requests = static_cast<int>(m.get_int("exception_requests", mf.exception_requests, 0, 1'000'000'000));
    mf.exception_address = static_cast<int>(m.get_int("exception_address", mf.exception_address, -1, 65535));
    mf.exception_unit_id = static_cast<int>(m.get_int("exception_unit_id", mf.exception_unit_id, 0, 255));
    const std::string kind = m.get_choice("exception_register", "holding", {"holding", "input"});
    mf.exception_kind = kind == "input" ? drivers::sim::RegisterKind::input : drivers::sim::RegisterKind::holding;
    mf.drop_after_requests =
        static_cast<int>(m.get_int("drop_after_requests", mf.drop_after_requests, -1, 1'000'000'000));
    mf.drop_function_code = static_cast<int>(m.get_int("drop_function_code", mf.drop_function_code, 0, 127));
    mf.accept_and_close = static_cast<int>(m.get_int("accept_and_close", mf.accept_and_close, -1, 1'000'000'000));
    m.check_unknown();
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("compass");
    auto& u = c.compass;
    c.enable_compass = s.get_bool("enabled", c.enable_compass);
    u.serial = s.get_string("serial", u.serial);
    if (u.serial.empty()) s.fail("serial", "expected a serial number, got \"\"");
    u.model = s.get_string("model", u.model);
    u.firmware = s.get_string("firmware", u.firmware);
    u.rate_hz = s.get_double("rate_hz", u.rate_hz, 0.0, 1000.0);
    u.latency_ms = static_cast<int>(s.get_int("latency_ms", u.latency_ms, 0, 10'000));
    u.north_offset_deg = s.get_double("north_offset_deg", u.north_offset_deg, -360.0, 360.0);
    u.seed = static_cast<std::uint64_t>(s.get_int("seed", static_cast<std::int64_t>(u.seed), 0, INT64_MAX));
    u.link_path = s.get_string("link_path", u.link_path);
    u.field.magnitude_uT = s.get_double("field_uT", u.field.magnitude_uT, 1.0, 1000.0);
    u.field.dip_deg = s.get_double("dip_deg", u.field.dip_deg, -90.0, 90.0);
    if (s.has("error_seed")) {
      std::mt19937_64 rng(static_cast<std::uint64_t>(s.get_int("error_seed", 0, 0, INT64_MAX)));
      calib::ErrorModelBounds bounds;
      bounds.mag_noise_sigma_rel = s.get_double("mag_noise_rel", 0.001, 0.0, 0.5);
      bounds.accel_noise_sigma_mps2 = s.get_double("accel_noise_mps2", 0.003, 0.0, 10.0);
      u.errors = calib::random_error_model(rng, bounds);
    } else {
      u.errors.mag_noise_sigma_rel = s.get_double("mag_noise_rel", u.errors.mag_noise_sigma_rel, 0.0, 0.5);
      u.errors.accel_noise_sigma_mps2 = s.get_double("accel_noise_mps2", u.errors.accel_noise_sigma_mps2, 0.0, 10.0);
    }
    TomlSection f = s.subsection("faults");
    u.faults.garbage_rate = f.get_double("garbage_rate", u.faults.garbage_rate, 0.0, 1.0);
    u.faults.bad_checksum_rate = f.get_double("bad_checksum_rate", u.faults.bad_checksum_rate, 0.0, 1.0);
    u.faults.truncated_rate = f.get_double("truncated_rate", u.faults.truncated_rate, 0.0, 1.0);
    u.faults.absurd_rate = f.get_double("absurd_rate", u.faults.absurd_rate, 0.0, 1.0);
    if (f.has("wrong_serial")) u.faults.wrong_serial = f.get_string("wrong_serial", "");
    f.check_unknown();
    s.check_unknown();
  }
  doc.check_unknown();
}

}  // namespace

drivers::sim::SimRigConfig default_sim_config() {
  SimRigConfig c;
  c.server.port = 1502;
  return c;
}

drivers::sim::SimRigConfig load_sim_config(const std::filesystem::path& path) {
  TomlDocument doc = TomlDocument::parse_file(path);
  SimRigConfig c = default_sim_config();
  read(doc, c);
  return c;
}

drivers::sim::SimRigConfig parse_sim_config(std::string_view text, std::string_view source_name) {
  TomlDocument doc = TomlDocument::parse_string(text, std::string(source_name));
  SimRigConfig c = default_sim_config();
  read(doc, c);
  return c;
}

}  // namespace compass::rig
