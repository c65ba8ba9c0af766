// One-dimensional minimisation used by the fits (Tikhonov lambda in cia.cpp, dip angle in
// reference_fit.cpp): a uniform grid finds the basin, golden-section search refines it.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

namespace compass::calib::detail {

/// Minimises `objective` over [lo, hi]: evaluates it at grid_intervals + 1 evenly spaced
/// nodes, then runs golden_iterations golden-section steps in the bracket around the best
/// node. Returns the refined point, or the best node if refinement did not improve on it.
template <class F>
double minimize_on_grid_then_golden(F&& objective, double lo, double hi, int grid_intervals, int golden_iterations) {
  const double step = (hi - lo) / grid_intervals;
  double best_t = lo;
  double best_v = std::numeric_limits<double>::max();
  for (int k = 0; k <= grid_intervals; ++k) {
    const double t = lo + step * k;
    const double v = objective(t);
    if (v < best_v) {
      best_v = v;
      best_t = t;
    }
  }
  double a = std::max(lo, best_t - step);
  double b = std::min(hi, best_t + step);
  const double phi = (std::sqrt(5.0) - 1.0) / 2.0;
  double c = b - phi * (b - a);
  double d = a + phi * (b - a);
  double fc = objective(c);
  double fd = objective(d);
  for (int it = 0; it < golden_iterations; ++it) {
    if (fc < fd) {
      b = d;
      d = c;
      fd = fc;
      c = b - phi * (b - a);
      fc = objective(c);
    } else {
      a = c;
      c = d;
      fc = fd;
      d = a + phi * (b - a);
      fd = objective(d);
    }
  }
  const double t = 0.5 * (a + b);
  return objective(t) <= best_v ? t : best_t;
}

}  // namespace compass::calib::detail
