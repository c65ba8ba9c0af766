// The visiting order of a phase (visit_order.hpp).
#include "compass/rig/station/visit_order.hpp"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <limits>

#include "compass/calib/attitude.hpp"

namespace compass::rig {

using drivers::AxisAngles;

namespace {

constexpr double kInfinity = std::numeric_limits<double>::infinity();
constexpr double kImprovement_s = 1e-9;  ///< less than this is no improvement (rounding)
constexpr int kMaxOrOptStretch = 3;
/// Moves evaluated by one local search at most: it runs on the run's I/O thread, which the
/// heartbeat shares, so a long schedule gets a shorter search (a count, so still deterministic).
constexpr long kSearchBudgetMoves = 5'000'000;

AxisMotion effective(AxisMotion axis, double table_rate_deg_per_s) {
  axis.rate_deg_per_s = std::min(axis.rate_deg_per_s, table_rate_deg_per_s);
  return axis;
}

/// The move costs of one phase: a matrix when every move's cost depends on its two ends only
/// (a freely turning heading), the pose walked along the order otherwise.
class Costs {
 public:
  Costs(const TablePose& start, const std::vector<AxisAngles>& positions, const MotionLimits& limits)
      : start_(start), positions_(positions), limits_(limits), n_(static_cast<int>(positions.size())) {
    if (limits.heading_wrapped()) return;
    const std::size_t n = static_cast<std::size_t>(n_);
    matrix_.assign((n + 1) * n, 0.0);
    for (int j = 0; j < n_; ++j) at(n_, j) = table_move(start, positions[static_cast<std::size_t>(j)], limits).time_s;
    for (int i = 0; i < n_; ++i) {
      const TablePose from = pose_at(positions[static_cast<std::size_t>(i)]);
      for (int j = 0; j < n_; ++j) at(i, j) = table_move(from, positions[static_cast<std::size_t>(j)], limits).time_s;
    }
  }

  double total(const std::vector<int>& order) const {
    if (!matrix_.empty()) {
      double t = 0.0;
      int from = n_;
      for (int k : order) {
        t += at(from, k);
        from = k;
      }
      return t;
    }
    return order_move_time_s(start_, positions_, order, limits_);
  }

  /// The cheapest next position from `from` (n_ = the start) among those not `used`.
  int nearest(int from, const TablePose& pose, const std::vector<bool>& used) const {
    int best = -1;
    double best_s = kInfinity;
    for (int j = 0; j < n_; ++j) {
      if (used[static_cast<std::size_t>(j)]) continue;
      const double t = matrix_.empty() ? table_move(pose, positions_[static_cast<std::size_t>(j)], limits_).time_s
                                       : at(from, j);
      if (best < 0 || t < best_s) {
        best = j;
        best_s = t;
      }
    }
    return best;
  }

  int size() const { return n_; }
  const std::vector<AxisAngles>& positions() const { return positions_; }
  const MotionLimits& limits() const { return limits_; }
  const TablePose& start() const { return start_; }

 private:
  double& at(int i, int j) { return matrix_[static_cast<std::size_t>(i) * static_cast<std::size_t>(n_) + static_cast<std::size_t>(j)]; }
  double at(int i, int j) const {
    return matrix_[static_cast<std::size_t>(i) * static_cast<std::size_t>(n_) + static_cast<std::size_t>(j)];
  }

  TablePose start_;
  const std::vector<AxisAngles>& positions_;
  const MotionLimits& limits_;
  int n_;
  std::vector<double> matrix_;  ///< (n + 1) x n: row n is the start
};

std::vector<int> nearest_neighbour(const Costs& costs) {
  const int n = costs.size();
  std::vector<int> order;
  order.reserve(static_cast<std::size_t>(n));
  std::vector<bool> used(static_cast<std::size_t>(n), false);
  TablePose pose = costs.start();
  int from = n;
  for (int step = 0; step < n; ++step) {
    const int next = costs.nearest(from, pose, used);
    used[static_cast<std::size_t>(next)] = true;
    order.push_back(next);
    pose = table_move(pose, costs.positions()[static_cast<std::size_t>(next)], costs.limits()).end;
    from = next;
  }
  return order;
}

/// 2-opt and Or-opt, first improvement in a fixed scan, until neither improves.
void improve(const Costs& costs, std::vector<int>& order) {
  const int n = static_cast<int>(order.size());
  long budget = kSearchBudgetMoves;
  const auto total = [&](const std::vector<int>& o) {
    budget -= n;
    return costs.total(o);
  };
  double best = total(order);
  std::vector<int> trial;
  bool improved = true;
  while (improved && budget > 0) {
    improved = false;
    for (int i = 0; i + 1 < n && budget > 0; ++i) {
      for (int j = i + 1; j < n; ++j) {
        trial = order;
        std::reverse(trial.begin() + i, trial.begin() + j + 1);
        const double t = total(trial);
        if (t < best - kImprovement_s) {
          order.swap(trial);
          best = t;
          improved = true;
        }
      }
    }
    for (int len = 1; len <= kMaxOrOptStretch && len < n && budget > 0; ++len) {
      for (int i = 0; i + len <= n && budget > 0; ++i) {
        for (int reversed = 0; reversed < 2; ++reversed) {
          // Take order[i, i + len) out and put it back before the k-th of what is left.
          std::vector<int> stretch(order.begin() + i, order.begin() + i + len);
          if (reversed) std::reverse(stretch.begin(), stretch.end());
          std::vector<int> rest;
          rest.reserve(static_cast<std::size_t>(n - len));
          rest.insert(rest.end(), order.begin(), order.begin() + i);
          rest.insert(rest.end(), order.begin() + i + len, order.end());
          for (int k = 0; k <= n - len; ++k) {
            if (k == i && !reversed) continue;  // where it was
            trial = rest;
            trial.insert(trial.begin() + k, stretch.begin(), stretch.end());
            const double t = total(trial);
            if (t < best - kImprovement_s) {
              order.swap(trial);
              best = t;
              improved = true;
              break;
            }
          }
          if (improved) break;
        }
        if (improved) break;
      }
      if (improved) break;
    }
  }
}

}  // namespace

MotionLimits motion_limits(const TurntableConfig& t) {
  MotionLimits m;
  m.heading = effective(t.heading_motion, t.max_rate_deg_per_s);
  m.pitch = effective(t.pitch_motion, t.max_rate_deg_per_s);
  m.roll = effective(t.roll_motion, t.max_rate_deg_per_s);
  m.heading_min_deg = t.heading_min_deg;
  m.heading_max_deg = t.heading_max_deg;
  return m;
}

double profile_time_s(double distance_deg, const AxisMotion& axis) {
  const double d = std::abs(distance_deg);
  if (d <= 0.0) return 0.0;
  const double v = axis.rate_deg_per_s;
  const double a = axis.accel_deg_per_s2;
  if (d >= v * v / a) return d / v + v / a;  // trapezoid: accelerate, cruise, decelerate
  return 2.0 * std::sqrt(d / a);              // triangle: the rate is never reached
}

TablePose pose_at(const AxisAngles& setpoint) {
  return {calib::wrap_deg_360(setpoint.heading_deg), setpoint.pitch_deg, setpoint.roll_deg};
}

Move table_move(const TablePose& from, const AxisAngles& to, const MotionLimits& limits) {
  const double short_way = calib::wrap_deg_180(to.heading_deg - from.heading_unwrapped_deg);
  double heading_target = from.heading_unwrapped_deg + short_way;
  if (limits.heading_wrapped()) {
    // The shorter of the two ways round that ends inside the travel.
    const double lo = *limits.heading_min_deg;
    const double hi = *limits.heading_max_deg;
    const double long_way = short_way > 0.0 ? short_way - 360.0 : short_way + 360.0;
    const double a = from.heading_unwrapped_deg + short_way;
    const double b = from.heading_unwrapped_deg + long_way;
    const bool a_ok = a >= lo - 1e-9 && a <= hi + 1e-9;
    const bool b_ok = b >= lo - 1e-9 && b <= hi + 1e-9;
    if (a_ok) {
      heading_target = a;
    } else if (b_ok) {
      heading_target = b;
    } else {
      return {kInfinity, from};
    }
  }
  Move m;
  m.end = {heading_target, to.pitch_deg, to.roll_deg};
  m.time_s = std::max({profile_time_s(heading_target - from.heading_unwrapped_deg, limits.heading),
                       profile_time_s(to.pitch_deg - from.pitch_deg, limits.pitch),
                       profile_time_s(to.roll_deg - from.roll_deg, limits.roll)});
  return m;
}

double order_move_time_s(const TablePose& start, const std::vector<AxisAngles>& positions,
                         const std::vector<int>& order, const MotionLimits& limits) {
  double t = 0.0;
  TablePose pose = start;
  for (int k : order) {
    const Move m = table_move(pose, positions.at(static_cast<std::size_t>(k)), limits);
    t += m.time_s;
    pose = m.end;
  }
  return t;
}

std::vector<int> listed_order(int count) {
  std::vector<int> order(static_cast<std::size_t>(std::max(0, count)));
  for (int k = 0; k < count; ++k) order[static_cast<std::size_t>(k)] = k;
  return order;
}

std::vector<int> optimised_order(const TablePose& start, const std::vector<AxisAngles>& positions,
                                 const MotionLimits& limits) {
  const Costs costs(start, positions, limits);
  std::vector<int> from_nearest = nearest_neighbour(costs);
  improve(costs, from_nearest);
  std::vector<int> from_listed = listed_order(costs.size());
  improve(costs, from_listed);
  // Ties keep the listed one: no change without a gain.
  return costs.total(from_nearest) < costs.total(from_listed) - kImprovement_s ? from_nearest : from_listed;
}

bool is_permutation_of(const std::vector<int>& order, int count) {
  if (static_cast<int>(order.size()) != count) return false;
  std::vector<bool> seen(static_cast<std::size_t>(count), false);
  for (int k : order) {
    if (k < 0 || k >= count || seen[static_cast<std::size_t>(k)]) return false;
    seen[static_cast<std::size_t>(k)] = true;
  }
  return true;
}

std::string format_order(const std::vector<int>& order) {
  std::string out;
  for (int k : order) {
    if (!out.empty()) out += ',';
    out += std::to_string(k + 1);
  }
  return out;
}

std::optional<std::vector<int>> parse_order(std::string_view text, int count) {
  std::vector<int> order;
  if (text.empty()) return count == 0 ? std::optional<std::vector<int>>(order) : std::nullopt;
  std::size_t at = 0;
  while (at <= text.size()) {
    const std::size_t comma = std::min(text.find(',', at), text.size());
    const std::string_view field = text.substr(at, comma - at);
    int value = 0;
    const auto [end, ec] = std::from_chars(field.data(), field.data() + field.size(), value);
    if (ec != std::errc{} || end != field.data() + field.size()) return std::nullopt;
    order.push_back(value - 1);
    at = comma + 1;
  }
  if (!is_permutation_of(order, count)) return std::nullopt;
  return order;
}

}  // namespace compass::rig
