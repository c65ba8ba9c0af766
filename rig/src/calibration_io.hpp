// Files of the calibration: the samples CSV in, the Calibration JSON out (docs/cli-calibrate.md).
//
// Samples CSV: a header line naming the columns (any order, extra columns ignored)
// heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az; one sample per row; mag in uT, accel in
// m/s^2 (specific force), body frame FRD, angles = encoder truth with the heading relative to
// magnetic north. Consecutive rows with the same angles form one table position. Every
// problem throws InputError whose what() is one line "FILE:LINE: reason".
// Calibration JSON: {"method", "mag": {"matrix", "offset"}, "accel": {"matrix", "offset",
// "columns_observed"}, "quality": {...}, ...}, row-major matrices, m_cal = matrix (m - offset).
// Output files are written atomically (temporary file, fsync, rename); devices, FIFOs and
// sockets are written through, never replaced.
#pragma once

#include <cstddef>
#include <filesystem>
#include <iosfwd>
#include <span>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "compass/calib/calibration.hpp"
#include "compass/calib/sample.hpp"

namespace compass::rig {

/// A bad input file; what() is "FILE:LINE: reason" (or "FILE: reason").
class InputError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// Whether the angle columns are read.
enum class TruthColumns {
  ignore,      ///< never read (reference-free methods): the columns may be missing or anything
  if_present,  ///< read heading_deg and pitch_deg (roll_deg optional, 0) when both are present
  required,    ///< heading_deg and pitch_deg must be present (roll_deg optional, 0 if missing)
};

struct CsvReadOptions {
  TruthColumns truth = TruthColumns::if_present;
  std::size_t min_rows = 10;
};

struct SamplesTable {
  std::vector<calib::Sample> samples;
  /// 1-based line number of each sample in the file.
  std::vector<std::size_t> lines;
  bool has_truth = false;
};

inline constexpr std::string_view kSamplesCsvHeader = "heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az";

/// Parses samples CSV text; `name` is used in error messages.
SamplesTable parse_samples_csv(std::istream& in, std::string_view name, const CsvReadOptions& options = {});

/// Reads a samples CSV file (InputError if it cannot be opened).
SamplesTable read_samples_csv(const std::filesystem::path& path, const CsvReadOptions& options = {});

/// Samples in the CSV contract, numbers written losslessly (shortest round-trip form).
/// Samples without truth get empty angle cells.
std::string format_samples_csv(std::span<const calib::Sample> samples);

/// The Calibration JSON of the contract (method, mag, accel, quality) plus "status".
nlohmann::json calibration_to_json(const calib::Calibration& calibration);

/// Reads back what calibration_to_json wrote (method, mag, accel; quality's named numbers).
/// Throws InputError naming `name` on a malformed document.
calib::Calibration calibration_from_json(const nlohmann::json& json, std::string_view name = "calibration");

/// Writes `text` to `path` (docs/cli-calibrate.md, "Output files"). A new or regular file is
/// replaced through a temporary file in the same directory, fsync, rename: a reader sees the old
/// file or the complete new one, never a partial one. A symbolic link is followed: what it leads
/// to is what gets written (a regular file replaced atomically in its own directory, the link
/// left as it is; a dangling link's target created). A device, FIFO or socket (also through
/// /dev/stdout) is written in place, never created, truncated or replaced. Any failure throws InputError (one line) and leaves no temporary file.
void write_file_atomically(const std::filesystem::path& path, std::string_view text);

}  // namespace compass::rig
