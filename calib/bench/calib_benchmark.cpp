// calib_benchmark: the paper's simulation (Sensors 2014, 14, 8485, section 5), regenerated
// through the product's calibrate() dispatcher, plus compute times.
//
// For every seed a random realistic unit (random_error_model: scale +-3 %, non-orthogonality
// +-0.5 deg, misalignment +-1 deg per axis, soft iron +-3 % diagonal and off-diagonal, hard iron
// +-30 uT, accelerometer scale +-2 %, non-orthogonality +-1.5 %, bias +-0.1 m/s^2) at a site
// like the paper's (50 uT, dip 60 deg: the SiteField defaults) is sampled once per position of the
// schedule, with Gaussian noise sigma * |field| on each magnetometer axis and sigma * g on each
// accelerometer axis. Each method calibrates through calibrate(); the result is verified on a
// noise-free sweep: 36 level headings, and 12 headings at pitch +30 and at -30 (tilted).
// Printed: median and 90th percentile over seeds of the peak heading error per sweep, the
// compute time per calibration, and the ellipsoid fit time against the number of samples.
//
// Usage: calib_benchmark [--seeds N] [--timing-repeats N] [--max-ellipsoid-samples N]
// Seeds start at a fixed base, so runs are reproducible.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include "compass/calib/calibration.hpp"
#include "compass/calib/cia.hpp"
#include "compass/calib/ellipsoid.hpp"
#include "compass/calib/heading.hpp"
#include "compass/calib/reference_fit.hpp"
#include "compass/calib/schedule.hpp"
#include "compass/calib/sensor_model.hpp"

namespace {

using namespace compass::calib;

constexpr std::uint64_t kSeedBase = 20140617;

struct Variant {
  std::string name;
  Method method;
  std::function<void(CalibrationOptions&)> configure;
};

struct Scenario {
  std::string name;
  std::vector<Attitude> schedule;
  double sigma;
};

struct Unit {
  SensorErrorModel model;
  SiteField site;
};

Unit random_unit(std::uint64_t seed, double sigma) {
  std::mt19937_64 rng(seed);
  Unit u;
  ErrorModelBounds bounds;
  bounds.mag_misalignment_deg = 1.0;
  bounds.soft_iron_off_diagonal = 0.03;
  bounds.mag_noise_sigma_rel = sigma;
  bounds.accel_noise_sigma_mps2 = sigma * u.site.gravity_mps2;
  u.model = random_error_model(rng, bounds);
  return u;
}

std::vector<Sample> sample_schedule(const Unit& u, const std::vector<Attitude>& schedule, std::mt19937_64* rng) {
  std::vector<Sample> samples;
  samples.reserve(schedule.size());
  int index = 0;
  for (const Attitude& a : schedule) {
    const RawReading r = simulate_reading(u.model, u.site, a, rng);
    samples.push_back(Sample{r.mag_uT, r.accel_mps2, a, index++});
  }
  return samples;
}

double percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const auto k = static_cast<std::size_t>(p * static_cast<double>(v.size() - 1) + 0.5);
  return v[std::min(k, v.size() - 1)];
}

double median_time_us(const std::function<void()>& f, int repeats) {
  std::vector<double> t;
  t.reserve(static_cast<std::size_t>(repeats));
  for (int i = 0; i < repeats; ++i) {
    const auto start = std::chrono::steady_clock::now();
    f();
    const auto stop = std::chrono::steady_clock::now();
    t.push_back(std::chrono::duration<double, std::micro>(stop - start).count());
  }
  return percentile(t, 0.5);
}

int parse_int(const char* flag, const char* value) {
  char* end = nullptr;
  const long v = value != nullptr ? std::strtol(value, &end, 10) : 0;
  if (value == nullptr || *end != '\0' || v <= 0) {
    std::fprintf(stderr, "calib_benchmark: %s needs a positive integer\n", flag);
    std::exit(2);
  }
  return static_cast<int>(v);
}

}  // namespace

int main(int argc, char** argv) {
  int seeds = 200;
  int repeats = 200;
  int max_ellipsoid = 1000000;
  for (int i = 1; i < argc; ++i) {
    const char* next = i + 1 < argc ? argv[i + 1] : nullptr;
    if (std::strcmp(argv[i], "--seeds") == 0) {
      seeds = parse_int(argv[i], next);
      ++i;
    } else if (std::strcmp(argv[i], "--timing-repeats") == 0) {
      repeats = parse_int(argv[i], next);
      ++i;
    } else if (std::strcmp(argv[i], "--max-ellipsoid-samples") == 0) {
      max_ellipsoid = parse_int(argv[i], next);
      ++i;
    } else {
      std::fprintf(stderr, "usage: calib_benchmark [--seeds N] [--timing-repeats N] [--max-ellipsoid-samples N]\n");
      return 2;
    }
  }

  const std::vector<Variant> variants{
      {"ellipsoid", Method::ellipsoid, [](CalibrationOptions&) {}},
      {"cia-linear", Method::cia_linear, [](CalibrationOptions&) {}},
      {"cia-linear (L-curve)", Method::cia_linear,
       [](CalibrationOptions& o) { o.cia_linear.lambda_rule = LambdaRule::l_curve; }},
      {"cia-linear (paper literal)", Method::cia_linear,
       [](CalibrationOptions& o) {
         o.cia_linear.rebuild_unobserved_row = false;
         o.cia_linear.normalize_h = false;
       }},
      {"cia", Method::cia, [](CalibrationOptions&) {}},
      {"reference", Method::reference, [](CalibrationOptions&) {}},
  };
  const std::vector<Scenario> scenarios{
      {"two-axis paper46, sigma 0.002", paper46_schedule(), 0.002},
      {"two-axis paper46, sigma 0.003", paper46_schedule(), 0.003},
      {"two-axis paper46, sigma 0.005", paper46_schedule(), 0.005},
      {"three-axis (42 positions), sigma 0.002", three_axis_schedule(), 0.002},
      {"three-axis (42 positions), sigma 0.005", three_axis_schedule(), 0.005},
  };
  std::vector<Attitude> level;
  std::vector<Attitude> tilted;
  for (const Attitude& a : level36_tilt30_schedule()) (a.pitch_deg == 0.0 ? level : tilted).push_back(a);

  std::printf("## Peak heading error over %d seeds (deg): median / 90th percentile\n\n", seeds);
  for (const Scenario& sc : scenarios) {
    std::printf("### %s\n\n", sc.name.c_str());
    std::printf("| method | level median | level p90 | tilted +-30 median | tilted p90 | failed |\n");
    std::printf("|---|---|---|---|---|---|\n");
    for (const Variant& v : variants) {
      std::vector<double> level_peak;
      std::vector<double> tilted_peak;
      int failed = 0;
      for (int s = 0; s < seeds; ++s) {
        const std::uint64_t seed = kSeedBase + static_cast<std::uint64_t>(s);
        const Unit unit = random_unit(seed, sc.sigma);
        std::mt19937_64 noise(seed ^ 0x9e3779b97f4a7c15ULL);
        const std::vector<Sample> cal = sample_schedule(unit, sc.schedule, &noise);
        CalibrationOptions options;
        v.configure(options);
        const CalibrationOutcome out = calibrate(cal, v.method, options);
        if (out.status != FitStatus::ok) {
          ++failed;
          continue;
        }
        const auto verify_level = sample_schedule(unit, level, nullptr);
        const auto verify_tilted = sample_schedule(unit, tilted, nullptr);
        level_peak.push_back(
            heading_error_stats(out.calibration.mag, out.calibration.accel, verify_level, 0.0).peak_abs_deg);
        tilted_peak.push_back(
            heading_error_stats(out.calibration.mag, out.calibration.accel, verify_tilted, 0.0).peak_abs_deg);
      }
      std::printf("| %s | %.3f | %.3f | %.3f | %.3f | %d |\n", v.name.c_str(), percentile(level_peak, 0.5),
                  percentile(level_peak, 0.9), percentile(tilted_peak, 0.5), percentile(tilted_peak, 0.9), failed);
    }
    std::printf("\n");
  }

  // Compute time for one calibration of the 46 paper positions.
  const Unit unit = random_unit(kSeedBase, 0.002);
  std::mt19937_64 noise(kSeedBase);
  const std::vector<Sample> cal = sample_schedule(unit, paper46_schedule(), &noise);
  std::printf("## Compute time, 46 samples (median of %d runs, microseconds)\n\n", repeats);
  std::printf("| method | calibrate() total | rotation step alone |\n|---|---|---|\n");
  const CalibrationOutcome ell = calibrate(cal, Method::ellipsoid);
  std::vector<Eigen::Vector3d> h;
  std::vector<Eigen::Vector3d> g;
  for (const Sample& s : cal) {
    h.push_back(apply(ell.calibration.mag, s.mag_raw_uT) / unit.site.magnitude_uT);
    g.push_back(-apply(ell.calibration.accel, s.accel_raw_mps2).normalized());
  }
  volatile double sink = 0.0;
  for (const Variant& v : variants) {
    if (v.name.find('(') != std::string::npos) continue;
    CalibrationOptions options;
    const double total = median_time_us(
        [&] { sink = sink + calibrate(cal, v.method, options).calibration.mag.matrix(0, 0); }, repeats);
    double step = 0.0;
    if (v.method == Method::cia_linear) {
      step = median_time_us([&] { sink = sink + solve_cia_linear(h, g).R(0, 0); }, repeats);
    } else if (v.method == Method::cia) {
      step = median_time_us([&] { sink = sink + solve_cia_so3(h, g).R(0, 0); }, repeats);
    } else if (v.method == Method::reference) {
      step = median_time_us([&] { sink = sink + fit_reference(cal).Q(0, 0); }, repeats);
    }
    std::printf("| %s | %.1f | %s |\n", v.name.c_str(), total,
                v.method == Method::ellipsoid ? "-" : std::to_string(static_cast<int>(step + 0.5)).c_str());
  }

  // Ellipsoid fit time against the number of samples (random attitudes, sigma 0.002).
  std::printf("\n## Ellipsoid fit time against sample count\n\n| samples | time (ms) | ns per sample |\n|---|---|---|\n");
  std::mt19937_64 rng(kSeedBase + 1);
  std::uniform_real_distribution<double> heading(0.0, 360.0);
  std::uniform_real_distribution<double> sin_pitch(-1.0, 1.0);
  std::uniform_real_distribution<double> roll(-180.0, 180.0);
  for (int count = 1000; count <= max_ellipsoid; count *= 10) {
    std::vector<Eigen::Vector3d> points;
    points.reserve(static_cast<std::size_t>(count));
    for (int i = 0; i < count; ++i) {
      const Attitude a{heading(rng), std::asin(sin_pitch(rng)) * 180.0 / 3.141592653589793, roll(rng)};
      points.push_back(simulate_reading(unit.model, unit.site, a, &rng).mag_uT);
    }
    const int reps = std::max(3, 20000 / count * 10);
    const double us = median_time_us([&] { sink = sink + fit_ellipsoid(points).center(0); }, std::min(reps, 200));
    std::printf("| %d | %.3f | %.1f |\n", count, us / 1000.0, us * 1000.0 / count);
  }
  return sink == 12345.678 ? 1 : 0;
}
