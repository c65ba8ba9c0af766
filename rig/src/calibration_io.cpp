// Samples CSV reader/writer and Calibration JSON writer/reader (calibration_io.hpp).
#include "calibration_io.hpp"

#include <array>
#include <charconv>
#include <cmath>
#include <cstring>
#include <fstream>
#include <istream>
#include <map>
#include <optional>
#include <system_error>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <fmt/format.h>

namespace compass::rig {

namespace {

namespace fs = std::filesystem;

std::string_view trim(std::string_view s) {
  while (!s.empty() && (s.front() == ' ' || s.front() == '\t')) s.remove_prefix(1);
  while (!s.empty() && (s.back() == ' ' || s.back() == '\t' || s.back() == '\r')) s.remove_suffix(1);
  if (s.size() >= 2 && s.front() == '"' && s.back() == '"') s = s.substr(1, s.size() - 2);
  return s;
}

std::vector<std::string_view> split(std::string_view line) {
  std::vector<std::string_view> cells;
  std::size_t start = 0;
  while (true) {
    const std::size_t comma = line.find(',', start);
    if (comma == std::string_view::npos) {
      cells.push_back(trim(line.substr(start)));
      break;
    }
    cells.push_back(trim(line.substr(start, comma - start)));
    start = comma + 1;
  }
  return cells;
}

bool blank(std::string_view line) { return trim(line).empty(); }

// A printable excerpt of a cell for an error message.
std::string excerpt(std::string_view cell) {
  std::string out;
  for (char c : cell.substr(0, 40)) out += (static_cast<unsigned char>(c) < 0x20 || c == 0x7f || c == '"') ? '?' : c;
  if (cell.size() > 40) out += "...";
  return out;
}

std::string quoted(std::string_view cell) { return "\"" + excerpt(cell) + "\""; }

std::string format_double(double v) {
  std::array<char, 32> buf{};
  const auto r = std::to_chars(buf.data(), buf.data() + buf.size(), v);
  return std::string(buf.data(), r.ptr);
}

nlohmann::json matrix_json(const Eigen::Matrix3d& m) {
  nlohmann::json rows = nlohmann::json::array();
  for (int r = 0; r < 3; ++r) rows.push_back({m(r, 0), m(r, 1), m(r, 2)});
  return rows;
}

nlohmann::json vector_json(const Eigen::Vector3d& v) { return {v.x(), v.y(), v.z()}; }

// Non-finite numbers become null (JSON has no NaN/Inf).
nlohmann::json number(double v) { return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json(nullptr); }

Eigen::Matrix3d matrix_from(const nlohmann::json& j, std::string_view name, std::string_view what) {
  if (!j.is_array() || j.size() != 3) throw InputError(fmt::format("{}: '{}' is not a 3x3 matrix", name, what));
  Eigen::Matrix3d m;
  for (int r = 0; r < 3; ++r) {
    const auto& row = j[static_cast<std::size_t>(r)];
    if (!row.is_array() || row.size() != 3) throw InputError(fmt::format("{}: '{}' is not a 3x3 matrix", name, what));
    for (int c = 0; c < 3; ++c) {
      const auto& v = row[static_cast<std::size_t>(c)];
      if (!v.is_number()) throw InputError(fmt::format("{}: '{}' holds a non-number", name, what));
      m(r, c) = v.get<double>();
    }
  }
  return m;
}

Eigen::Vector3d vector_from(const nlohmann::json& j, std::string_view name, std::string_view what) {
  if (!j.is_array() || j.size() != 3) throw InputError(fmt::format("{}: '{}' is not a 3-vector", name, what));
  Eigen::Vector3d v;
  for (int i = 0; i < 3; ++i) {
    const auto& x = j[static_cast<std::size_t>(i)];
    if (!x.is_number()) throw InputError(fmt::format("{}: '{}' holds a non-number", name, what));
    v(i) = x.get<double>();
  }
  return v;
}

}  // namespace

SamplesTable parse_samples_csv(std::istream& in, std::string_view name, const CsvReadOptions& options) {
  SamplesTable table;
  std::string line;
  std::size_t line_no = 0;
  // Header: the first line that is neither blank nor a comment.
  bool have_header = false;
  while (std::getline(in, line)) {
    ++line_no;
    if (line_no == 1 && line.size() >= 3 && std::memcmp(line.data(), "\xEF\xBB\xBF", 3) == 0) line.erase(0, 3);
    if (blank(line) || trim(line).front() == '#') continue;
    have_header = true;
    break;
  }
  if (!have_header) {
    throw InputError(fmt::format("{}:{}: empty file, expected a header line such as {}", name,
                                 std::max<std::size_t>(line_no, 1), kSamplesCsvHeader));
  }
  const std::size_t header_line = line_no;
  const std::vector<std::string_view> header_cells = split(line);
  const std::vector<std::string> header(header_cells.begin(), header_cells.end());
  std::map<std::string, std::size_t, std::less<>> column;
  for (std::size_t i = 0; i < header.size(); ++i) {
    if (header[i].empty()) continue;
    if (!column.emplace(header[i], i).second) {
      throw InputError(fmt::format("{}:{}: column '{}' appears twice in the header", name, header_line, excerpt(header[i])));
    }
  }
  static constexpr std::array<const char*, 6> kReadings{"mx", "my", "mz", "ax", "ay", "az"};
  for (const char* c : kReadings) {
    if (!column.contains(c)) {
      throw InputError(fmt::format("{}:{}: missing column '{}' (the header needs {})", name, header_line, c,
                                   options.truth == TruthColumns::required ? kSamplesCsvHeader
                                                                           : std::string_view("mx,my,mz,ax,ay,az")));
    }
  }
  bool read_truth = false;
  if (options.truth == TruthColumns::required) {
    for (const char* c : {"heading_deg", "pitch_deg"}) {
      if (!column.contains(c)) {
        throw InputError(fmt::format("{}:{}: missing column '{}' (needed for encoder truth)", name, header_line, c));
      }
    }
    read_truth = true;
  } else if (options.truth == TruthColumns::if_present) {
    read_truth = column.contains("heading_deg") && column.contains("pitch_deg");
  }
  const bool read_roll = read_truth && column.contains("roll_deg");
  constexpr std::size_t kNoColumn = static_cast<std::size_t>(-1);
  const std::size_t position_column = column.contains("position_index") ? column.at("position_index") : kNoColumn;

  const auto value = [&](const std::vector<std::string_view>& cells, const char* col) {
    const std::string_view cell = cells[column.at(col)];
    std::string_view digits = cell;
    if (!digits.empty() && digits.front() == '+') digits.remove_prefix(1);
    double v = 0.0;
    const auto r = std::from_chars(digits.data(), digits.data() + digits.size(), v);
    // (from_chars takes a sign of its own: "+-5" is not a number)
    const bool two_signs = digits.size() < cell.size() && !digits.empty() && (digits.front() == '-' || digits.front() == '+');
    if (cell.empty() || two_signs || r.ec != std::errc() || r.ptr != digits.data() + digits.size()) {
      if (r.ec == std::errc::result_out_of_range) {
        throw InputError(fmt::format("{}:{}: column '{}' is out of range ({})", name, line_no, col, quoted(cell)));
      }
      throw InputError(fmt::format("{}:{}: column '{}' is not a number ({})", name, line_no, col, quoted(cell)));
    }
    if (!std::isfinite(v)) {
      throw InputError(fmt::format("{}:{}: column '{}' is not a finite number ({})", name, line_no, col, quoted(cell)));
    }
    return v;
  };

  // The writer leaves the angle cells of samples without truth empty (format_samples_csv): when
  // the angles are only read if present, a first row without them means a file without truth,
  // and then no row may have them.
  const bool truth_by_first_row = read_truth && options.truth == TruthColumns::if_present;
  std::size_t first_row_line = 0;
  const auto angles_empty = [&](const std::vector<std::string_view>& cells) {
    return cells[column.at("heading_deg")].empty() && cells[column.at("pitch_deg")].empty() &&
           (!read_roll || cells[column.at("roll_deg")].empty());
  };

  int position = -1;
  std::optional<calib::Attitude> previous;
  while (std::getline(in, line)) {
    ++line_no;
    if (blank(line) || trim(line).front() == '#') continue;
    const std::vector<std::string_view> cells = split(line);
    if (cells.size() != header.size()) {
      throw InputError(fmt::format("{}:{}: expected {} cells as in the header, found {}", name, line_no, header.size(),
                                   cells.size()));
    }
    if (truth_by_first_row) {
      if (first_row_line == 0) {
        first_row_line = line_no;
        if (angles_empty(cells)) read_truth = false;
      } else if (!read_truth && !angles_empty(cells)) {
        throw InputError(fmt::format("{}:{}: angle cells given, but line {} has none: give the encoder truth on every "
                                     "row or on none",
                                     name, line_no, first_row_line));
      }
    }
    calib::Sample s;
    s.mag_raw_uT = {value(cells, "mx"), value(cells, "my"), value(cells, "mz")};
    s.accel_raw_mps2 = {value(cells, "ax"), value(cells, "ay"), value(cells, "az")};
    if (read_truth) {
      calib::Attitude a;
      a.heading_deg = value(cells, "heading_deg");
      a.pitch_deg = value(cells, "pitch_deg");
      a.roll_deg = read_roll ? value(cells, "roll_deg") : 0.0;
      if (std::abs(a.pitch_deg) > 90.0) {
        throw InputError(fmt::format("{}:{}: column 'pitch_deg' is outside [-90, 90] ({})", name, line_no,
                                     quoted(cells[column.at("pitch_deg")])));
      }
      s.truth = a;
    }
    if (position_column != kNoColumn) {
      const std::string_view cell = cells[position_column];
      int p = 0;
      const auto r = std::from_chars(cell.data(), cell.data() + cell.size(), p);
      if (cell.empty() || r.ec != std::errc() || r.ptr != cell.data() + cell.size() || p < 0) {
        throw InputError(fmt::format("{}:{}: column 'position_index' is not a non-negative integer ({})", name,
                                     line_no, quoted(cell)));
      }
      s.position_index = p;
    } else if (s.truth) {
      const calib::Attitude& a = *s.truth;
      if (!previous || previous->heading_deg != a.heading_deg || previous->pitch_deg != a.pitch_deg ||
          previous->roll_deg != a.roll_deg) {
        ++position;
      }
      previous = a;
      s.position_index = position;
    }
    table.samples.push_back(s);
    table.lines.push_back(line_no);
  }
  if (in.bad()) throw InputError(fmt::format("{}:{}: read error", name, line_no));
  if (table.samples.size() < options.min_rows) {
    throw InputError(fmt::format("{}:{}: only {} sample row{}, at least {} needed", name, std::max(line_no, header_line),
                                 table.samples.size(), table.samples.size() == 1 ? "" : "s", options.min_rows));
  }
  table.has_truth = read_truth;
  return table;
}

SamplesTable read_samples_csv(const fs::path& path, const CsvReadOptions& options) {
  std::error_code ec;
  if (fs::is_directory(path, ec)) throw InputError(fmt::format("{}: is a directory, not a samples CSV", path.string()));
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    throw InputError(fmt::format("{}: cannot open ({})", path.string(), std::strerror(errno)));
  }
  return parse_samples_csv(in, path.string(), options);
}

std::string format_samples_csv(std::span<const calib::Sample> samples) {
  std::string out(kSamplesCsvHeader);
  out += '\n';
  for (const calib::Sample& s : samples) {
    if (s.truth) {
      out += format_double(s.truth->heading_deg) + ',' + format_double(s.truth->pitch_deg) + ',' +
             format_double(s.truth->roll_deg);
    } else {
      out += ",,";
    }
    for (int i = 0; i < 3; ++i) out += ',' + format_double(s.mag_raw_uT(i));
    for (int i = 0; i < 3; ++i) out += ',' + format_double(s.accel_raw_mps2(i));
    out += '\n';
  }
  return out;
}

nlohmann::json calibration_to_json(const calib::Calibration& calibration) {
  const calib::Quality& q = calibration.quality;
  nlohmann::json quality = {
      {"samples_total", q.samples_total},
      {"samples_used", q.samples_used},
      {"samples_rejected", q.samples_rejected},
      {"mag_residual_rms", number(q.mag_residual_rms)},
      {"field_magnitude_mean_uT", number(q.field_magnitude_mean_uT)},
      {"field_magnitude_std_uT", number(q.field_magnitude_std_uT)},
      {"dip_mean_deg", number(q.dip_mean_deg)},
      {"dip_std_deg", number(q.dip_std_deg)},
      {"gravity_mean_mps2", number(q.gravity_mean_mps2)},
      {"gravity_std_mps2", number(q.gravity_std_mps2)},
      {"accel_residual_rms", number(q.accel_residual_rms)},
      {"mag_coverage_isotropy", number(q.mag_coverage_isotropy)},
      {"mag_coverage_bins", number(q.mag_coverage_bins)},
      {"accel_coverage_isotropy", number(q.accel_coverage_isotropy)},
      {"accel_coverage_bins", number(q.accel_coverage_bins)},
      {"accel_route", q.accel_route},
      {"mag_condition_number", number(q.mag_condition_number)},
      {"accel_condition_number", number(q.accel_condition_number)},
      {"rotation_condition_number", number(q.rotation_condition_number)},
      {"rotation_angle_deg", number(q.rotation_angle_deg)},
      {"lambda", number(q.lambda)},
      {"iterations", q.iterations},
      {"predicted_heading_sigma_deg", number(q.predicted_heading_sigma_deg)},
      {"dip_sigma_deg", number(q.dip_sigma_deg)},
      {"noise_sigma_uT", number(q.noise_sigma_uT)},
  };
  nlohmann::json sv = nlohmann::json::array();
  for (double v : q.singular_values) sv.push_back(number(v));
  quality["singular_values"] = sv;
  for (const auto& [key, value] : q.extra) {
    if (!quality.contains(key)) quality[key] = number(value);
  }
  const auto& obs = calibration.accel.columns_observed;
  return {
      {"method", calib::to_string(calibration.method)},
      {"status", "ok"},
      {"mag", {{"matrix", matrix_json(calibration.mag.matrix)}, {"offset", vector_json(calibration.mag.offset_uT)}}},
      {"accel",
       {{"matrix", matrix_json(calibration.accel.matrix)},
        {"offset", vector_json(calibration.accel.offset_mps2)},
        {"columns_observed", {obs[0], obs[1], obs[2]}}}},
      {"quality", quality},
  };
}

calib::Calibration calibration_from_json(const nlohmann::json& json, std::string_view name) {
  if (!json.is_object()) throw InputError(fmt::format("{}: not a JSON object", name));
  calib::Calibration cal;
  if (!json.contains("method") || !json["method"].is_string()) {
    throw InputError(fmt::format("{}: missing string 'method'", name));
  }
  const auto method = calib::parse_method(json["method"].get<std::string>());
  if (!method) throw InputError(fmt::format("{}: unknown method '{}'", name, json["method"].get<std::string>()));
  cal.method = *method;
  for (const char* part : {"mag", "accel"}) {
    if (!json.contains(part) || !json[part].is_object() || !json[part].contains("matrix") ||
        !json[part].contains("offset")) {
      throw InputError(fmt::format("{}: missing '{}' with 'matrix' and 'offset'", name, part));
    }
  }
  cal.mag.matrix = matrix_from(json["mag"]["matrix"], name, "mag.matrix");
  cal.mag.offset_uT = vector_from(json["mag"]["offset"], name, "mag.offset");
  cal.accel.matrix = matrix_from(json["accel"]["matrix"], name, "accel.matrix");
  cal.accel.offset_mps2 = vector_from(json["accel"]["offset"], name, "accel.offset");
  if (json["accel"].contains("columns_observed")) {
    const auto& obs = json["accel"]["columns_observed"];
    if (!obs.is_array() || obs.size() != 3) throw InputError(fmt::format("{}: bad 'accel.columns_observed'", name));
    for (std::size_t i = 0; i < 3; ++i) {
      if (!obs[i].is_boolean()) throw InputError(fmt::format("{}: bad 'accel.columns_observed'", name));
      cal.accel.columns_observed[i] = obs[i].get<bool>();
    }
  }
  if (json.contains("quality") && json["quality"].is_object()) {
    const auto& q = json["quality"];
    const auto num = [&](const char* key, double& out) {
      if (q.contains(key) && q[key].is_number()) out = q[key].get<double>();
    };
    const auto count = [&](const char* key, std::size_t& out) {
      if (q.contains(key) && q[key].is_number_unsigned()) out = q[key].get<std::size_t>();
    };
    calib::Quality& o = cal.quality;
    count("samples_total", o.samples_total);
    count("samples_used", o.samples_used);
    count("samples_rejected", o.samples_rejected);
    num("mag_residual_rms", o.mag_residual_rms);
    num("field_magnitude_mean_uT", o.field_magnitude_mean_uT);
    num("field_magnitude_std_uT", o.field_magnitude_std_uT);
    num("dip_mean_deg", o.dip_mean_deg);
    num("dip_std_deg", o.dip_std_deg);
    num("gravity_mean_mps2", o.gravity_mean_mps2);
    num("gravity_std_mps2", o.gravity_std_mps2);
    num("rotation_angle_deg", o.rotation_angle_deg);
    num("predicted_heading_sigma_deg", o.predicted_heading_sigma_deg);
    if (q.contains("accel_route") && q["accel_route"].is_string()) o.accel_route = q["accel_route"].get<std::string>();
  }
  return cal;
}

namespace {

/// Writes all of `text` to `fd`; false with errno set on a write error.
bool write_all(int fd, std::string_view text) {
  std::size_t done = 0;
  while (done < text.size()) {
    const ssize_t n = ::write(fd, text.data() + done, text.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      return false;
    }
    done += static_cast<std::size_t>(n);
  }
  return true;
}

/// The file a path finally names: symlinks followed (relative targets against the link's
/// directory) up to 40 hops; a dangling link ends at the missing target.
fs::path follow_symlinks(const fs::path& path, const fs::path& shown) {
  fs::path p = path;
  for (int hops = 0; hops < 40; ++hops) {
    std::error_code ec;
    if (!fs::is_symlink(fs::symlink_status(p, ec))) return p;
    const fs::path target = fs::read_symlink(p, ec);
    if (ec) throw InputError(fmt::format("{}: cannot read the symbolic link ({})", shown.string(), ec.message()));
    p = target.is_absolute() ? target : p.parent_path() / target;
  }
  throw InputError(fmt::format("{}: too many levels of symbolic links", shown.string()));
}

/// A device, FIFO or socket: written in place, never created, truncated or replaced.
void write_through(const fs::path& target, const fs::path& shown, std::string_view text) {
  const int fd = ::open(target.c_str(), O_WRONLY | O_NOCTTY | O_CLOEXEC);
  if (fd < 0) throw InputError(fmt::format("{}: cannot open the output ({})", shown.string(), std::strerror(errno)));
  if (!write_all(fd, text)) {
    const int err = errno;
    ::close(fd);
    throw InputError(fmt::format("{}: cannot write the output ({})", shown.string(), std::strerror(err)));
  }
  if (::close(fd) != 0 && errno != EINTR)
    throw InputError(fmt::format("{}: cannot write the output ({})", shown.string(), std::strerror(errno)));
}

/// A new or regular file: a temporary file beside it, fsync, rename, fsync of the directory.
void replace_atomically(const fs::path& target, const fs::path& shown, std::string_view text, mode_t mode) {
  const fs::path tmp = target.string() + ".tmp-" + std::to_string(::getpid());
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, mode);
  if (fd < 0)
    throw InputError(fmt::format("{}: cannot create the output file ({})", shown.string(), std::strerror(errno)));
  ::fchmod(fd, mode);  // an existing file keeps its permissions, whatever the umask
  const auto fail = [&](const char* what, int err) {
    ::close(fd);
    std::error_code ec;
    fs::remove(tmp, ec);
    throw InputError(fmt::format("{}: {} ({})", shown.string(), what, std::strerror(err)));
  };
  if (!write_all(fd, text)) fail("cannot write the output file", errno);
  if (::fsync(fd) != 0) fail("cannot flush the output file", errno);
  if (::close(fd) != 0) {
    const int err = errno;
    std::error_code ec;
    fs::remove(tmp, ec);
    throw InputError(fmt::format("{}: cannot close the output file ({})", shown.string(), std::strerror(err)));
  }
  std::error_code ec;
  fs::rename(tmp, target, ec);
  if (ec) {
    std::error_code ignored;
    fs::remove(tmp, ignored);
    throw InputError(fmt::format("{}: cannot replace the output file ({})", shown.string(), ec.message()));
  }
  const fs::path dir = target.has_parent_path() ? target.parent_path() : fs::path(".");
  const int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    ::fsync(dfd);  // the rename itself durable
    ::close(dfd);
  }
}

}  // namespace

void write_file_atomically(const fs::path& path, std::string_view text) {
  if (path.empty()) throw InputError("an output path must not be empty");
  struct stat st {};
  if (::stat(path.c_str(), &st) == 0) {  // symlinks followed, /proc/self/fd/N included
    if (S_ISDIR(st.st_mode)) throw InputError(fmt::format("{}: is a directory, not an output file", path.string()));
    if (!S_ISREG(st.st_mode)) {
      write_through(path, path, text);  // /dev/stdout on a pipe or a terminal, a FIFO, a device
      return;
    }
    std::error_code ec;
    fs::path target = fs::canonical(path, ec);  // the regular file a symlink leads to
    if (ec) target = follow_symlinks(path, path);
    replace_atomically(target, path, text, st.st_mode & 07777);
    return;
  }
  if (errno != ENOENT)
    throw InputError(fmt::format("{}: cannot use as output ({})", path.string(), std::strerror(errno)));
  // A new file, or the missing target of a dangling symlink.
  replace_atomically(follow_symlinks(path, path), path, text, 0644);
}

}  // namespace compass::rig
