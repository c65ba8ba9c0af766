#include "compass/rig/station_config.hpp"

#include <cmath>
#include <fstream>
#include <sstream>

#include <fmt/format.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/calibration.hpp"
#include "compass/calib/schedule.hpp"
#include "config/toml_reader.hpp"

namespace compass::rig {

using config::ConfigError;
using config::TomlSection;

namespace {

constexpr int kMaxTimeoutMs = 3'600'000;

void read_link(TomlSection& s, ModbusLinkConfig& link) {
  link.transport = s.get_choice("transport", link.transport, {"tcp", "rtu"});
  link.host = s.get_string("host", link.host);
  if (link.transport == "tcp" && link.host.empty()) s.fail("host", "expected a host name or address, got \"\"");
  link.port = static_cast<int>(s.get_int("port", link.port, 1, 65535));
  link.device = s.get_string("device", link.device);
  link.baud = static_cast<int>(s.get_int("baud", link.baud, 1200, 4'000'000));
  const std::string parity = s.get_choice("parity", std::string(1, link.parity), {"N", "E", "O"});
  link.parity = parity[0];
  link.data_bits = static_cast<int>(s.get_int("data_bits", link.data_bits, 5, 8));
  link.stop_bits = static_cast<int>(s.get_int("stop_bits", link.stop_bits, 1, 2));
  link.unit_id = static_cast<int>(s.get_int("unit_id", link.unit_id, 0, 247));
  link.low_word_first =
      s.get_choice("word_order", link.low_word_first ? "low_first" : "high_first", {"high_first", "low_first"}) ==
      "low_first";
  link.response_timeout_ms = static_cast<int>(s.get_int("response_timeout_ms", link.response_timeout_ms, 10, 60'000));
  link.retries = static_cast<int>(s.get_int("retries", link.retries, 0, 100));
  link.backoff_initial_ms = static_cast<int>(s.get_int("backoff_initial_ms", link.backoff_initial_ms, 1, 60'000));
  link.backoff_max_ms = static_cast<int>(s.get_int("backoff_max_ms", link.backoff_max_ms, 1, 600'000));
  if (link.backoff_max_ms < link.backoff_initial_ms) {
    s.fail("backoff_max_ms", fmt::format("must be at least backoff_initial_ms ({}), got {}", link.backoff_initial_ms,
                                         link.backoff_max_ms));
  }
}

void read_schedule(TomlSection& s, ScheduleConfig& schedule, const std::string& default_preset,
                   const TurntableConfig* sweep_table = nullptr) {
  const std::optional<std::string> preset = s.get_optional_string("preset");
  const std::optional<std::string> file = s.get_optional_string("file");
  if (preset && file) s.fail("file", "give either preset or file, not both");
  if (file) {
    if (file->empty()) s.fail("file", "expected a positions CSV path, got \"\"");
    schedule.preset.clear();
    schedule.file = *file;
  } else {
    schedule.preset = preset.value_or(default_preset);
    if (!calib::schedule_preset(schedule.preset)) {
      std::string names;
      for (std::string_view n : calib::schedule_preset_names()) {
        if (!names.empty()) names += ", ";
        names += config::toml_quote(n);
      }
      s.fail("preset", fmt::format("expected one of {}, got \"{}\"", names, config::message_text(schedule.preset)));
    }
  }
  schedule.samples_per_position =
      static_cast<int>(s.get_int("samples_per_position", schedule.samples_per_position, 1, 10'000));
  schedule.order = s.get_choice("order", schedule.order, {"optimised", "as-listed"});
  if (sweep_table == nullptr) return;  // [verify]: always stop-and-go, no sweep keys
  const TurntableConfig& t = *sweep_table;
  schedule.mode = s.get_choice("mode", schedule.mode, {"stop-and-go", "sweep"});
  schedule.sweep_pitches_deg = s.get_double_array("sweep_pitches_deg", schedule.sweep_pitches_deg, -90.0, 90.0);
  if (schedule.sweep_pitches_deg.size() < 2) {
    s.fail("sweep_pitches_deg", fmt::format("expected at least 2 rings (the directions alternate, so both are turned), "
                                            "got {}",
                                            schedule.sweep_pitches_deg.size()));
  }
  for (std::size_t k = 0; k < schedule.sweep_pitches_deg.size(); ++k) {
    const double p = schedule.sweep_pitches_deg[k];
    if (p < t.travel.pitch_min_deg || p > t.travel.pitch_max_deg) {
      s.fail("sweep_pitches_deg", fmt::format("ring {} at pitch {:g} is outside the turntable travel: pitch {:g}..{:g}",
                                              k + 1, p, t.travel.pitch_min_deg, t.travel.pitch_max_deg));
    }
  }
  const double rate_limit = std::min(t.max_rate_deg_per_s, t.heading_motion.rate_deg_per_s);
  schedule.sweep_rate_deg_s = s.get_double("sweep_rate_deg_s", std::min(schedule.sweep_rate_deg_s, rate_limit), 0.1, 6553.5);
  if (schedule.sweep_rate_deg_s > rate_limit) {
    s.fail("sweep_rate_deg_s", fmt::format("must be at most the table's heading rate limit ({:g} deg/s: [turntable] "
                                           "max_rate_deg_per_s and heading_rate_deg_per_s), got {:g}",
                                           rate_limit, schedule.sweep_rate_deg_s));
  }
  if (schedule.sweep() && t.heading_min_deg) {
    s.fail("mode", fmt::format("the sweep turns the heading axis through whole turns and needs a freely turning "
                               "one, but [turntable] heading_min_deg/heading_max_deg ({:g}..{:g}) wrap its cable",
                               *t.heading_min_deg, *t.heading_max_deg));
  }
}

std::string trim(std::string_view text) {
  std::size_t b = 0;
  std::size_t e = text.size();
  while (b < e && std::isspace(static_cast<unsigned char>(text[b]))) ++b;
  while (e > b && std::isspace(static_cast<unsigned char>(text[e - 1]))) --e;
  return std::string(text.substr(b, e - b));
}

std::vector<std::string> split_csv(const std::string& line) {
  std::vector<std::string> out;
  std::string field;
  std::istringstream in(line);
  while (std::getline(in, field, ',')) out.push_back(trim(field));
  if (!line.empty() && line.back() == ',') out.emplace_back();
  return out;
}

std::string describe_position(const drivers::AxisAngles& p) {
  return fmt::format("(heading {:g}, pitch {:g}, roll {:g})", p.heading_deg, p.pitch_deg, p.roll_deg);
}

std::vector<drivers::AxisAngles> resolve_one(const ScheduleConfig& schedule, const std::filesystem::path& base_dir) {
  std::vector<drivers::AxisAngles> out;
  if (!schedule.file.empty()) {
    std::filesystem::path path = schedule.file;
    if (path.is_relative() && !base_dir.empty()) path = base_dir / path;
    return read_positions_csv(path);
  }
  const auto attitudes = calib::schedule_preset(schedule.preset);
  if (!attitudes) throw ConfigError(fmt::format("unknown schedule preset \"{}\"", schedule.preset));
  for (const calib::Attitude& a : *attitudes) out.push_back({a.heading_deg, a.pitch_deg, a.roll_deg});
  return out;
}

std::string travel_text(const drivers::Travel& t) {
  return fmt::format("pitch {:g}..{:g}, roll {:g}..{:g} ([turntable] pitch_min_deg .. roll_max_deg)", t.pitch_min_deg,
                     t.pitch_max_deg, t.roll_min_deg, t.roll_max_deg);
}

bool same_position(const drivers::AxisAngles& a, const drivers::AxisAngles& b) {
  constexpr double kTol = 1e-6;
  return std::abs(calib::wrap_deg_180(a.heading_deg - b.heading_deg)) < kTol && std::abs(a.pitch_deg - b.pitch_deg) < kTol &&
         std::abs(a.roll_deg - b.roll_deg) < kTol;
}

}  // namespace

std::vector<drivers::AxisAngles> read_positions_csv(const std::filesystem::path& path) {
  const std::string where = config::message_text(path.string(), 300);  // a path may hold anything
  // Only a regular file: a directory reads as empty, a FIFO or /dev/zero never ends.
  std::error_code ec;
  const auto status = std::filesystem::status(path, ec);
  if (std::filesystem::is_directory(status))
    throw ConfigError(fmt::format("{}: is a directory, not a positions file", where));
  if (std::filesystem::exists(status) && !std::filesystem::is_regular_file(status))
    throw ConfigError(fmt::format("{}: not a regular file, not a positions file", where));
  std::ifstream in(path);
  if (!in) throw ConfigError(fmt::format("{}: cannot open the positions file", where));
  std::string line;
  int line_no = 0;
  int col_h = -1, col_p = -1, col_r = -1;
  std::vector<drivers::AxisAngles> out;
  bool header = false;
  while (std::getline(in, line)) {
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    const std::string t = trim(line);
    if (t.empty() || t[0] == '#') continue;
    const auto fields = split_csv(t);
    if (!header) {
      for (int k = 0; k < static_cast<int>(fields.size()); ++k) {
        if (fields[k] == "heading_deg") col_h = k;
        if (fields[k] == "pitch_deg") col_p = k;
        if (fields[k] == "roll_deg") col_r = k;
      }
      if (col_h < 0 || col_p < 0) {
        throw ConfigError(fmt::format("{}:{}: expected a header with heading_deg,pitch_deg[,roll_deg], got \"{}\"",
                                      where, line_no, config::message_text(t)));
      }
      header = true;
      continue;
    }
    auto number = [&](int col, const char* name) {
      if (col >= static_cast<int>(fields.size()) || fields[col].empty()) {
        throw ConfigError(fmt::format("{}:{}: missing {}", where, line_no, name));
      }
      const std::string& f = fields[col];
      std::size_t used = 0;
      double v = 0.0;
      try {
        v = std::stod(f, &used);
      } catch (const std::exception&) {
        used = 0;
      }
      if (used != f.size() || !std::isfinite(v)) {
        throw ConfigError(fmt::format("{}:{}: {}: expected a number, got \"{}\"", where, line_no, name,
                                      config::message_text(f)));
      }
      return v;
    };
    drivers::AxisAngles p;
    p.heading_deg = calib::wrap_deg_360(number(col_h, "heading_deg"));
    p.pitch_deg = number(col_p, "pitch_deg");
    p.roll_deg = col_r >= 0 ? number(col_r, "roll_deg") : 0.0;
    out.push_back(p);
  }
  if (!header) throw ConfigError(fmt::format("{}: empty positions file (expected heading_deg,pitch_deg,roll_deg)", where));
  if (out.empty()) throw ConfigError(fmt::format("{}: no positions after the header", where));
  return out;
}

void resolve_schedules(StationConfig& config, const std::filesystem::path& base_dir) {
  struct Item {
    ScheduleConfig* schedule;
    const char* section;
  };
  for (Item item : {Item{&config.schedule, "schedule"}, Item{&config.verify, "verify"}}) {
    const char* key = item.schedule->file.empty() ? "preset" : "file";
    item.schedule->positions = resolve_one(*item.schedule, base_dir);
    for (std::size_t k = 0; k < item.schedule->positions.size(); ++k) {
      const drivers::AxisAngles& p = item.schedule->positions[k];
      if (!config.turntable.travel.contains(p)) {
        throw ConfigError(fmt::format("{}: [{}] {}: position {} {} is outside the turntable travel: {}",
                                      config.source_name, item.section, key, k + 1, describe_position(p),
                                      travel_text(config.turntable.travel)));
      }
    }
  }
  for (std::size_t v = 0; v < config.verify.positions.size(); ++v) {
    for (const auto& c : config.schedule.positions) {
      if (same_position(config.verify.positions[v], c)) {
        throw ConfigError(fmt::format(
            "{}: [verify] {}: position {} {} is also a calibration position: certify on a different sweep",
            config.source_name, config.verify.file.empty() ? "preset" : "file", v + 1,
            describe_position(config.verify.positions[v])));
      }
    }
  }
}

StationConfig default_station_config() {
  StationConfig c;
  c.encoder.link.unit_id = 2;
  c.schedule.preset = "paper46";
  c.verify.preset = "level36+tilt30";
  resolve_schedules(c);
  return c;
}

StationConfig parse_station_config(std::string_view text, const std::string& source_name,
                                   const std::filesystem::path& base_dir) {
  config::TomlDocument doc = config::TomlDocument::parse_string(text, source_name);
  StationConfig c;
  c.source_name = source_name;
  c.encoder.link.unit_id = 2;

  {
    TomlSection s = doc.section("station");
    c.station_id = s.get_string("id", c.station_id);
    if (c.station_id.empty()) s.fail("id", "expected a station name, got \"\"");
    c.station_description = s.get_string("description", c.station_description);
    c.operator_name = s.get_string("operator", c.operator_name);
    if (s.has("signing_key")) {
      const std::string key = s.get_string("signing_key", "");
      if (key.empty()) s.fail("signing_key", "expected the path of the station's private key (compass-rig keygen), got \"\"");
      // Relative to the file's directory, as every path of the file (docs/configuration.md, "Paths").
      const std::filesystem::path p = key;
      c.signing_key = p.is_relative() && !base_dir.empty() ? base_dir / p : p;
    }
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("turntable");
    TurntableConfig& t = c.turntable;
    read_link(s, t.link);
    t.travel.pitch_min_deg = s.get_double("pitch_min_deg", t.travel.pitch_min_deg, -90.0, 90.0);
    t.travel.pitch_max_deg = s.get_double("pitch_max_deg", t.travel.pitch_max_deg, -90.0, 90.0);
    if (t.travel.pitch_max_deg < t.travel.pitch_min_deg) {
      s.fail("pitch_max_deg", fmt::format("must be at least pitch_min_deg ({:g}), got {:g}", t.travel.pitch_min_deg,
                                          t.travel.pitch_max_deg));
    }
    t.travel.roll_min_deg = s.get_double("roll_min_deg", t.travel.roll_min_deg, -180.0, 180.0);
    t.travel.roll_max_deg = s.get_double("roll_max_deg", t.travel.roll_max_deg, -180.0, 180.0);
    if (t.travel.roll_max_deg < t.travel.roll_min_deg) {
      s.fail("roll_max_deg", fmt::format("must be at least roll_min_deg ({:g}), got {:g}", t.travel.roll_min_deg,
                                         t.travel.roll_max_deg));
    }
    t.max_rate_deg_per_s = s.get_double("max_rate_deg_per_s", t.max_rate_deg_per_s, 0.1, 6553.5);
    // The axes' own limits, for the visiting order; an axis's rate defaults to the table's.
    const auto read_axis = [&](const char* axis, AxisMotion& m) {
      m.rate_deg_per_s = s.get_double(fmt::format("{}_rate_deg_per_s", axis), t.max_rate_deg_per_s, 0.1, 6553.5);
      m.accel_deg_per_s2 = s.get_double(fmt::format("{}_accel_deg_per_s2", axis), m.accel_deg_per_s2, 0.1, 100'000.0);
    };
    read_axis("heading", t.heading_motion);
    read_axis("pitch", t.pitch_motion);
    read_axis("roll", t.roll_motion);
    if (s.has("heading_min_deg") != s.has("heading_max_deg")) {
      s.fail(s.has("heading_min_deg") ? "heading_max_deg" : "heading_min_deg",
             "a cable-wrapped heading axis needs both heading_min_deg and heading_max_deg");
    }
    if (s.has("heading_min_deg")) {
      t.heading_min_deg = s.get_double("heading_min_deg", 0.0, -3600.0, 0.0);
      t.heading_max_deg = s.get_double("heading_max_deg", 0.0, 0.0, 3600.0);
      if (*t.heading_max_deg - *t.heading_min_deg < 360.0) {
        s.fail("heading_max_deg", fmt::format("the heading travel {:g}..{:g} must span at least 360 deg, or every "
                                              "heading is not reachable",
                                              *t.heading_min_deg, *t.heading_max_deg));
      }
    }
    t.in_position_window_deg = s.get_double("in_position_window_deg", t.in_position_window_deg, 0.0001, 10.0);
    t.settle_time_ms = static_cast<int>(s.get_int("settle_time_ms", t.settle_time_ms, 0, kMaxTimeoutMs));
    t.settle_timeout_ms = static_cast<int>(s.get_int("settle_timeout_ms", t.settle_timeout_ms, 100, kMaxTimeoutMs));
    t.home_timeout_ms = static_cast<int>(s.get_int("home_timeout_ms", t.home_timeout_ms, 100, kMaxTimeoutMs));
    t.poll_period_ms = static_cast<int>(s.get_int("poll_period_ms", t.poll_period_ms, 1, 1000));
    t.heartbeat_period_ms = static_cast<int>(s.get_int("heartbeat_period_ms", t.heartbeat_period_ms, 20, 500));
    t.fault_abort_after_s = static_cast<int>(s.get_int("fault_abort_after_s", t.fault_abort_after_s, 0, 86'400));
    t.reconnect_timeout_s = static_cast<int>(s.get_int("reconnect_timeout_s", t.reconnect_timeout_s, 1, 86'400));
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("encoder");
    EncoderConfig& e = c.encoder;
    read_link(s, e.link);
    e.counts_per_rev = static_cast<std::uint32_t>(s.get_int("counts_per_rev", e.counts_per_rev, 16, 0xFFFFFFFFLL));
    e.heading_zero_deg = s.get_double("heading_zero_deg", e.heading_zero_deg, -360.0, 360.0);
    e.pitch_zero_deg = s.get_double("pitch_zero_deg", e.pitch_zero_deg, -360.0, 360.0);
    e.roll_zero_deg = s.get_double("roll_zero_deg", e.roll_zero_deg, -360.0, 360.0);
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("compass");
    CompassConfig& k = c.compass;
    k.port = s.get_string("port", k.port);
    if (k.port.empty()) s.fail("port", "expected a serial port path or tcp://host:port, got \"\"");
    k.baud = static_cast<int>(s.get_int("baud", k.baud, 1200, 4'000'000));
    k.reply_timeout_ms = static_cast<int>(s.get_int("reply_timeout_ms", k.reply_timeout_ms, 10, 60'000));
    k.stream_rate_hz = static_cast<int>(s.get_int("stream_rate_hz", k.stream_rate_hz, 1, 1000));
    k.sample_timeout_ms = static_cast<int>(s.get_int("sample_timeout_ms", k.sample_timeout_ms, 10, 600'000));
    if (s.has("latency_ms")) k.latency_ms = s.get_double("latency_ms", 0.0, 0.0, 1000.0);
    k.reopen_timeout_s = static_cast<int>(s.get_int("reopen_timeout_s", k.reopen_timeout_s, 1, 86'400));
    drivers::PlausibilityLimits& p = k.plausibility;
    p.max_abs_mag_uT = s.get_double("max_abs_mag_uT", p.max_abs_mag_uT, 1.0, 1e6);
    p.max_abs_accel_mps2 = s.get_double("max_abs_accel_mps2", p.max_abs_accel_mps2, 1.0, 1e6);
    p.min_temperature_c = s.get_double("min_temperature_c", p.min_temperature_c, -273.15, 1000.0);
    p.max_temperature_c = s.get_double("max_temperature_c", p.max_temperature_c, -273.15, 1000.0);
    if (p.max_temperature_c <= p.min_temperature_c) {
      s.fail("max_temperature_c", fmt::format("must be above min_temperature_c ({:g}), got {:g}", p.min_temperature_c,
                                              p.max_temperature_c));
    }
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("schedule");
    read_schedule(s, c.schedule, "paper46", &c.turntable);
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("verify");
    read_schedule(s, c.verify, "level36+tilt30");
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("limits");
    c.max_heading_error_deg = s.get_double("max_heading_error_deg", c.max_heading_error_deg, 0.0, 180.0);
    const bool fixed = s.has("guard_band_deg");
    const bool named = s.has("guard_band");
    if (fixed && named) s.fail("guard_band", "give either guard_band_deg or guard_band = \"predicted\", not both");
    if (fixed) {
      c.guard_band.kind = GuardBandConfig::Kind::fixed;
      c.guard_band.fixed_deg = s.get_double("guard_band_deg", 0.0, 0.0, c.max_heading_error_deg);
    }
    if (named && s.get_choice("guard_band", "predicted", {"predicted"}) == "predicted")
      c.guard_band.kind = GuardBandConfig::Kind::predicted;
    const auto optional_limit = [&s](const char* key, std::optional<double>& out, double max_value) {
      if (s.has(key)) out = s.get_double(key, 0.0, 0.0, max_value);
    };
    optional_limit("max_rms_error_deg", c.limits.max_rms_error_deg, 180.0);
    optional_limit("max_sample_error_deg", c.limits.max_sample_error_deg, 180.0);
    optional_limit("max_field_residual_uT", c.limits.max_field_residual_uT, 1000.0);
    optional_limit("max_dip_spread_deg", c.limits.max_dip_spread_deg, 90.0);
    optional_limit("max_hard_iron_uT", c.limits.max_hard_iron_uT, 10000.0);
    if (s.has("guard_band_sigmas")) {
      if (c.guard_band.kind != GuardBandConfig::Kind::predicted)
        s.fail("guard_band_sigmas", "applies only with guard_band = \"predicted\"");
      c.guard_band.sigmas = s.get_double("guard_band_sigmas", 2.0, 0.0, 10.0);
    }
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("site");
    c.north_offset_deg = s.get_double("north_offset_deg", c.north_offset_deg, -360.0, 360.0);
    if (s.has("field_magnitude_uT")) c.field_magnitude_uT = s.get_double("field_magnitude_uT", 50.0, 1.0, 1000.0);
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("calibration");
    c.method = s.get_choice("method", c.method, {"automatic", "auto", "ellipsoid", "cia-linear", "cia", "cia-joint", "reference"});
    if (c.method == "auto") c.method = "automatic";
    s.check_unknown();
  }
  {
    TomlSection s = doc.section("store");
    const std::string db = s.get_string("db", c.db_path.string());
    if (db.empty()) s.fail("db", "expected a database file path, got \"\"");
    // Paths written in the file are relative to the file's directory, as [schedule] file is
    // (docs/configuration.md, "Paths"); the built-in default stays in the current directory.
    const auto beside_file = [&](const std::filesystem::path& p) {
      return p.is_relative() && !p.empty() && !base_dir.empty() ? base_dir / p : p;
    };
    c.db_path = s.has("db") ? beside_file(db) : std::filesystem::path(db);
    c.report_dir = beside_file(s.get_string("report_dir", c.report_dir.string()));
    s.check_unknown();
  }
  doc.check_unknown();

  if (c.turntable.link.transport == "tcp" && c.encoder.link.transport == "tcp" &&
      c.turntable.link.host == c.encoder.link.host && c.turntable.link.port == c.encoder.link.port &&
      c.turntable.link.unit_id == c.encoder.link.unit_id) {
    throw ConfigError(fmt::format("{}: [encoder] unit_id: the encoder and the turntable share host and port, so they "
                                  "need different unit ids (both {})",
                                  source_name, c.encoder.link.unit_id));
  }
  resolve_schedules(c, base_dir);
  return c;
}

StationConfig load_station_config(const std::filesystem::path& path) {
  return parse_station_config(config::read_config_file(path), path.string(), path.parent_path());
}

namespace {

void write_link(std::ostringstream& out, const ModbusLinkConfig& l) {
  out << "transport = " << config::toml_quote(l.transport) << "\n";
  out << "host = " << config::toml_quote(l.host) << "\n";
  out << "port = " << l.port << "\n";
  out << "device = " << config::toml_quote(l.device) << "\n";
  out << "baud = " << l.baud << "\n";
  out << "parity = \"" << l.parity << "\"\n";
  out << "data_bits = " << l.data_bits << "\n";
  out << "stop_bits = " << l.stop_bits << "\n";
  out << "unit_id = " << l.unit_id << "\n";
  out << "word_order = " << (l.low_word_first ? "\"low_first\"" : "\"high_first\"") << "\n";
  out << "response_timeout_ms = " << l.response_timeout_ms << "\n";
  out << "retries = " << l.retries << "\n";
  out << "backoff_initial_ms = " << l.backoff_initial_ms << "\n";
  out << "backoff_max_ms = " << l.backoff_max_ms << "\n";
}

std::string num(double v) { return fmt::format("{}", v).find_first_of(".e") == std::string::npos
                                        ? fmt::format("{}.0", v)
                                        : fmt::format("{}", v); }

void write_schedule(std::ostringstream& out, const ScheduleConfig& s) {
  if (s.file.empty()) {
    out << "preset = " << config::toml_quote(s.preset) << "\n";
  } else {
    out << "file = " << config::toml_quote(s.file.string()) << "\n";
  }
  out << "samples_per_position = " << s.samples_per_position << "\n";
  out << "order = " << config::toml_quote(s.order) << "\n";
}

void write_sweep(std::ostringstream& out, const ScheduleConfig& s) {
  out << "mode = " << config::toml_quote(s.mode) << "\nsweep_pitches_deg = [";
  for (std::size_t k = 0; k < s.sweep_pitches_deg.size(); ++k) out << (k ? ", " : "") << num(s.sweep_pitches_deg[k]);
  out << "]\nsweep_rate_deg_s = " << num(s.sweep_rate_deg_s) << "\n";
}

}  // namespace

std::string to_toml(const StationConfig& c) {
  std::ostringstream out;
  out << "# effective configuration (from " << c.source_name << ")\n";
  out << "[station]\nid = " << config::toml_quote(c.station_id) << "\n";
  out << "description = " << config::toml_quote(c.station_description) << "\n";
  out << "operator = " << config::toml_quote(c.operator_name) << "\n";
  if (!c.signing_key.empty()) out << "signing_key = " << config::toml_quote(c.signing_key.string()) << "\n";
  out << "\n[turntable]\n";
  write_link(out, c.turntable.link);
  const TurntableConfig& t = c.turntable;
  out << "pitch_min_deg = " << num(t.travel.pitch_min_deg) << "\npitch_max_deg = " << num(t.travel.pitch_max_deg) << "\n";
  out << "roll_min_deg = " << num(t.travel.roll_min_deg) << "\nroll_max_deg = " << num(t.travel.roll_max_deg) << "\n";
  out << "max_rate_deg_per_s = " << num(t.max_rate_deg_per_s) << "\n";
  out << "heading_rate_deg_per_s = " << num(t.heading_motion.rate_deg_per_s)
      << "\nheading_accel_deg_per_s2 = " << num(t.heading_motion.accel_deg_per_s2) << "\n";
  out << "pitch_rate_deg_per_s = " << num(t.pitch_motion.rate_deg_per_s)
      << "\npitch_accel_deg_per_s2 = " << num(t.pitch_motion.accel_deg_per_s2) << "\n";
  out << "roll_rate_deg_per_s = " << num(t.roll_motion.rate_deg_per_s)
      << "\nroll_accel_deg_per_s2 = " << num(t.roll_motion.accel_deg_per_s2) << "\n";
  if (t.heading_min_deg && t.heading_max_deg) {
    out << "heading_min_deg = " << num(*t.heading_min_deg) << "\nheading_max_deg = " << num(*t.heading_max_deg) << "\n";
  }
  out << "in_position_window_deg = " << num(t.in_position_window_deg) << "\n";
  out << "settle_time_ms = " << t.settle_time_ms << "\nsettle_timeout_ms = " << t.settle_timeout_ms << "\n";
  out << "home_timeout_ms = " << t.home_timeout_ms << "\npoll_period_ms = " << t.poll_period_ms << "\n";
  out << "heartbeat_period_ms = " << t.heartbeat_period_ms << "\n";
  out << "fault_abort_after_s = " << t.fault_abort_after_s << "\nreconnect_timeout_s = " << t.reconnect_timeout_s << "\n";
  out << "\n[encoder]\n";
  write_link(out, c.encoder.link);
  out << "counts_per_rev = " << c.encoder.counts_per_rev << "\n";
  out << "heading_zero_deg = " << num(c.encoder.heading_zero_deg) << "\npitch_zero_deg = " << num(c.encoder.pitch_zero_deg)
      << "\nroll_zero_deg = " << num(c.encoder.roll_zero_deg) << "\n";
  out << "\n[compass]\nport = " << config::toml_quote(c.compass.port) << "\nbaud = " << c.compass.baud << "\n";
  out << "reply_timeout_ms = " << c.compass.reply_timeout_ms << "\nstream_rate_hz = " << c.compass.stream_rate_hz << "\n";
  out << "sample_timeout_ms = " << c.compass.sample_timeout_ms << "\nreopen_timeout_s = " << c.compass.reopen_timeout_s << "\n";
  const drivers::PlausibilityLimits& p = c.compass.plausibility;
  out << "max_abs_mag_uT = " << num(p.max_abs_mag_uT) << "\nmax_abs_accel_mps2 = " << num(p.max_abs_accel_mps2) << "\n";
  out << "min_temperature_c = " << num(p.min_temperature_c) << "\nmax_temperature_c = " << num(p.max_temperature_c) << "\n";
  if (c.compass.latency_ms) out << "latency_ms = " << num(*c.compass.latency_ms) << "\n";
  out << "\n[schedule]\n";
  write_schedule(out, c.schedule);
  write_sweep(out, c.schedule);
  out << "\n[verify]\n";
  write_schedule(out, c.verify);
  out << "\n[limits]\nmax_heading_error_deg = " << num(c.max_heading_error_deg) << "\n";
  // Written only when configured, so that the effective configuration (and its hash) of a
  // station without a guard band is what it always was.
  if (c.guard_band.kind == GuardBandConfig::Kind::fixed) out << "guard_band_deg = " << num(c.guard_band.fixed_deg) << "\n";
  if (c.guard_band.kind == GuardBandConfig::Kind::predicted)
    out << "guard_band = \"predicted\"\nguard_band_sigmas = " << num(c.guard_band.sigmas) << "\n";
  const auto limit = [&](const char* key, const std::optional<double>& v) {
    if (v) out << key << " = " << num(*v) << "\n";
  };
  limit("max_rms_error_deg", c.limits.max_rms_error_deg);
  limit("max_sample_error_deg", c.limits.max_sample_error_deg);
  limit("max_field_residual_uT", c.limits.max_field_residual_uT);
  limit("max_dip_spread_deg", c.limits.max_dip_spread_deg);
  limit("max_hard_iron_uT", c.limits.max_hard_iron_uT);
  out << "\n[site]\nnorth_offset_deg = " << num(c.north_offset_deg) << "\n";
  if (c.field_magnitude_uT) out << "field_magnitude_uT = " << num(*c.field_magnitude_uT) << "\n";
  out << "\n[calibration]\nmethod = " << config::toml_quote(c.method) << "\n";
  out << "\n[store]\ndb = " << config::toml_quote(c.db_path.string()) << "\n";
  out << "report_dir = " << config::toml_quote(c.report_dir.string()) << "\n";
  return out.str();
}

}  // namespace compass::rig
