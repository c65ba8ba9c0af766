// Fuzz target: the samples CSV reader of `compass-rig calibrate` (rig/src/calibration_io.hpp).
//
// Input: one byte of options (which angle columns are read, how many rows are needed), then the
// file. A file is either refused with an InputError of one printable line, or read into samples
// that hold only finite numbers, one line number each, the pitch within [-90, 90]; and what the
// reader took must come back unchanged through the writer (format_samples_csv) and the reader.
// Any other exception escapes and counts as a crash.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <sstream>
#include <string>

#include "calibration_io.hpp"
#include "fuzz_check.hpp"

namespace {

using namespace compass::rig;
using compass::fuzz::check;

bool same(double a, double b) { return std::memcmp(&a, &b, sizeof a) == 0 || a == b; }

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size == 0) return 0;
  CsvReadOptions options;
  options.truth = static_cast<TruthColumns>(data[0] % 3);
  options.min_rows = (data[0] >> 2) & 0x0F;
  const std::string text(reinterpret_cast<const char*>(data) + 1, size - 1);

  SamplesTable table;
  try {
    std::istringstream in(text);
    table = parse_samples_csv(in, "fuzz.csv", options);
  } catch (const InputError& e) {
    compass::fuzz::check_one_line(e.what());
    return 0;
  }
  check(table.samples.size() >= options.min_rows, "at least min_rows samples");
  check(table.samples.size() == table.lines.size(), "one line number per sample");
  for (std::size_t i = 1; i < table.lines.size(); ++i) check(table.lines[i - 1] < table.lines[i], "line numbers increase");
  for (const auto& s : table.samples) {
    check(s.mag_raw_uT.allFinite() && s.accel_raw_mps2.allFinite(), "finite readings");
    check(s.truth.has_value() == table.has_truth, "every sample has truth, or none");
    if (options.truth == TruthColumns::ignore) check(!s.truth, "no truth read when ignored");
    if (s.truth) {
      check(std::isfinite(s.truth->heading_deg) && std::isfinite(s.truth->roll_deg), "finite angles");
      check(std::abs(s.truth->pitch_deg) <= 90.0, "pitch within [-90, 90]");
    }
  }

  // Written and read again: the same numbers, bit for bit (the writer's numbers round-trip).
  const std::string written = format_samples_csv(table.samples);
  SamplesTable again;
  try {
    std::istringstream in(written);
    CsvReadOptions read_back;
    read_back.min_rows = 0;
    again = parse_samples_csv(in, "written.csv", read_back);
  } catch (const InputError& e) {
    compass::fuzz::fail("the writer's CSV is refused by the reader", e.what());
  }
  check(again.samples.size() == table.samples.size(), "as many samples read back");
  if (!table.samples.empty()) check(again.has_truth == table.has_truth, "the truth read back as written");
  for (std::size_t i = 0; i < table.samples.size(); ++i) {
    const auto& a = table.samples[i];
    const auto& b = again.samples[i];
    for (int k = 0; k < 3; ++k) {
      check(same(a.mag_raw_uT(k), b.mag_raw_uT(k)) && same(a.accel_raw_mps2(k), b.accel_raw_mps2(k)),
            "readings read back bit for bit", written);
    }
    if (a.truth) {
      check(same(a.truth->heading_deg, b.truth->heading_deg) && same(a.truth->pitch_deg, b.truth->pitch_deg) &&
                same(a.truth->roll_deg, b.truth->roll_deg),
            "angles read back bit for bit", written);
    }
  }
  return 0;
}
