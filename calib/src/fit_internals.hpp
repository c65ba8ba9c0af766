// Internal entry points of the fits (not installed): the public fits, reading their input
// through views and sums instead of copied arrays.
//
// calibrate() reads the caller's samples where they are. At 1e5 samples every copied array is
// megabytes of fresh memory, and the first touch of fresh pages (page faults) costs more than
// the fits' arithmetic; so the fits take a view of one member of every sample (optionally
// through the index list of the kept samples), direction coverage is an accumulator fed on the
// fly, and the CIA solvers work from fixed-size sums of their residuals (CiaMoments), which
// also makes each of their iterations independent of the number of samples.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <span>
#include <utility>

#include <Eigen/Core>

#include "compass/calib/accel.hpp"
#include "compass/calib/cia.hpp"
#include "compass/calib/cia_joint.hpp"
#include "compass/calib/ellipsoid.hpp"
#include "compass/calib/reference_fit.hpp"
#include "compass/calib/sample.hpp"

namespace compass::calib::detail {

/// Read-only view of 3-vectors: a plain array, or one member of every sample, or of the samples
/// an index list selects.
class Vec3View {
 public:
  Vec3View() = default;
  explicit Vec3View(std::span<const Eigen::Vector3d> values) : plain_(values.data()), size_(values.size()) {}
  Vec3View(std::span<const Sample> samples, Eigen::Vector3d Sample::*member, std::span<const std::uint32_t> index = {})
      : samples_(samples.data()),
        member_(member),
        index_(index.empty() ? nullptr : index.data()),
        size_(index.empty() ? samples.size() : index.size()) {}

  std::size_t size() const { return size_; }
  bool empty() const { return size_ == 0; }
  const Eigen::Vector3d& operator[](std::size_t i) const {
    if (plain_ != nullptr) return plain_[i];
    return samples_[index_ != nullptr ? index_[i] : i].*member_;
  }

 private:
  const Eigen::Vector3d* plain_ = nullptr;
  const Sample* samples_ = nullptr;
  Eigen::Vector3d Sample::*member_ = nullptr;
  const std::uint32_t* index_ = nullptr;
  std::size_t size_ = 0;
};

/// Samples, or the samples an index list selects.
class SampleSet {
 public:
  explicit SampleSet(std::span<const Sample> samples, std::span<const std::uint32_t> index = {})
      : samples_(samples), index_(index) {}
  std::size_t size() const { return index_.empty() ? samples_.size() : index_.size(); }
  const Sample& operator[](std::size_t i) const { return samples_[index_.empty() ? i : index_[i]]; }
  Vec3View mag() const { return Vec3View(samples_, &Sample::mag_raw_uT, index_); }
  Vec3View accel() const { return Vec3View(samples_, &Sample::accel_raw_mps2, index_); }
  std::span<const Sample> all() const { return samples_; }
  /// Index of sample i in all().
  std::size_t source(std::size_t i) const { return index_.empty() ? i : index_[i]; }
  std::span<const std::uint32_t> index() const { return index_; }

 private:
  std::span<const Sample> samples_;
  std::span<const std::uint32_t> index_;
};

/// direction_coverage() fed one vector at a time (zero and non-finite vectors are skipped).
class CoverageAccumulator {
 public:
  void add(const Eigen::Vector3d& v);
  DirectionCoverage result() const;

 private:
  Eigen::Matrix3d t_ = Eigen::Matrix3d::Zero();
  std::size_t count_ = 0;
  std::array<bool, 26> hit_{};
};

EllipsoidFit fit_ellipsoid(const Vec3View& points, const EllipsoidFitOptions& options = {});
AccelFit fit_accel_ellipsoid(const Vec3View& accel_raw_mps2, double gravity_mps2);
/// body_R_ned of the truth of every sample of a SampleSet's full array (encoder heading, north
/// offset excluded), computed once per calibration; empty: the fits compute their own.
using SampleRotations = std::span<const Eigen::Matrix3d>;

AccelFit fit_accel_against_truth(const SampleSet& samples, double gravity_mps2, SampleRotations rotations = {});
/// `coverage`: direction_coverage of the same readings; check_finite false when the caller has
/// checked every reading already.
AccelFit fit_accel_planar(const Vec3View& accel_raw_mps2, double gravity_mps2, const DirectionCoverage& coverage,
                          bool check_finite = true);

using Matrix9d = Eigen::Matrix<double, 9, 9>;
using Vector9d = Eigen::Matrix<double, 9, 1>;

/// Sufficient statistics of the CIA residuals g_i^T R h_i - c: with phi_i = kron(g_i, h_i)
/// (phi[3j + k] = g_j h_k, so g^T R h = phi . x for x = R row-major), every cost, Gauss-Newton
/// system and design matrix the solvers use is a fixed function of sum phi phi^T, sum phi and
/// N. h is the vector the solver uses (unit or as given), g a unit vector; the scatters of the
/// unit directions of both judge their spread.
struct CiaMoments {
  // Valid after finish().
  Matrix9d S = Matrix9d::Zero();  ///< sum phi phi^T
  Vector9d s = Vector9d::Zero();  ///< sum phi
  double n = 0.0;
  Eigen::Matrix3d g_scatter = Eigen::Matrix3d::Zero();  ///< sum g g^T
  Eigen::Matrix3d h_scatter = Eigen::Matrix3d::Zero();  ///< sum (h/|h|) (h/|h|)^T

  void add(const Eigen::Vector3d& h_used, const Eigen::Vector3d& g_unit, const Eigen::Vector3d& h_direction) {
    const Vector6d gg = pair_products(g_unit, g_unit);
    const Vector6d hh = pair_products(h_used, h_used);
    gghh_.noalias() += gg * hh.transpose();
    gh_.noalias() += g_unit * h_used.transpose();
    gg_ += gg;
    hd_ += pair_products(h_direction, h_direction);
    count_ += 1.0;
  }
  /// Fills S, s, n and the scatters from what was added.
  void finish();

 private:
  using Vector6d = Eigen::Matrix<double, 6, 1>;
  /// The products v_j w_k of the index pairs (j, k) <= (k, j): 00 01 02 11 12 22.
  static Vector6d pair_products(const Eigen::Vector3d& v, const Eigen::Vector3d& w) {
    Vector6d p;
    p << v(0) * w(0), v(0) * w(1), v(0) * w(2), v(1) * w(1), v(1) * w(2), v(2) * w(2);
    return p;
  }
  // phi phi^T = (g g^T) kron (h h^T): of its 45 distinct entries only the 36 products of a
  // pair of g's entries and a pair of h's are different sums, and one 6x6 outer product per
  // sample gathers them (a third of the arithmetic of the 10x10 scatter of [phi; 1]).
  Eigen::Matrix<double, 6, 6> gghh_ = Eigen::Matrix<double, 6, 6>::Zero();  ///< sum (g_j g_l)(h_k h_m)
  Eigen::Matrix3d gh_ = Eigen::Matrix3d::Zero();                              ///< sum g h^T
  Vector6d gg_ = Vector6d::Zero();                                            ///< sum g_j g_l
  Vector6d hd_ = Vector6d::Zero();                                            ///< of the h directions
  double count_ = 0.0;
};

/// Exact (mean, RMS about it) of g_i^T R h_i over the samples, when the caller can compute
/// them sample by sample; without it they come from the moments (relative error ~1e-10).
using CiaDotStats = std::function<std::pair<double, double>(const Eigen::Matrix3d& R)>;

/// The solvers on finished moments (inputs already checked: finite, nonzero, equal lengths).
CiaResult solve_cia_linear(const CiaMoments& moments, const CiaLinearOptions& options,
                           const CiaDotStats& exact_stats = {});
CiaResult solve_cia_so3(const CiaMoments& moments, const CiaSo3Options& options, const CiaDotStats& exact_stats = {});

CiaJointResult fit_cia_joint(const Vec3View& mag_raw_uT, const Vec3View& accel_raw_mps2, const CiaJointStart& start,
                             double field_uT, double gravity_mps2, const CiaJointOptions& options);

/// Rotations of the samples a fit reads: data[index[i]] (or data[i] without an index).
struct RotationSource {
  const Eigen::Matrix3d* data = nullptr;
  std::span<const std::uint32_t> index;
};

/// The samples without truth are skipped (counted in samples_without_truth).
ReferenceFitResult fit_reference(const SampleSet& samples, const ReferenceFitOptions& options,
                                 SampleRotations rotations = {});

}  // namespace compass::calib::detail
