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
// Cramer-Rao bound on the level heading error (heading_bound.hpp) and each method's efficiency
// (bound / achieved), robustness to gross outliers, how often clean data lose a sample, the
// compute time per calibration at 46 and 1e5 samples, and the ellipsoid fit time against the
// number of samples.
//
// Usage: calib_benchmark [--seeds N] [--timing-repeats N] [--max-ellipsoid-samples N]
//                        [--clean-runs N] [--bound-draws N] [--large-samples N] [--method M]
//                        [--only SECTION]
// SECTION: accuracy, outliers, clean, timing; --method times one method only (ellipsoid, cia-linear,
// cia, cia-joint, reference). Seeds start at a fixed base, so runs are
// reproducible.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <functional>
#include <cmath>
#include <random>
#include <string>
#include <vector>

#include "compass/calib/calibration.hpp"
#include "compass/calib/cia.hpp"
#include "compass/calib/cia_joint.hpp"
#include "compass/calib/ellipsoid.hpp"
#include "compass/calib/heading.hpp"
#include "compass/calib/heading_bound.hpp"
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
  /// Told that the table has no roll axis (CalibrationOptions::two_axis_table).
  bool two_axis_table = false;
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

struct Timing {
  double median_us = 0.0;
  double min_us = 0.0;
  double cpu_median_us = 0.0;
};

// CPU time of the calling thread (us): what other processes on a shared machine hardly change.
double thread_cpu_us() {
  timespec t{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return static_cast<double>(t.tv_sec) * 1e6 + static_cast<double>(t.tv_nsec) / 1e3;
}

// Wall-clock time of f over `repeats` runs: median and minimum (on a shared machine the minimum
// is the figure least disturbed by other work), and the median thread CPU time.
Timing time_us(const std::function<void()>& f, int repeats) {
  std::vector<double> t;
  std::vector<double> cpu;
  t.reserve(static_cast<std::size_t>(repeats));
  cpu.reserve(static_cast<std::size_t>(repeats));
  for (int i = 0; i < repeats; ++i) {
    const double cpu_start = thread_cpu_us();
    const auto start = std::chrono::steady_clock::now();
    f();
    const auto stop = std::chrono::steady_clock::now();
    cpu.push_back(thread_cpu_us() - cpu_start);
    t.push_back(std::chrono::duration<double, std::micro>(stop - start).count());
  }
  return {percentile(t, 0.5), *std::min_element(t.begin(), t.end()), percentile(cpu, 0.5)};
}

double median_time_us(const std::function<void()>& f, int repeats) { return time_us(f, repeats).median_us; }

// Samples cycling through the schedule: `count` samples, noise from rng.
std::vector<Sample> sample_cycling(const Unit& u, const std::vector<Attitude>& schedule, std::size_t count,
                                   std::mt19937_64& rng) {
  std::vector<Sample> samples;
  samples.reserve(count);
  const std::size_t per = std::max<std::size_t>(1, count / schedule.size());
  for (std::size_t i = 0; i < count; ++i) {
    const std::size_t p = std::min(i / per, schedule.size() - 1);
    const RawReading r = simulate_reading(u.model, u.site, schedule[p], &rng);
    samples.push_back(Sample{r.mag_uT, r.accel_mps2, schedule[p], static_cast<int>(p)});
  }
  return samples;
}

double level_peak(const CalibrationOutcome& out, const std::vector<Sample>& verify) {
  return heading_error_stats(out.calibration.mag, out.calibration.accel, verify, 0.0).peak_abs_deg;
}

// Spikes of "up to 5 %": each chosen row gets, on one random axis of one sensor, a spike of
// random sign and a size log-uniform between 0.2 and 100 times the field (or g).
void add_spikes(std::vector<Sample>& samples, double fraction, const Unit& u, std::mt19937_64& rng) {
  std::vector<std::size_t> rows(samples.size());
  for (std::size_t i = 0; i < rows.size(); ++i) rows[i] = i;
  std::shuffle(rows.begin(), rows.end(), rng);
  const auto count = static_cast<std::size_t>(std::round(fraction * static_cast<double>(samples.size())));
  std::uniform_int_distribution<int> axis(0, 5);
  std::uniform_real_distribution<double> log_size(std::log(0.2), std::log(100.0));
  std::bernoulli_distribution sign(0.5);
  for (std::size_t k = 0; k < count; ++k) {
    Sample& s = samples[rows[k]];
    const int a = axis(rng);
    const double size = std::exp(log_size(rng)) * (sign(rng) ? 1.0 : -1.0);
    if (a < 3) {
      s.mag_raw_uT(a) += size * u.site.magnitude_uT;
    } else {
      s.accel_raw_mps2(a - 3) += size * u.site.gravity_mps2;
    }
  }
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
  int clean_runs = 1000;
  int bound_draws = 20;
  int large_samples = 100000;
  std::string only;
  std::string timing_method;  // empty: every method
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
    } else if (std::strcmp(argv[i], "--clean-runs") == 0) {
      clean_runs = parse_int(argv[i], next);
      ++i;
    } else if (std::strcmp(argv[i], "--bound-draws") == 0) {
      bound_draws = parse_int(argv[i], next);
      ++i;
    } else if (std::strcmp(argv[i], "--large-samples") == 0) {
      large_samples = parse_int(argv[i], next);
      ++i;
    } else if (std::strcmp(argv[i], "--method") == 0 && next != nullptr) {
      timing_method = next;
      ++i;
    } else if (std::strcmp(argv[i], "--only") == 0 && next != nullptr) {
      only = next;
      ++i;
    } else {
      std::fprintf(stderr,
                   "usage: calib_benchmark [--seeds N] [--timing-repeats N] [--max-ellipsoid-samples N] "
                   "[--clean-runs N] [--bound-draws N] [--large-samples N] [--method M] "
                   "[--only accuracy|outliers|clean|timing]\n");
      return 2;
    }
  }
  auto section = [&](const char* name) { return only.empty() || only == name; };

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
      {"cia-joint", Method::cia_joint, [](CalibrationOptions&) {}},
      {"reference", Method::reference, [](CalibrationOptions&) {}},
  };
  // The accuracy tables add cia-joint told that the table has no roll axis (on the three-axis
  // table the data contradict it, and the fit must be the roll-unknown one).
  std::vector<Variant> accuracy_variants = variants;
  accuracy_variants.insert(accuracy_variants.end() - 1,
                           Variant{"cia-joint, two-axis table (roll known)", Method::cia_joint,
                                   [](CalibrationOptions& o) { o.two_axis_table = true; }, true});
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

  if (section("accuracy")) {
  std::printf("## Peak heading error over %d seeds (deg): median / 90th percentile\n\n", seeds);
  std::printf("Efficiency: the Cramer-Rao bound over the achieved figure (1 = efficient), for the median peak\n"
              "level error and for the RMS level error (root mean square over seeds and headings).\n\n");
  for (const Scenario& sc : scenarios) {
    // The bound per seed: the same unit, schedule and noise; its median peak from draws of
    // N(0, P), pooled over seeds; its RMS exact. On a two-axis table (roll 0 everywhere) the
    // reference-free methods know every roll: their bound is the one with the roll known.
    const bool two_axis = std::all_of(sc.schedule.begin(), sc.schedule.end(), [](const Attitude& a) { return a.roll_deg == 0.0; });
    std::vector<double> bound_peaks;
    std::vector<double> free_peaks;
    std::vector<double> roll_peaks;
    double free_ms = 0.0;
    double roll_ms = 0.0;
    double bound_ms = 0.0;
    double bound_mag_ms = 0.0;
    double bound_acc_ms = 0.0;
    for (int s = 0; s < seeds; ++s) {
      const std::uint64_t seed = kSeedBase + static_cast<std::uint64_t>(s);
      const Unit unit = random_unit(seed, sc.sigma);
      HeadingBoundOptions bo;
      bo.mag_noise_sigma_uT = sc.sigma * unit.site.magnitude_uT;
      bo.accel_noise_sigma_mps2 = sc.sigma * unit.site.gravity_mps2;
      const HeadingBound b = level_heading_bound(unit.model, unit.site, sc.schedule, bo);
      std::mt19937_64 draw_rng(seed ^ 0x5bd1e995ULL);
      const std::vector<double> peaks = peak_draws(b, bound_draws, draw_rng);
      bound_peaks.insert(bound_peaks.end(), peaks.begin(), peaks.end());
      bound_ms += b.rms_deg * b.rms_deg;
      HeadingBoundOptions fo = bo;
      fo.attitudes_unknown = true;
      const HeadingBound fb = level_heading_bound(unit.model, unit.site, sc.schedule, fo);
      const std::vector<double> fpeaks = peak_draws(fb, bound_draws, draw_rng);
      free_peaks.insert(free_peaks.end(), fpeaks.begin(), fpeaks.end());
      free_ms += fb.rms_deg * fb.rms_deg;
      if (two_axis) {
        HeadingBoundOptions ro = fo;
        ro.roll_known = true;
        const HeadingBound rb = level_heading_bound(unit.model, unit.site, sc.schedule, ro);
        // Its own draws, so that the other bounds' figures do not depend on this one.
        std::mt19937_64 roll_rng(seed ^ 0x27d4eb2fULL);
        const std::vector<double> rpeaks = peak_draws(rb, bound_draws, roll_rng);
        roll_peaks.insert(roll_peaks.end(), rpeaks.begin(), rpeaks.end());
        roll_ms += rb.rms_deg * rb.rms_deg;
      }
      bound_mag_ms += b.mag_rms_deg * b.mag_rms_deg;
      bound_acc_ms += b.accel_rms_deg * b.accel_rms_deg;
    }
    const double bound_median = percentile(bound_peaks, 0.5);
    const double bound_rms = std::sqrt(bound_ms / seeds);
    const double free_median = percentile(free_peaks, 0.5);
    const double free_rms = std::sqrt(free_ms / seeds);
    const double roll_median = percentile(roll_peaks, 0.5);
    const double roll_rms = std::sqrt(roll_ms / seeds);
    // The reference-free methods' own bound.
    const double ref_free_median = two_axis ? roll_median : free_median;
    const double ref_free_rms = two_axis ? roll_rms : free_rms;
    std::printf("### %s\n\n", sc.name.c_str());
    std::printf("| method | level median | level p90 | tilted +-30 median | tilted p90 | failed | level RMS | "
                "efficiency (median) | efficiency (RMS) | reference-free efficiency (median) | "
                "reference-free efficiency (RMS) | own-model efficiency (median) | own-model efficiency (RMS) | "
                "roll-known fits |\n");
    std::printf("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for (const Variant& v : accuracy_variants) {
      std::vector<double> level_peak;
      std::vector<double> tilted_peak;
      double level_ms = 0.0;
      int failed = 0;
      int roll_known_fits = 0;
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
        for (const auto& [name, value] : out.calibration.quality.extra) {
          if (name == "cia_joint_roll_known" && value == 1.0) ++roll_known_fits;
        }
        const auto verify_level = sample_schedule(unit, level, nullptr);
        const auto verify_tilted = sample_schedule(unit, tilted, nullptr);
        const HeadingErrorStats ls = heading_error_stats(out.calibration.mag, out.calibration.accel, verify_level, 0.0);
        level_peak.push_back(ls.peak_abs_deg);
        level_ms += ls.rms_deg * ls.rms_deg;
        tilted_peak.push_back(
            heading_error_stats(out.calibration.mag, out.calibration.accel, verify_tilted, 0.0).peak_abs_deg);
      }
      const double median = percentile(level_peak, 0.5);
      const double rms = level_peak.empty() ? 0.0 : std::sqrt(level_ms / static_cast<double>(level_peak.size()));
      const bool free_method = v.method != Method::reference && rms > 0.0;
      char free_median_eff[32] = "-";
      char free_rms_eff[32] = "-";
      if (free_method) {
        std::snprintf(free_median_eff, sizeof free_median_eff, "%.2f", ref_free_median / median);
        std::snprintf(free_rms_eff, sizeof free_rms_eff, "%.2f", ref_free_rms / rms);
      }
      // Against the bound of the model the method itself assumes: attitudes known (reference),
      // roll known (told of a two-axis table, and the fit used it), attitudes unknown (the rest).
      const bool uses_roll = v.two_axis_table && two_axis && roll_known_fits > 0;
      const double own_median = v.method == Method::reference ? bound_median : uses_roll ? roll_median : free_median;
      const double own_rms = v.method == Method::reference ? bound_rms : uses_roll ? roll_rms : free_rms;
      std::printf("| %s | %.3f | %.3f | %.3f | %.3f | %d | %.3f | %.2f | %.2f | %s | %s | %.2f | %.2f | %d |\n",
                  v.name.c_str(), median, percentile(level_peak, 0.9), percentile(tilted_peak, 0.5),
                  percentile(tilted_peak, 0.9), failed, rms, median > 0.0 ? bound_median / median : 0.0,
                  rms > 0.0 ? bound_rms / rms : 0.0, free_median_eff, free_rms_eff,
                  median > 0.0 ? own_median / median : 0.0, rms > 0.0 ? own_rms / rms : 0.0, roll_known_fits);
    }
    std::printf("| Cramer-Rao bound, attitudes known | %.3f | %.3f | | | | %.3f | 1 | 1 | | | | | |\n", bound_median,
                percentile(bound_peaks, 0.9), bound_rms);
    std::printf("| Cramer-Rao bound, attitudes unknown%s | %.3f | %.3f | | | | %.3f | | | %s | %s | | | |\n",
                two_axis ? " (roll too)" : "", free_median, percentile(free_peaks, 0.9), free_rms, two_axis ? "" : "1",
                two_axis ? "" : "1");
    if (two_axis) {
      std::printf("| Cramer-Rao bound, attitudes unknown, roll known | %.3f | %.3f | | | | %.3f | | | 1 | 1 | | | |\n",
                  roll_median, percentile(roll_peaks, 0.9), roll_rms);
    }
    std::printf("\n");
    std::printf("Bound RMS level error %.4f deg: magnetometer %.4f, accelerometer %.4f (as RMS).\n\n", bound_rms,
                std::sqrt(bound_mag_ms / seeds), std::sqrt(bound_acc_ms / seeds));
  }
  }

  if (section("outliers")) {
    // paper46 x 10 samples (460 rows, as on the rig), sigma 0.002.
    const std::vector<Attitude> schedule = paper46_schedule();
    std::vector<Attitude> ten;
    for (const Attitude& a : schedule) {
      for (int k = 0; k < 10; ++k) ten.push_back(a);
    }
    struct Corruption {
      std::string name;
      std::function<void(std::vector<Sample>&, const Unit&, std::mt19937_64&)> apply;
    };
    const std::vector<Corruption> corruptions{
        {"clean", [](std::vector<Sample>&, const Unit&, std::mt19937_64&) {}},
        {"row 101 mx = 5000", [](std::vector<Sample>& c, const Unit&, std::mt19937_64&) { c[101].mag_raw_uT.x() = 5000.0; }},
        {"row 101 mx = 200", [](std::vector<Sample>& c, const Unit&, std::mt19937_64&) { c[101].mag_raw_uT.x() = 200.0; }},
        {"row 101 mx = 1e30", [](std::vector<Sample>& c, const Unit&, std::mt19937_64&) { c[101].mag_raw_uT.x() = 1e30; }},
        {"1 % spikes", [](std::vector<Sample>& c, const Unit& u, std::mt19937_64& r) { add_spikes(c, 0.01, u, r); }},
        {"5 % spikes", [](std::vector<Sample>& c, const Unit& u, std::mt19937_64& r) { add_spikes(c, 0.05, u, r); }},
    };
    std::printf("## Gross outliers: paper46 x 10 samples (460 rows), sigma 0.002, %d seeds\n\n", seeds);
    std::printf("Median peak level heading error (deg) / runs not ok / median samples rejected. Spikes: on one\n"
                "random axis, random sign, log-uniform 0.2-100 x the field (or g).\n\n");
    std::printf("| method |");
    for (const auto& c : corruptions) std::printf(" %s |", c.name.c_str());
    std::printf("\n|---|");
    for (std::size_t k = 0; k < corruptions.size(); ++k) std::printf("---|");
    std::printf("\n");
    for (const Variant& v : variants) {
      if (v.name.find('(') != std::string::npos) continue;
      std::printf("| %s |", v.name.c_str());
      for (const auto& c : corruptions) {
        std::vector<double> peaks;
        std::vector<double> rejected;
        int not_ok = 0;
        for (int s = 0; s < seeds; ++s) {
          const std::uint64_t seed = kSeedBase + static_cast<std::uint64_t>(s);
          const Unit unit = random_unit(seed, 0.002);
          std::mt19937_64 noise(seed ^ 0x9e3779b97f4a7c15ULL);
          std::vector<Sample> cal = sample_schedule(unit, ten, &noise);
          std::mt19937_64 spike_rng(seed ^ 0x2545f4914f6cdd1dULL);
          c.apply(cal, unit, spike_rng);
          const CalibrationOutcome out = calibrate(cal, v.method);
          if (out.status != FitStatus::ok) {
            ++not_ok;
            continue;
          }
          peaks.push_back(level_peak(out, sample_schedule(unit, level, nullptr)));
          rejected.push_back(static_cast<double>(out.calibration.quality.samples_rejected));
        }
        std::printf(" %.3f / %d / %.0f |", percentile(peaks, 0.5), not_ok, percentile(rejected, 0.5));
      }
      std::printf("\n");
    }
    std::printf("\n");
  }

  if (section("clean")) {
    // How often clean Gaussian data lose a good sample.
    struct CleanCase {
      std::string name;
      std::vector<Attitude> schedule;
      int per_position;
      double sigma;
    };
    const std::vector<CleanCase> cases{{"paper46 x 10, sigma 0.002", paper46_schedule(), 10, 0.002},
                                       {"paper46 x 10, sigma 0.005", paper46_schedule(), 10, 0.005},
                                       {"three-axis x 10, sigma 0.002", three_axis_schedule(), 10, 0.002},
                                       {"paper46 x 1, sigma 0.002", paper46_schedule(), 1, 0.002}};
    std::printf("## Clean Gaussian data: runs that rejected at least one sample, of %d runs\n\n", clean_runs);
    std::printf("| method |");
    for (const auto& c : cases) std::printf(" %s |", c.name.c_str());
    std::printf("\n|---|");
    for (std::size_t k = 0; k < cases.size(); ++k) std::printf("---|");
    std::printf("\n");
    for (const Variant& v : variants) {
      if (v.name.find('(') != std::string::npos) continue;
      std::printf("| %s |", v.name.c_str());
      for (const auto& c : cases) {
        std::vector<Attitude> rows;
        for (const Attitude& a : c.schedule) {
          for (int k = 0; k < c.per_position; ++k) rows.push_back(a);
        }
        int runs_with_rejection = 0;
        int not_ok = 0;
        for (int s = 0; s < clean_runs; ++s) {
          const std::uint64_t seed = kSeedBase + 1000003ULL * static_cast<std::uint64_t>(s + 1);
          const Unit unit = random_unit(seed, c.sigma);
          std::mt19937_64 noise(seed ^ 0x9e3779b97f4a7c15ULL);
          const CalibrationOutcome out = calibrate(sample_schedule(unit, rows, &noise), v.method);
          if (out.status != FitStatus::ok) {
            ++not_ok;
          } else if (out.calibration.quality.samples_rejected > 0) {
            ++runs_with_rejection;
          }
        }
        std::printf(" %d", runs_with_rejection);
        if (not_ok > 0) std::printf(" (%d not ok)", not_ok);
        std::printf(" |");
      }
      std::printf("\n");
    }
    std::printf("\n");
  }

  if (!section("timing")) return 0;
  // Compute time for one calibration of the 46 paper positions.
  const Unit unit = random_unit(kSeedBase, 0.002);
  std::mt19937_64 noise(kSeedBase);
  const std::vector<Sample> cal = sample_schedule(unit, paper46_schedule(), &noise);
  std::printf("## Compute time, 46 samples (%d runs, microseconds)\n\n", repeats);
  std::printf("| method | calibrate() median | calibrate() min | calibrate() CPU median | rotation step alone (median) |\n"
              "|---|---|---|---|---|\n");
  const CalibrationOutcome ell = calibrate(cal, Method::ellipsoid);
  std::vector<Eigen::Vector3d> h;
  std::vector<Eigen::Vector3d> g;
  for (const Sample& s : cal) {
    h.push_back(apply(ell.calibration.mag, s.mag_raw_uT) / unit.site.magnitude_uT);
    g.push_back(-apply(ell.calibration.accel, s.accel_raw_mps2).normalized());
  }
  volatile double sink = 0.0;
  const auto timed = [&](const Variant& v) {
    return v.name.find('(') == std::string::npos && (timing_method.empty() || v.name == timing_method);
  };
  for (const Variant& v : variants) {
    if (!timed(v)) continue;
    CalibrationOptions options;
    const Timing total =
        time_us([&] { sink = sink + calibrate(cal, v.method, options).calibration.mag.matrix(0, 0); }, repeats);
    double step = 0.0;
    if (v.method == Method::cia_linear) {
      step = median_time_us([&] { sink = sink + solve_cia_linear(h, g).R(0, 0); }, repeats);
    } else if (v.method == Method::cia) {
      step = median_time_us([&] { sink = sink + solve_cia_so3(h, g).R(0, 0); }, repeats);
    } else if (v.method == Method::cia_joint) {
      const CalibrationOutcome c = calibrate(cal, Method::cia);
      CiaJointStart start;
      start.mag_matrix = c.calibration.mag.matrix;
      start.mag_offset_uT = c.calibration.mag.offset_uT;
      start.accel_matrix = c.calibration.accel.matrix;
      start.accel_offset_mps2 = c.calibration.accel.offset_mps2;
      start.accel_columns_observed = c.calibration.accel.columns_observed;
      std::vector<Eigen::Vector3d> m_raw;
      std::vector<Eigen::Vector3d> a_raw;
      for (const Sample& smp : cal) {
        m_raw.push_back(smp.mag_raw_uT);
        a_raw.push_back(smp.accel_raw_mps2);
      }
      step = median_time_us(
          [&] {
            sink = sink + fit_cia_joint(m_raw, a_raw, start, c.calibration.quality.field_magnitude_mean_uT,
                                        kStandardGravity_mps2)
                              .mag_matrix(0, 0);
          },
          repeats);
    } else if (v.method == Method::reference) {
      step = median_time_us([&] { sink = sink + fit_reference(cal).Q(0, 0); }, repeats);
    }
    std::printf("| %s | %.1f | %.1f | %.1f | %s |\n", v.name.c_str(), total.median_us, total.min_us, total.cpu_median_us,
                v.method == Method::ellipsoid ? "-" : std::to_string(static_cast<int>(step + 0.5)).c_str());
  }

  // Compute time at a large sample count (paper46 positions cycled), in process.
  {
    std::mt19937_64 big_rng(kSeedBase + 7);
    const std::vector<Sample> big = sample_cycling(unit, paper46_schedule(), static_cast<std::size_t>(large_samples), big_rng);
    std::printf("\n## Compute time, %d samples (11 runs, milliseconds)\n\n| method | calibrate() median | calibrate() min | "
                "calibrate() CPU median |\n|---|---|---|---|\n",
                large_samples);
    for (const Variant& v : variants) {
      if (!timed(v)) continue;
      const Timing t = time_us([&] { sink = sink + calibrate(big, v.method).calibration.mag.matrix(0, 0); }, 11);
      std::printf("| %s | %.1f | %.1f | %.1f |\n", v.name.c_str(), t.median_us / 1000.0, t.min_us / 1000.0,
                  t.cpu_median_us / 1000.0);
    }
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
